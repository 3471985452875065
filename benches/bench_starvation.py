"""Executions that never starve: command period and joint-state staleness of a running execution, idle, while
heavy requests run (4 refines and an ``ik`` of 1,000 unreachable poses), and while a viewer's heaviest allowed
requests run in a loop (coupled plans, checks among 200 boxes, ik floods, info with 60 KB of tiny maps: issue
40's attack), and beside a viewer's checks of 300,000 points as nested lists (22 MB each), in one daemon, one run.

    python -m benches --only starvation

The daemon runs in this process with its simulated panda at 100 Hz (the simulator feeds the executor
in-process; its command points come back in-process too), so every command point and every joint state the
executor takes is time-stamped where it happens. The anchor is the same 6 s execution with nothing else
running; the row's ratio is idle p99 / loaded p99 of the command period (1.0: the load costs nothing). Also
reported: the worst period, the oldest joint state the executor saw at a command point, how each execution
ended (an abort as stale would be the daemon's own latency), how many refines were answered at once
with ``conflict`` busy or ran, and how often the simulated robot ran out of points (``follower_held``: a point
that came after the segment before it had ended, so the reference held still in between: stop-and-go).
"""

from __future__ import annotations

import tempfile
import threading
import time

import numpy as np

from benches.common import loopback_endpoint, row
from daemon.client import Client, RemoteError
from daemon.config import Config
from daemon.server import Daemon

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])


def _plan(duration: float = 6.0, n: int = 601):
    t = np.linspace(0.0, duration, n)
    s = t / duration
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    X = DEFAULT + np.outer(mj, [0.4, 0.2, 0.0, 0.2, 0.0, 0.0, 0.0])
    return {"joint_names": PANDA, "t": t, "positions": X}


def _watch(d, c, plan) -> dict:
    """Execute ``plan`` and time-stamp its command points and the executor's joint-state age at each."""
    stamps, ages = [], []

    def on_command(msg, key):
        if "positions" in msg:
            stamps.append(time.perf_counter())
            _, age = d.executor.states.latest("panda", PANDA)
            ages.append(age)
    d.local_commands.setdefault("panda", []).append(on_command)
    done = threading.Event()
    final = {}

    def on_progress(b, k):
        from daemon import codec
        m = codec.unpack(b, 1 << 30, check=False)
        if m.get("state") in ("done", "aborted"):
            final.update(m)
            done.set()
    follower = d.simulators["panda"].follower
    try:
        d.simulators["panda"].set_state(PANDA, list(DEFAULT))
        time.sleep(0.3)
        held = follower.starved
        reply = c.call("execute", {"plan": plan, "target": "panda"})
        sub = c.bus.subscribe(f"motiond/executions/{reply['execution']}", on_progress)
        done.wait(60)
        c.bus.unsubscribe(sub)
    finally:
        d.local_commands["panda"].remove(on_command)
    periods = np.diff(stamps) * 1e3
    return {"p50": float(np.median(periods)), "p99": float(np.percentile(periods, 99)),
            "max": float(periods.max()), "age_max": float(np.max(ages) * 1e3) if ages else float("nan"),
            "state": final.get("state", "no end"), "reason": final.get("reason", ""),
            "held": int(follower.starved - held)}


def rows() -> list[dict]:
    ep = loopback_endpoint()
    data = tempfile.mkdtemp(prefix="motiond-bench-starve-")
    cfg = Config.load(None, listen=[ep], data_dir=data, simulate=["panda"], sim_rate=100.0, rerun={"mode": "off"})
    d = Daemon(cfg).start()
    try:
        with Client([ep], timeout=120) as c:
            plan = _plan()
            idle = _watch(d, c, plan)
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": plan["t"],
                                        "positions": plan["positions"]})["id"]
            model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
            outcomes = []

            def heavy(service, req):
                try:
                    with Client([ep], timeout=120) as cc:
                        r = cc.call(service, req)
                        outcomes.append(r.get("stopped", service))
                except RemoteError as e:
                    outcomes.append(e.code)
            load = [("refine", {"model": model, "rewards": [{"term": "effort"}], "episodes": 5000,
                                "max_seconds": 8})] * 4
            load.append(("ik", {"robot": "panda",
                                "poses": [{"position": [3.0, 0.0, 0.0], "orientation": [0, 0, 0, 1]}] * 1000}))
            threads = [threading.Thread(target=heavy, args=h, daemon=True) for h in load]
            for th in threads:
                th.start()
            time.sleep(1.0)
            loaded = _watch(d, c, plan)
            for th in threads:
                th.join(120)
            viewer = _beside_viewer([ep, model], lambda: _watch(d, c, plan), 1.0)
            # its first checks are being decoded and gated when the execution starts
            big = _beside_viewer(["--big", ep, "300000"], lambda: _watch(d, c, plan), 2.0)
    finally:
        d.stop()
    return [row("execution under load: command p99", loaded["p99"] / 1e3,
                "the same execution, idle (p99)", idle["p99"] / 1e3,
                idle_p50_ms=idle["p50"], loaded_p50_ms=loaded["p50"], loaded_max_ms=loaded["max"],
                idle_max_ms=idle["max"], state_age_max_ms=loaded["age_max"], idle_state_age_max_ms=idle["age_max"],
                idle_end=idle["state"], loaded_end=f"{loaded['state']} {loaded['reason']}".strip(),
                follower_held=loaded["held"], idle_follower_held=idle["held"],
                heavy=",".join(sorted(map(str, outcomes)))),
            row("execution under a viewer's requests: command p99", viewer["p99"] / 1e3,
                "the same execution, idle (p99)", idle["p99"] / 1e3, loaded_p50_ms=viewer["p50"],
                loaded_max_ms=viewer["max"], state_age_max_ms=viewer["age_max"],
                loaded_end=f"{viewer['state']} {viewer['reason']}".strip(), requests=viewer["requests"],
                follower_held=viewer["held"]),
            row("execution beside a viewer's 22 MB nested-list checks: command p99", big["p99"] / 1e3,
                "the same execution, idle (p99)", idle["p99"] / 1e3, loaded_p50_ms=big["p50"],
                loaded_max_ms=big["max"], state_age_max_ms=big["age_max"],
                loaded_end=f"{big['state']} {big['reason']}".strip(), checks_answered=big["requests"],
                follower_held=big["held"])]


