"""``motiond``: run the daemon, list plugins, and thin client commands over Zenoh.

    motiond run [--listen tcp/127.0.0.1:7447] [--data-dir DIR] [--config motiond.toml]
    motiond plugins
    motiond info
    motiond demos add wave.csv --label wave
    motiond learn d-xxxxxxxx
    motiond plan --goal 0.1,0.2
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
from pathlib import Path

import numpy as np

from . import __version__
from .config import DEFAULT_ENDPOINT, Config
from .errors import ConfigError, PluginError, StartError


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _param(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        return k, json.loads(v)
    except json.JSONDecodeError:
        return k, v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="motiond", description="Demonstrations in, safe robot motion out, over Zenoh.")
    p.add_argument("--version", action="version", version=f"motiond {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)

    run = sub.add_parser("run", help="run the daemon")
    run.add_argument("--config", help="motiond TOML file (may point at a Zenoh json5 config)")
    run.add_argument("--listen", action="append", metavar="ENDPOINT", help=f"Zenoh listen endpoint (default {DEFAULT_ENDPOINT})")
    run.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to")
    run.add_argument("--data-dir", help="directory of the SQLite store (default ~/.local/share/motiond)")
    run.add_argument("--namespace", help="key-expression prefix (default motiond)")
    run.add_argument("--name", help="daemon name (liveliness token <ns>/alive/<name>)")
    run.add_argument("--simulate", action="append", metavar="ROBOT[:KIND]",
                     help="start a simulated ROBOT (repeatable); KIND is the simulator (default kinematic)")
    run.add_argument("--mode", choices=["peer", "client", "router"],
                     help="Zenoh mode (default peer; client: reach the others through a router, --connect it)")
    run.add_argument("--zenoh-config", help="a Zenoh json5 file (users, TLS, access control: docs/recipes/); "
                                            "--listen/--connect override its endpoints")
    run.add_argument("-v", "--verbose", action="store_true")

    router = sub.add_parser("router", help="host a plain Zenoh router for daemons and clients on other machines")
    router.add_argument("--listen", action="append", metavar="ENDPOINT", help=f"default {DEFAULT_ENDPOINT}")
    router.add_argument("--connect", action="append", metavar="ENDPOINT", help="other routers to join")
    router.add_argument("--zenoh-config", help="a Zenoh json5 file (TLS, users, access control); endpoints override it")
    router.add_argument("--open", action="store_true",
                        help="listen beyond loopback without users or an ACL (anyone who reaches it may call every "
                             "daemon behind it)")

    pl = sub.add_parser("plugins", help="list the plugins that load and what they register")
    pl.add_argument("--json", action="store_true")

    demo = sub.add_parser("demo", help="the main job: run the whole loop in-process on the embedded default")
    demo.add_argument("--simulator", default="kinematic", help="kinematic (default) or mujoco")
    view = sub.add_parser("view", help="open the rerun viewer on the daemon's recording")
    view.add_argument("--data-dir", help="the daemon's data directory (default ~/.local/share/motiond)")
    view.add_argument("--config")

    def client(name, **kw):
        c = sub.add_parser(name, **kw)
        c.add_argument("--connect", default=DEFAULT_ENDPOINT, metavar="ENDPOINT", help="the daemon's endpoint")
        c.add_argument("--namespace", default="motiond")
        c.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the reply")
        c.add_argument("--json", action="store_true", help="print the reply as JSON")
        c.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 file: user/password, TLS certificates")
        return c

    client("info", help="the daemon's version and registered plugins")
    demos = client("demos", help="add, list, get or delete demos")
    demos.add_argument("action", choices=["add", "list", "get", "delete"])
    demos.add_argument("target", nargs="?", help="FILE (add: .csv with a time column, or .npz) or demo id")
    demos.add_argument("--robot")
    demos.add_argument("--label")
    demos.add_argument("--time-column", default=None, help="CSV column holding time (default: t or time)")
    demos.add_argument("--dt", type=float, default=None, help="CSV without a time column: the sample period [s]")
    learn = client("learn", help="learn a model from demos")
    learn.add_argument("demos", nargs="+")
    learn.add_argument("--learner", default="dmp")
    learn.add_argument("--param", action="append", type=_param, default=[], metavar="NAME=VALUE")
    models = client("models", help="list, get, delete, activate, update (motion library) or copy models")
    models.add_argument("action", choices=["list", "get", "delete", "activate", "update", "copy"])
    models.add_argument("id", nargs="?")
    models.add_argument("demos", nargs="*", help="update: the demos to add")
    models.add_argument("--from", dest="from_ns", metavar="NS", help="copy: the namespace to export from")
    models.add_argument("--to", dest="to_ns", metavar="NS", help="copy: the namespace to import into")
    client("fleet", help="the daemons reachable from here, in every namespace, and what each offers")
    recognize = client("recognize", help="which label of a motion library a (partial) demo is")
    recognize.add_argument("demo")
    recognize.add_argument("--model")
    recognize.add_argument("--fraction", type=float, help="share of the whole movement the demo covers")
    recognize.add_argument("--d", type=int, help="eigenforces per library")
    recognize.add_argument("--method", choices=["kernel", "positions", "eigenforces"],
                           help="the recogniser (default: kernel, where the library has its statistics)")
    scene = client("scene", help="the world model: get, add, set (from a JSON file), remove or clear obstacles")
    scene.add_argument("action", choices=["get", "add", "set", "remove", "clear"])
    scene.add_argument("args", nargs="*", help="add/set: a .json file holding a list of obstacles (or "
                                               "{obstacles: [...]}); remove: obstacle names")
    scene.add_argument("--replace", action="store_true", help="add: replace obstacles of the same name")
    refine = client("refine", help="improve a model by PoWER in a simulator: motiond refine REWARDS.json [--model ID]")
    refine.add_argument("rewards", help="a .json file: a list of reward terms, or a refine request {rewards, ...}")
    refine.add_argument("--model")
    refine.add_argument("--simulator", help="kinematic (default) or mujoco")
    refine.add_argument("--episodes", type=int)
    refine.add_argument("--seed", type=int)
    refine.add_argument("--activate", action="store_true", help="make the refined model the active one")
    plan = client("plan", help="plan the active (or given) model to a goal")
    plan.add_argument("--model")
    plan.add_argument("--start", type=_floats)
    plan.add_argument("--goal", type=_floats)
    plan.add_argument("--duration", type=float)
    plan.add_argument("--dt", type=float)
    plan.add_argument("--goal-tolerance", type=float)
    plan.add_argument("--no-check", action="store_true")
    plan.add_argument("--out", help="write the plan to FILE (.npz or .csv)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.cmd == "run":
            return cmd_run(args)
        if args.cmd == "plugins":
            return cmd_plugins(args)
        if args.cmd == "view":
            return cmd_view(args)
        if args.cmd == "demo":
            from .demo import main as demo_main
            return demo_main(args.simulator)
        if args.cmd == "router":
            return cmd_router(args)
        if args.cmd == "fleet":
            return cmd_fleet(args)
        if args.cmd == "models" and args.action == "copy":
            return cmd_models_copy(args)
        return cmd_client(args)
    except (ConfigError, PluginError, StartError) as e:
        print(f"motiond: {e}", file=sys.stderr)
        return 2


def _ports_free(endpoints) -> None:
    """Refuse at once (before the heavy imports) a ``tcp/host:port`` listen endpoint another process holds."""
    import socket
    for ep in endpoints or []:
        if not isinstance(ep, str) or not ep.startswith("tcp/"):
            continue
        host, _, port = ep[4:].split("#")[0].rpartition(":")
        try:
            family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
            with socket.socket(family, socket.SOCK_STREAM) as s:
                s.bind((host.strip("[]"), int(port)))
        except OSError as e:
            if e.errno in (98, 48, 10048):       # EADDRINUSE (Linux, macOS, Windows)
                raise StartError(f"listen: {ep} is already in use (another motiond, or another program, listens "
                                 "there); stop it or pass another --listen") from None
        except ValueError:
            continue                            # not host:port; zenoh says what is wrong with it


def cmd_run(args) -> int:
    overrides = {"listen": args.listen, "connect": args.connect, "data_dir": args.data_dir,
                 "namespace": args.namespace, "name": args.name, "simulate": args.simulate, "mode": args.mode,
                 "zenoh_config": args.zenoh_config}
    cfg = Config.load(args.config, **overrides)
    if cfg.zenoh_config is None:
        _ports_free(cfg.listen if cfg.listen is not None else ([] if cfg.mode == "client" else [DEFAULT_ENDPOINT]))
    from .server import Daemon
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    daemon = Daemon(cfg)
    stopping = {"n": 0}

    def on_signal(signum, frame):
        stopping["n"] += 1
        if stopping["n"] > 1:
            os._exit(130)  # a second Ctrl-C forces exit
        daemon.request_stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    daemon.start()
    print(f"motiond {cfg.name} serving on {', '.join(daemon.bus.locators()) or '(no listen endpoint)'}, "
          f"namespace {cfg.namespace!r}, data {cfg.data_dir}", flush=True)
    try:
        daemon.serve_forever()
    finally:
        daemon.stop()
    log = logging.getLogger("motiond")
    log.info("stopped")
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)        # everything is closed and on disk; interpreter teardown (pinocchio, zenoh) only costs time


def cmd_router(args) -> int:
    """A Zenoh router until SIGINT/SIGTERM: what zenohd would be, from the Python binding."""
    import threading
    from .bus import open_router, router_config
    listen = args.listen or [DEFAULT_ENDPOINT]
    exposed = [e for e in listen if not _loopback(e)]
    if exposed and args.zenoh_config is None and not args.open:
        raise StartError(f"router: listening on {', '.join(exposed)} without users or an access-control list lets "
                         "anyone who reaches this machine call every daemon behind it; give --zenoh-config with users "
                         "and an ACL (docs/recipes/), listen on loopback only, or pass --open to do it anyway")
    session = open_router(router_config(listen, args.connect or [], args.zenoh_config))
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print(f"motiond router on {', '.join(listen)} (zid {session.info.zid()}); daemons and clients --connect here",
          flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    sys.stdout.flush()
    os._exit(0)


def _loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``, ``tcp/localhost:7447``) is loopback only."""
    import ipaddress
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]").split("#")[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _client(args, namespace: str | None = None):
    from .client import Client
    return Client([args.connect], namespace=namespace or args.namespace, timeout=args.timeout,
                  zenoh_config=getattr(args, "zenoh_config", None))


