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
from .config import DEFAULT_ENDPOINT, RERUN_MODES, Config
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
    run.add_argument("--rerun", choices=RERUN_MODES, metavar="MODE",
                     help="the rerun recording: save (default: a file per run in the data directory), serve, "
                          "connect (the other [rerun] keys from --config) or off (no viewer process)")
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
        c.add_argument("--connect", default=os.environ.get("MOTIOND_CONNECT", DEFAULT_ENDPOINT), metavar="ENDPOINT",
                       help="the daemon's endpoint (default $MOTIOND_CONNECT, else %(default)s)")
        c.add_argument("--namespace", default=os.environ.get("MOTIOND_NAMESPACE", "motiond"),
                       help="the daemon's namespace (default $MOTIOND_NAMESPACE, else motiond)")
        c.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the reply")
        c.add_argument("--json", action="store_true", help="print the reply as JSON")
        c.add_argument("-q", "--quiet", action="store_true",
                       help="print only what the call made or names (an id), for shell scripts: id=$(motiond ... -q)")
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
    models = client("models", help="list, get, delete, activate, update (motion library), copy or put (import "
                                   "a file models get --out wrote) models")
    models.add_argument("action", choices=["list", "get", "delete", "activate", "update", "copy", "put"])
    models.add_argument("id", nargs="?", help="a model id (put: the file)")
    models.add_argument("--out", help="get: write the model to FILE (.mpk: msgpack, binary and compact; .json)")
    models.add_argument("--activate", action="store_true", help="put: make the imported model the active one")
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
    execute = client("execute", help="execute a plan (an id, or a .npz/.csv/.json file) on a robot and follow it; "
                                     "Ctrl-C cancels it")
    execute.add_argument("plan", help="a plan id, or FILE (.npz/.csv: t and one column per joint; .json: a plan)")
    execute.add_argument("--target", help="the robot (default: the plan's robot)")
    execute.add_argument("--approach", action="store_true",
                         help="start with a checked approach from where the robot is, if it is not at the start")
    execute.add_argument("--no-wait", action="store_true", help="return once it starts (print its id)")
    record = client("record", help="record a demonstration: start (prints the session), stop SESSION, cancel SESSION")
    record.add_argument("action", choices=["start", "stop", "cancel"])
    record.add_argument("session", nargs="?", help="stop/cancel: the session record start printed")
    record.add_argument("--robot")
    record.add_argument("--input", default="joint", help="joint (default) | pose | a plugin's")
    record.add_argument("--label")
    record.add_argument("--source", help="pose: the device (default teleop)")
    record.add_argument("--frame", help="pose: the robot frame the device drives")
    record.add_argument("--joints", help="joint: a group of the robot (robots describe lists them) or J1,J2,...")
    record.add_argument("--smoothing", help="stop: a JSON smoothing spec, e.g. '{\"method\": \"savgol\"}'")
    check = client("check", help="check a trajectory FILE (.npz/.csv/.json) against a robot's limits and the scene")
    check.add_argument("file")
    check.add_argument("--robot", required=True)
    check.add_argument("--obstacles", help="a .json file of extra obstacles")
    plans = client("plans", help="list, get or delete stored plans")
    plans.add_argument("action", choices=["list", "get", "delete"])
    plans.add_argument("id", nargs="?")
    plans.add_argument("--model", help="list: only this model's")
    plans.add_argument("--out", help="get: write the plan to FILE (.npz, .csv or .json)")
    robots = client("robots", help="describe a robot: joints, limits, frames, groups, collision pairs")
    robots.add_argument("action", choices=["describe"])
    robots.add_argument("robot")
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
        if args.cmd == "execute":
            return cmd_execute(args)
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
    if args.rerun is not None:                  # the mode only: port, url and keep stay as the file sets them
        cfg.rerun = {**cfg.rerun, "mode": args.rerun}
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
    formats = (".mpk", ".json") if args.cmd == "models" else (".npz", ".csv", ".json")
    if out and Path(out).suffix.lower() not in formats:
        print(f"motiond: --out {out}: unknown format {Path(out).suffix or '(no suffix)'}; use {', '.join(formats)}",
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
        if service == "models/get":
            _write_model(reply, args.out)
        else:
            _write_plan(reply, args.out)
    if args.json:
        print(json.dumps(_jsonable(reply), indent=2))
    elif getattr(args, "quiet", False) and _ident(reply) is not None:
        print(_ident(reply))
    else:
        print(_summarise(service, reply))
    check = reply.get("check") if isinstance(reply, dict) else None
    if service == "check":
        check = reply
    if isinstance(check, dict) and not check.get("ok", True):
        print(f"motiond: unsafe: {first_failure(check)}", file=sys.stderr)
        return EXIT_UNSAFE
    return 0


EXIT_UNSAFE = 4      # exit codes: 0 ok, 1 the daemon refused the request, 2 bad input here, 3 no daemon, 4 unsafe,
EXIT_ABORTED = 5     # 5 an execution ended aborted (or was cancelled by Ctrl-C)


def _ident(reply):
    """What a reply made or names, for ``-q``: a recording session, a demo, a model, a plan, an execution."""
    if not isinstance(reply, dict):
        return None
    for key in ("session", "demo", "execution"):
        if isinstance(reply.get(key), str):
            return reply[key]
    for key in ("model", "demo"):
        if isinstance(reply.get(key), dict) and "id" in reply[key]:
            return reply[key]["id"]
    return reply.get("id") if isinstance(reply.get("id"), str) else None


def read_plan_file(path: str) -> dict:
    """A trajectory {joint_names, t, positions, velocities?} from .json (a plan as `plan --out` or `--json` wrote
    it, or {joint_names, t, positions}) or .npz/.csv (t and one column per joint, as `plan --out` writes)."""
    p = Path(path)
    if p.suffix.lower() == ".json":
        try:
            plan = json.loads(p.read_text())
        except FileNotFoundError:
            raise SystemExit(f"motiond: {p}: no such file") from None
        except json.JSONDecodeError as e:
            raise SystemExit(f"motiond: {p}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
        if not isinstance(plan, dict) or not all(k in plan for k in ("joint_names", "t", "positions")):
            raise SystemExit(f"motiond: {p}: a plan needs joint_names, t and positions")
        return {k: plan[k] for k in ("joint_names", "t", "positions", "velocities", "accelerations")
                if plan.get(k) is not None}
    if p.suffix.lower() == ".npz" and p.exists():
        with np.load(p, allow_pickle=False) as z:
            if "velocities" in z and "joint_names" in z:
                return {"joint_names": [str(x) for x in z["joint_names"]], "t": z["t"].astype(float),
                        "positions": z["positions"].astype(float), "velocities": z["velocities"].astype(float)}
    demo = read_demo_file(path)
    return {"joint_names": demo["joint_names"], "t": demo["t"], "positions": demo["positions"]}


def _write_model(reply: dict, out: str) -> None:
    """``models get --out``: .mpk (msgpack, arrays as typed arrays: compact, exact) or .json (arrays as lists).
    ``models put FILE`` reads either back."""
    from .codec import pack
    if Path(out).suffix.lower() == ".mpk":
        Path(out).write_bytes(pack(reply))
    elif Path(out).suffix.lower() == ".json":
        Path(out).write_text(json.dumps(_jsonable(reply)))
    else:
        raise SystemExit(f"motiond: --out {out}: a model is written as .mpk (msgpack) or .json")


def read_model_file(path: str) -> dict:
    p = Path(path)
    if not p.exists():
        raise SystemExit(f"motiond: {p}: no such file")
    if p.suffix.lower() == ".mpk":
        from .codec import unpack
        try:
            out = unpack(p.read_bytes(), 1 << 31)
        except Exception as e:  # noqa: BLE001 - not msgpack
            raise SystemExit(f"motiond: {p}: not a model file models get --out wrote ({e})") from None
    else:
        try:
            out = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise SystemExit(f"motiond: {p}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    if not isinstance(out, dict) or "model" not in out or "data" not in out:
        raise SystemExit(f"motiond: {p}: a model file holds {{model, data}} (what models get --out writes)")
    return {"model": out["model"], "data": out["data"]}


def cmd_execute(args) -> int:
    """Execute a plan and follow its progress on <ns>/executions/<id> until it ends; Ctrl-C cancels it."""
    import threading
    from .codec import unpack
    # a file (read here; a missing one is one line) or a stored plan's id
    plan = read_plan_file(args.plan) if Path(args.plan).suffix.lower() in (".json", ".npz", ".csv") else args.plan
    states, ended = [], threading.Event()

    def on_progress(payload, key):
        try:
            m = unpack(payload, 1 << 20)
        except Exception:  # noqa: BLE001 - not ours
            return
        states.append(m)
        if m.get("state") in ("done", "aborted"):
            ended.set()

    def run(c):
        target = args.target
        if target is None and isinstance(plan, str):
            target = c.call("plans/get", {"id": plan}).get("robot")
        if target is None:
            raise SystemExit("motiond: execute: give --target ROBOT (the plan names no robot)")
        c.bus.subscribe(f"{args.namespace}/executions/*", on_progress)
        req = {"plan": plan, "target": target, **({"approach": True} if args.approach else {})}
        return c.call("execute", req)
    from .client import NoReply, RemoteError
    try:
        c = _client(args)
    except Exception as e:  # noqa: BLE001 - no router / daemon reachable
        print(f"motiond: {e}", file=sys.stderr)
        return 3
    with c:
        reply, code = _guarded(lambda: run(c))
        if code:
            return code
        eid = reply["execution"]
        if args.json and args.no_wait:
            print(json.dumps(_jsonable(reply), indent=2))
            return 0
        if not args.json:
            print(eid if args.quiet else f"executing {eid} on {args.target or 'the plan robot'}: {reply.get('points')} "
                                         f"points over {float(reply.get('duration', 0.0)):.2f} s", flush=True)
        if args.no_wait:
            return 0
        try:
            while not ended.wait(0.2):
                if any(m.get("execution") == eid and m.get("state") in ("done", "aborted") for m in states):
                    break
        except KeyboardInterrupt:
            try:
                c.call(f"executions/{eid}/cancel", {})
            except (RemoteError, NoReply) as e:
                print(f"motiond: cancel: {e}", file=sys.stderr)
            ended.wait(5.0)
            print(f"motiond: cancelled {eid}", file=sys.stderr)
            return EXIT_ABORTED
        final = [m for m in states if m.get("execution") == eid][-1]
        if args.json:
            print(json.dumps(_jsonable(final), indent=2))
        elif not args.quiet:
            print(f"{eid}: {final['state']}" + (f" ({final['reason']})" if final.get("reason") else ""))
        return 0 if final["state"] == "done" else EXIT_ABORTED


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
        if args.action == "put":
            if not args.id:
                raise SystemExit("motiond models put FILE (a file models get ID --out FILE wrote)")
            return "models/put", {**read_model_file(args.id), **({"activate": True} if args.activate else {})}
        if not args.id:
            raise SystemExit(f"motiond models {args.action} ID")
        if args.action == "update":
            if not args.demos:
                raise SystemExit("motiond models update ID DEMO [DEMO ...]")
            return "models/update", {"id": args.id, "demos": args.demos}
        return f"models/{args.action}", {"id": args.id}
    if args.cmd == "record":
        if args.action == "start":
            req = {k: v for k, v in (("robot", args.robot), ("input", args.input), ("label", args.label),
                                     ("source", args.source), ("frame", args.frame)) if v is not None}
            if args.joints:
                req["joints"] = args.joints.split(",") if "," in args.joints else args.joints
            return "record/start", req
        if not args.session:
            raise SystemExit(f"motiond record {args.action} SESSION (the id record start printed)")
        req = {"session": args.session}
        if args.action == "stop" and args.smoothing:
            try:
                req["smoothing"] = json.loads(args.smoothing)
            except json.JSONDecodeError as e:
                raise SystemExit(f"motiond: --smoothing: not JSON ({e.msg})") from None
        return f"record/{args.action}", req
    if args.cmd == "check":
        req = {"robot": args.robot, "trajectory": read_plan_file(args.file)}
        if args.obstacles:
            try:
                obs = json.loads(Path(args.obstacles).read_text())
            except (FileNotFoundError, json.JSONDecodeError) as e:
                raise SystemExit(f"motiond: {args.obstacles}: {e}") from None
            req["obstacles"] = obs.get("obstacles") if isinstance(obs, dict) else obs
        return "check", req
    if args.cmd == "plans":
        if args.action == "list":
            return "plans/list", {"model": args.model} if args.model else {}
        if not args.id:
            raise SystemExit(f"motiond plans {args.action} ID")
        return f"plans/{args.action}", {"id": args.id}
    if args.cmd == "robots":
        return f"robots/{args.robot}/describe", {}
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
    if service == "record/start":
        return f"recording {r['session']} (record stop {r['session']} to keep it, record cancel to drop it)"
    if service == "record/stop":
        d = r["demo"]
        return (f"demo {d['id']}: {d.get('samples')} samples over {float(d.get('duration', 0)):.2f} s of "
                f"{len(d.get('joint_names') or [])} joints" if isinstance(d, dict) else f"demo {d}")
    if service == "check":
        return "safe" if r["ok"] else f"UNSAFE: {first_failure(r)}"
    if service == "plans/list":
        lines = [f"{p['id']}  {p.get('model') or '-':<12} {p.get('name') or '':<12} "
                 f"{'unchecked' if p.get('ok') is None else 'safe' if p['ok'] else 'UNSAFE'}" for p in r["plans"]]
        return "\n".join(lines) or "(no plans)"
    if service.startswith("robots/"):
        lim, vel = r.get("position_limits") or {}, r.get("velocity_limits") or []

        def num(x):
            return "-" if x is None else f"{float(x):.3g}"
        lines = [f"{r.get('name', service.split('/')[1])}: {len(r['joint_names'])} joints, end effector "
                 f"{r.get('end_effector')}"]
        for i, j in enumerate(r["joint_names"]):
            lo, hi = (lim.get(k) or [None] * len(r["joint_names"]) for k in ("lower", "upper"))
            lines.append(f"  {j:<24} [{num(lo[i])}, {num(hi[i])}]  velocity {num(vel[i] if i < len(vel) else None)}")
        if r.get("groups"):
            lines.append("groups: " + "; ".join(f"{g}: {', '.join(js)}" for g, js in r["groups"].items()))
        return "\n".join(lines)
    if service == "plan":
        t, q = r["t"], r["positions"]
        check = r.get("check")
        verdict = (f"not checked: {r.get('unchecked') or 'no robot'}" if check is None
                   else ("safe" if check["ok"] else "UNSAFE"))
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