def viewer_process(*args: str):
    """A viewer of this module in a process of its own (an attacker's packing and unpacking is not this daemon's
    work): ``EP MODEL`` for :func:`_viewer`, ``--big EP N`` for :func:`_big_viewer`. It prints a line once its
    loops run, and how many requests ended once its stdin closes."""
    import subprocess
    import sys
    return subprocess.Popen([sys.executable, "-m", "benches.bench_starvation", *args], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


def _beside_viewer(args: list[str], watch, settle: float) -> dict:
    """``watch()`` (the execution) while :func:`viewer_process` ``args`` loops, ``settle`` seconds after its loops
    began; watch()'s figures and how many of the viewer's requests were answered (or refused) meanwhile."""
    child = viewer_process(*args)
    try:
        assert child.stdout.readline().strip(), "the viewer process did not start"
        time.sleep(settle)
        out = watch()
    finally:
        child.stdin.close()              # the viewer stops at the end of its input
        n = child.stdout.read().split()
        child.wait(120)
    return {**out, "requests": int(n[-1]) if n else 0}


def _loops(ep: str, calls, first_line) -> None:
    """Each of ``calls`` (a function of a client) in a loop, on a client of its own, until stdin closes; prints
    ``first_line`` once they run, then how many requests ended."""
    import sys
    stop, ended = threading.Event(), [0]

    def loop(call):
        with Client([ep], timeout=120) as c:
            while not stop.is_set():
                try:
                    call(c)
                except (RemoteError, OSError):
                    pass
                ended[0] += 1
    threads = [threading.Thread(target=loop, args=(call,), daemon=True) for call in calls]
    for th in threads:
        th.start()
    print(first_line, flush=True)
    sys.stdin.read()
    stop.set()
    for th in threads:
        th.join(120)
    print(ended[0], flush=True)


def _viewer(ep: str, model: str) -> None:
    """Issue 40's viewer (read, plan and check services only), four loops: coupled plans (integrated step by
    step), checks of a 3,000-point sweep among 200 boxes, ik of 2,000 unreachable poses, and info with 60 KB of
    tiny maps."""
    import msgpack
    t = np.linspace(0, 6, 3000)
    sweep = {"joint_names": PANDA, "t": t, "positions": DEFAULT + np.outer(np.sin(t), [0.3, 0.2, 0, 0.2, 0, 0, 0])}
    boxes = [{"name": f"b{i}", "shape": "box", "size": [0.02, 0.02, 0.02],
              "pose": {"position": [0.6 + 0.01 * (i % 10), -0.5 + 0.05 * (i // 10), 0.1], "orientation": [0, 0, 0, 1]}}
             for i in range(200)]
    ball = [{"name": "ball", "shape": "sphere", "size": [0.05],
             "pose": {"position": [0.5, 0.0, 0.4], "orientation": [0, 0, 0, 1]}}]
    far = {"positions": [[5.0, 0, 0]] * 2000, "orientations": [[1.0, 0, 0, 0]] * 2000}
    requests = [("plan", {"model": model, "obstacles": ball, "coupling": True, "dt": 0.005}),
                ("check", {"robot": "panda", "trajectory": sweep, "obstacles": boxes}),
                ("ik", {"robot": "panda", "poses": far})]
    tiny = msgpack.packb({"x": [{}] * 60_000})
    calls = [lambda c, service=service, req=req: c.call(service, req) for service, req in requests]
    _loops(ep, calls + [lambda c: c.raw("info", tiny)], "loading")


def _big_viewer(ep: str, n: int) -> None:
    """A viewer that loops ``check`` requests of ``n`` points as nested lists (300,000: 22 MB, under
    max_payload); its first line is the payload's size (tests/realtime/test_viewer_load.py and the row above)."""
    from daemon import codec
    payload = codec.pack({"robot": "panda", "trajectory": {
        "joint_names": PANDA, "t": (np.arange(n) * 0.01).tolist(),
        "positions": (DEFAULT + 0.1 * np.random.default_rng(0).random((n, 7))).tolist()}})
    _loops(ep, [lambda c: c.raw("check", payload)], len(payload))


if __name__ == "__main__":
    import sys
    if sys.argv[1] == "--big":
        _big_viewer(sys.argv[2], int(sys.argv[3]))
    else:
        _viewer(sys.argv[1], sys.argv[2])