def fleet(c, timeout: float = 3.0) -> list[dict]:
    """The live daemons reachable from client ``c``: {name, namespace, robots, learners, simulators} each."""
    from .keys import FLEET, Keys, parse_fleet_key
    from .codec import unpack
    out = []
    for key in sorted(set(c.bus.alive(f"{FLEET}/**", timeout=timeout))):
        who = parse_fleet_key(key)
        if who is None:
            continue
        entry = {"name": who[0], "namespace": who[1]}
        replies = c.bus.get(Keys(who[1]).service("info"), b"", timeout=timeout)
        if replies and replies[0][0]:
            info = unpack(replies[0][1], 1 << 24)
            entry.update({k: info.get(k) for k in ("version", "robots", "learners", "simulators")})
        else:
            entry["error"] = "no info reply"
        out.append(entry)
    return out


def _guarded(call):
    """``(call(), 0)``, or a remote error / no daemon as one line on stderr and its exit code (1 / 3)."""
    from .client import NoReply, RemoteError
    try:
        return call(), 0
    except RemoteError as e:
        print(f"motiond: {e.code}: {e.message}", file=sys.stderr)
        return None, 1
    except NoReply as e:
        print(f"motiond: {e}", file=sys.stderr)
        return None, 3


def cmd_fleet(args) -> int:
    def listing():
        with _client(args) as c:
            return fleet(c, timeout=min(args.timeout, 5.0))
    daemons, code = _guarded(listing)
    if code:
        return code
    if args.json:
        print(json.dumps(daemons, indent=2))
    elif not daemons:
        print(f"no daemon is reachable from {args.connect}")
    else:
        for d in daemons:
            print(f"{d['name']:<16} {d['namespace']:<28} robots {', '.join(d.get('robots') or []) or '-'}; "
                  f"learners {', '.join(d.get('learners') or []) or '-'}" + (f"  ({d['error']})" if "error" in d else ""))
    return 0


