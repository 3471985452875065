"""The local commands: run the daemon, a Zenoh router, the in-process demo, the viewer, the plugin list."""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from pathlib import Path

from ..config import DEFAULT_ENDPOINT, RERUN_MODES, Config
from ..errors import StartError
from .command import Command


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
    from .calls import endpoint
    for option, values in (("--listen", args.listen), ("--connect", args.connect)):
        for value in values or []:
            endpoint(value, option)
    overrides = {"listen": args.listen, "connect": args.connect, "data_dir": args.data_dir,
                 "namespace": args.namespace, "name": args.name, "simulate": args.simulate, "mode": args.mode,
                 "zenoh_config": args.zenoh_config}
    cfg = Config.load(args.config, **overrides)
    if args.rerun is not None:                  # the mode only: port, url and keep stay as the file sets them
        cfg.rerun = {**cfg.rerun, "mode": args.rerun}
    if cfg.zenoh_config is None:
        _ports_free(cfg.listen if cfg.listen is not None else ([] if cfg.mode == "client" else [DEFAULT_ENDPOINT]))
    from ..server import Daemon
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
    from .calls import endpoint
    for option, values in (("--listen", args.listen), ("--connect", args.connect)):
        for value in values or []:
            endpoint(value, option)
    import threading
    from ..bus import open_router, router_config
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
    from ..plugins import PluginHost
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


def run_arguments(p) -> None:
    p.add_argument("--config", help="motiond TOML file (may point at a Zenoh json5 config)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"Zenoh listen endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to")
    p.add_argument("--data-dir", help="directory of the SQLite store (default ~/.local/share/motiond)")
    p.add_argument("--namespace", help="key-expression prefix (default motiond)")
    p.add_argument("--name", help="daemon name (liveliness token <ns>/alive/<name>)")
    p.add_argument("--simulate", action="append", metavar="ROBOT[:KIND]",
                   help="start a simulated ROBOT (repeatable); KIND is the simulator (default kinematic)")
    p.add_argument("--mode", choices=["peer", "client", "router"],
                   help="Zenoh mode (default peer; client: reach the others through a router, --connect it)")
    p.add_argument("--zenoh-config", help="a Zenoh json5 file (users, TLS, access control: docs/recipes/); "
                                          "--listen/--connect override its endpoints")
    p.add_argument("--rerun", choices=RERUN_MODES, metavar="MODE",
                   help="the rerun recording: save (default: a file per run in the data directory), serve, "
                        "connect (the other [rerun] keys from --config) or off (no viewer process)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")


def router_arguments(p) -> None:
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help=f"default {DEFAULT_ENDPOINT}")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="other routers to join")
    p.add_argument("--zenoh-config", help="a Zenoh json5 file (TLS, users, access control); endpoints override it")
    p.add_argument("--open", action="store_true",
                   help="listen beyond loopback without users or an ACL (anyone who reaches it may call every "
                        "daemon behind it)")


def plugins_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print the list as JSON")


def demo_arguments(p) -> None:
    p.add_argument("--simulator", default="kinematic", help="kinematic (default) or mujoco")


def cmd_demo(args) -> int:
    from ..demo import main as demo_main
    return demo_main(args.simulator)


def view_arguments(p) -> None:
    p.add_argument("--data-dir", help="the daemon's data directory (default ~/.local/share/motiond)")
    p.add_argument("--config", help="the daemon's motiond TOML file (its data directory)")


COMMANDS = [
    Command("run", "run the daemon", run_arguments, run=cmd_run, client=False),
    Command("router", "host a plain Zenoh router for daemons and clients on other machines", router_arguments,
            run=cmd_router, client=False),
    Command("plugins", "list the plugins that load and what they register", plugins_arguments, run=cmd_plugins,
            client=False),
    Command("demo", "the main job: run the whole loop in-process on the embedded default", demo_arguments,
            run=cmd_demo, client=False),
    Command("view", "open the rerun viewer on the daemon's recording", view_arguments, run=cmd_view, client=False),
]