def cmd_models_copy(args) -> int:
    """Export a model from one namespace and import it into another (lineage kept)."""
    if not (args.id and args.from_ns and args.to_ns):
        print("motiond: motiond models copy ID --from NAMESPACE --to NAMESPACE", file=sys.stderr)
        return 2

    def copy():
        with _client(args, args.from_ns) as src:
            exported = src.call("models/get", {"id": args.id})
            return src.call("models/put", {"model": exported["model"], "data": exported["data"],
                                           "source": {"namespace": args.from_ns}}, namespace=args.to_ns)
    reply, code = _guarded(copy)
    if code:
        return code
    m = reply["model"]
    print(json.dumps(_jsonable(reply), indent=2) if args.json else
          f"copied {args.id} from {args.from_ns} to {args.to_ns} as {m['id']} ({m['learner']})")
    return 0


def cmd_view(args) -> int:
    import shutil
    import subprocess
    cfg = Config.load(args.config, data_dir=args.data_dir)
    rrd = cfg.data_dir / "motiond.rrd"
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    if not rrd.exists():
        hint = "" if args.data_dir else " (the daemon's data directory is another one? give it with --data-dir)"
        print(f"motiond: no recording at {rrd}{hint}; is [rerun] mode = 'save'?", file=sys.stderr)
        return 1
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"no display here; copy {rrd} to a machine with one and run: rerun {rrd.name}\n"
              f"or serve it: {rerun} --serve-web {rrd}")
        return 0
    return subprocess.call([rerun, str(rrd)])


def cmd_plugins(args) -> int:
    from .plugins import PluginHost
    host = PluginHost()
    host.load_entry_points()
    rows = [{"name": i.name, "module": i.module, "distribution": i.distribution, "registered": i.registered}
            for i in host.plugins.values()]
    if args.json:
        print(json.dumps({"plugins": rows, "failed": host.failed}, indent=2))
        return 1 if host.failed else 0
    for r in rows:
        reg = "; ".join(f"{k}: {', '.join(v)}" for k, v in r["registered"].items()) or "(registers nothing)"
        print(f"{r['name']:<16} {r['module']:<32} [{r['distribution']}]  {reg}")
    for f in host.failed:
        print(f"{f['name']:<16} {f['entry']:<32} FAILED: {f['error']}")
    return 1 if host.failed else 0


# ---- client commands ----

def read_demo_file(path: str, time_column: str | None = None, dt: float | None = None) -> dict:
    """A demo from ``.npz`` (t, positions, joint_names?, label?) or ``.csv`` (header row, a time column ``t`` or
    ``time``, one column per joint; or no time column and ``dt``). Every problem is one line naming the file,
    and the row and column where there is one."""
    p = Path(path)
    if not p.exists():
        raise SystemExit(f"motiond: {p}: no such file")
    if p.suffix == ".npz":
        try:
            z = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - a broken or foreign file
            raise SystemExit(f"motiond: {p}: not a readable .npz ({e})") from None
        with z:
            if "t" not in z or "positions" not in z:
                raise SystemExit(f"motiond: {p}: an .npz demo needs arrays 't' and 'positions'")
            pos = np.atleast_2d(z["positions"].T).T
            names = [str(x) for x in z["joint_names"]] if "joint_names" in z else [f"q{i}" for i in range(pos.shape[1])]
            out = {"t": z["t"].astype(float), "positions": pos.astype(float), "joint_names": names}
            if "label" in z:
                out["label"] = str(z["label"])
            return out
    import csv
    with open(p, newline="") as f:
        rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    if not rows:
        raise SystemExit(f"motiond: {p}: empty file (expected a header row, e.g. t,joint1,joint2)")
    header = [h.strip() for h in rows[0]]
    if len(header) < 2:
        sep = ";" if ";" in rows[0][0] else "\t" if "\t" in rows[0][0] else None
        raise SystemExit(f"motiond: {p}: the header has one column{f' (the separator looks like {sep!r}; use commas)' if sep else ''}")
    if len(rows) < 2:
        raise SystemExit(f"motiond: {p}: a header and no data rows")
    if time_column is None:
        time_column = next((c for c in ("t", "time") if c in header), None)
    elif time_column not in header:
        raise SystemExit(f"motiond: {p}: no column {time_column!r} (columns: {', '.join(header)})")
    if time_column is None and dt is None:
        raise SystemExit(f"motiond: {p}: no time column (t or time) in {', '.join(header)}; name it with "
                         "--time-column, or give the sample period with --dt SECONDS")
    data = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise SystemExit(f"motiond: {p}: row {i} has {len(row)} cells, the header has {len(header)}")
        for j, cell in enumerate(row):
            try:
                data[i - 2, j] = float(cell)
            except ValueError:
                raise SystemExit(f"motiond: {p}: row {i}, column {j + 1} ({header[j]}): {cell.strip()!r} is not a "
                                 "number") from None
    if time_column is None:
        t = np.arange(len(data)) * float(dt)
        cols = list(range(len(header)))
    else:
        ti = header.index(time_column)
        t = data[:, ti]
        cols = [i for i in range(len(header)) if i != ti]
    return {"t": t, "positions": data[:, cols], "joint_names": [header[i] for i in cols]}


def cmd_client(args) -> int:
    out = getattr(args, "out", None)
    if out and Path(out).suffix.lower() not in (".npz", ".csv", ".json"):
        print(f"motiond: --out {out}: unknown format {Path(out).suffix or '(no suffix)'}; use .npz, .csv or .json",
              file=sys.stderr)
        return 2
    service, request = _request(args)          # a bad file is reported before anything connects

    def call():
        with _client(args) as c:
            return c.call(service, request)
    reply, code = _guarded(call)
    if code:
        return code
    if getattr(args, "out", None):
        _write_plan(reply, args.out)
    if args.json:
        print(json.dumps(_jsonable(reply), indent=2))
    else:
        print(_summarise(service, reply))
    check = reply.get("check") if isinstance(reply, dict) else None
    if isinstance(check, dict) and not check.get("ok", True):
        print(f"motiond: unsafe: {first_failure(check)}", file=sys.stderr)
        return EXIT_UNSAFE
    return 0


EXIT_UNSAFE = 4      # exit codes: 0 ok, 1 the daemon refused the request, 2 bad input here, 3 no daemon, 4 unsafe


def first_failure(check: dict) -> str:
    """The gate's first failure in one line: ``panda_hand_0 hits box1 at t = 0.950 s`` or a joint's limit."""
    ff = check.get("first_failure") or {}
    for c in check.get("collisions") or []:
        if c.get("index") == ff.get("index") or ff.get("kind") == "collision":
            where = " (between points)" if c.get("between") else ""
            return f"{c['a']} hits {c['b']} at t = {float(c['time']):.3f} s{where}"
    for v in check.get("limit_violations") or []:
        if v.get("kind") == ff.get("kind") and v.get("index") == ff.get("index"):
            where = " between points" if v.get("between") else ""
            return (f"{v['joint']} {v['kind']} {float(v['value']):.4g} beyond its limit {float(v['limit']):.4g} "
                    f"at t = {float(v.get('time', 0.0)):.3f} s{where}")
    return f"{ff.get('kind', 'failure')} at index {ff.get('index')}"


def _request(args) -> tuple[str, dict]:
    if args.cmd == "info":
        return "info", {}
    if args.cmd == "demos":
        if args.action == "add":
            if not args.target:
                raise SystemExit("motiond demos add FILE")
            req = read_demo_file(args.target, args.time_column, args.dt)
            for k in ("robot", "label"):
                if getattr(args, k):
                    req[k] = getattr(args, k)
            return "demos/add", req
        if args.action == "list":
            return "demos/list", {k: getattr(args, k) for k in ("robot", "label") if getattr(args, k)}
        if not args.target:
            raise SystemExit(f"motiond demos {args.action} ID")
        return f"demos/{args.action}", {"id": args.target}
    if args.cmd == "learn":
        return "learn", {"learner": args.learner, "demos": args.demos, "params": dict(args.param)}
    if args.cmd == "models":
        if args.action == "list":
            return "models/list", {}
        if not args.id:
            raise SystemExit(f"motiond models {args.action} ID")
        if args.action == "update":
            if not args.demos:
                raise SystemExit("motiond models update ID DEMO [DEMO ...]")
            return "models/update", {"id": args.id, "demos": args.demos}
        return f"models/{args.action}", {"id": args.id}
    if args.cmd == "recognize":
        return "recognize", {k: v for k, v in (("demo", args.demo), ("model", args.model),
                                               ("fraction", args.fraction), ("d", args.d),
                                               ("method", args.method)) if v is not None}
    if args.cmd == "scene":
        if args.action == "get":
            return "scene/get", {}
        if args.action == "clear":
            return "scene/set", {"obstacles": []}
        if args.action == "remove":
            if not args.args:
                raise SystemExit("motiond scene remove NAME [NAME ...]")
            return "scene/remove", {"names": args.args}
        if len(args.args) != 1:
            raise SystemExit(f"motiond scene {args.action} FILE.json")
        try:
            obstacles = json.loads(Path(args.args[0]).read_text())
        except FileNotFoundError:
            raise SystemExit(f"motiond: {args.args[0]}: no such file") from None
        except json.JSONDecodeError as e:
            raise SystemExit(f"motiond: {args.args[0]}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
        if isinstance(obstacles, dict):
            obstacles = obstacles.get("obstacles")
        req = {"obstacles": obstacles}
        if args.action == "add" and args.replace:
            req["replace"] = True
        return f"scene/{args.action}", req
    if args.cmd == "refine":
        try:
            spec = json.loads(Path(args.rewards).read_text())
        except FileNotFoundError:
            raise SystemExit(f"motiond: {args.rewards}: no such file") from None
        except json.JSONDecodeError as e:
            raise SystemExit(f"motiond: {args.rewards}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
        req = dict(spec) if isinstance(spec, dict) else {"rewards": spec}
        req.update({k: v for k, v in (("model", args.model), ("simulator", args.simulator),
                                      ("episodes", args.episodes), ("seed", args.seed)) if v is not None})
        if args.activate:
            req["activate"] = True
        return "refine", req
    if args.cmd == "plan":
        req = {k: v for k, v in (("model", args.model), ("start", args.start), ("goal", args.goal),
                                 ("duration", args.duration), ("dt", args.dt),
                                 ("goal_tolerance", args.goal_tolerance)) if v is not None}
        if args.no_check:
            req["check"] = False
        return "plan", req
    raise SystemExit(f"unknown command {args.cmd}")


def decode(v):
    from .codec import decode_arrays
    return decode_arrays(v)


def _jsonable(v):
    v = decode(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    if isinstance(v, bytes):
        return v.hex()
    return v


def _summarise(service: str, r: dict) -> str:
    r = decode(r)
    if service == "info":
        return (f"{r['name']} {r['version']} (protocol {r['protocol']}, namespace {r.get('namespace')})\n"
                + "\n".join(f"  {k}: {', '.join(r[k]) or '-'}" for k in ("robots", "inputs", "learners", "simulators", "rewards")))
    if service == "demos/list":
        lines = [f"{d['id']}  {d.get('label') or '-':<12} {d.get('robot') or '-':<8} {d['space']:<5} "
                 f"{d['samples']:>6} samples {d['duration']:.2f} s" for d in r["demos"]]
        return "\n".join(lines) or "(no demos)"
    if service == "models/list":
        lines = [f"{'*' if m['active'] else ' '} {m['id']}  {m['learner']:<14} demos {','.join(m['demos'])}"
                 for m in r["models"]]
        return "\n".join(lines) or "(no models)"
    if service == "learn":
        m, fit = r["model"], r["fit"]
        rmse = fit.get("rmse", fit.get("position_rmse"))
        if isinstance(rmse, (int, float)):
            rmse = [rmse]
        return f"learned {m['id']} ({m['learner']}, active={m['active']})" + (
            f"; reproduction RMSE: {', '.join(f'{x:.4g}' for x in rmse)}" if rmse else
            f"; {fit['demos']} demos, labels {', '.join(fit.get('labels') or []) or '-'}" if "demos" in fit else "")
    if service == "recognize":
        near = ", ".join(f"{s['label']} {s['distance']:.3g}" for s in r["scores"][:5])
        return f"{r['label']}  ({r.get('method', '-')}; nearest: {near})"
    if service == "scene/get":
        lines = [f"scene version {r['version']}: {len(r['obstacles'])} obstacle(s)"]
        for o in r["obstacles"]:
            p = (o.get("pose") or {}).get("position", [0, 0, 0])
            where = f"in {o['frame']} of {o.get('robot')}" if o.get("frame") not in (None, "world") else "in world"
            lines.append(f"  {o['name']:<16} {o['shape']:<9} at ({', '.join(f'{float(x):.3g}' for x in p)}) {where}"
                         + (f", robot {o['robot']} only" if o.get("robot") else ""))
        return "\n".join(lines)
    if service in ("models/update", "models/activate"):
        m = r["model"]
        return (f"{m['id']} ({m['learner']}): {len(m.get('demos') or [])} demos"
                + (f", labels {', '.join(m['fit'].get('labels') or [])}" if isinstance(m.get("fit"), dict)
                   and m["fit"].get("labels") else "") + (" (active)" if m.get("active") else ""))
    if service == "refine":
        m = r["model"]
        cost = (f" (cost {r['initial_cost']:.4g} → {r['best_cost']:.4g})"
                if r.get("initial_cost") is not None and r.get("best_cost") is not None else "")
        return (f"refined {m['id']} from {r['parent']}: return {r['initial_return']:.3g} → {r['best_return']:.3g}"
                f"{cost} in {r['episodes']} episodes ({r['unsafe']} unsafe candidates never run; stopped: {r['stopped']})"
                + (" (active)" if m.get("active") else ""))
    if service.startswith("scene/"):
        return f"scene version {r['version']}: {', '.join(r['obstacles']) or '(empty)'} (changed: {', '.join(r['changed'])})"
    if service == "plan":
        t, q = r["t"], r["positions"]
        check = r.get("check")
        verdict = "not checked" if check is None else ("safe" if check["ok"] else "UNSAFE")
        return (f"plan {r['id']}: {len(t)} points over {t[-1] - t[0]:.2f} s, {q.shape[1]} joints; "
                f"stop: {r['stop_reason']}, reached goal: {r['reached_goal']} (error {r['goal_error']:.3g}); {verdict}")
    if "id" in r and len(r) == 1:
        return r["id"]
    return json.dumps(_jsonable(r), indent=2)


def _write_plan(reply: dict, out: str) -> None:
    """The plan to ``out``, in the format its suffix names: .npz, .csv or .json."""
    r = decode(reply)
    suffix = Path(out).suffix.lower()
    if suffix == ".csv":
        header = ",".join(["t", *r["joint_names"]])
        np.savetxt(out, np.column_stack([r["t"], r["positions"]]), delimiter=",", header=header, comments="")
    elif suffix == ".json":
        Path(out).write_text(json.dumps(_jsonable(r)))
    elif suffix == ".npz":
        with open(out, "wb") as f:       # a file object: numpy does not append .npz to the name
            np.savez(f, t=r["t"], positions=r["positions"], velocities=r["velocities"],
                     accelerations=r["accelerations"], joint_names=np.array(r["joint_names"]))
    else:
        raise SystemExit(f"motiond: --out {out}: unknown format {suffix or '(no suffix)'}; use .npz, .csv or .json")
