"""Stopping the daemon under load: SIGTERM to ``motiond run --simulate panda`` while two ``plan`` loops, a
5,000-episode ``refine`` and ``ik`` floods of 1,000 unreachable poses run and an execution is moving. Reported:
the seconds from SIGTERM to the process's exit (the brake to rest, ``{stop: true}``, the store closed), its exit
code, and whether the stored demo and model are there when the daemon starts again (nothing lost). The anchor is
the issue's bound, 1 s.

    python -m benches --only sigterm
"""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from benches.common import loopback_endpoint, row

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])


def _start(ep: str, data: str):
    from daemon.client import Client
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir", data,
                             "--simulate", "panda"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while True:
        try:
            with Client([ep], timeout=2) as c:
                c.call("info")
                return proc
        except Exception:  # noqa: BLE001 - not up yet
            if time.time() > deadline or proc.poll() is not None:
                proc.kill()
                raise
            time.sleep(0.3)


def rows() -> list[dict]:
    from daemon.client import Client
    ep, data = loopback_endpoint(), tempfile.mkdtemp(prefix="motiond-bench-sigterm-")
    proc = _start(ep, data)
    stop = threading.Event()
    try:
        with Client([ep], timeout=60) as c:
            t = np.linspace(0, 6, 601)
            s = t / 6
            X = DEFAULT + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [0.4, 0.2, 0, 0.2, 0, 0, 0])
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
            model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]

            def load(kind):
                far = {"positions": [[5.0, 0, 0]] * 1000, "orientations": [[1.0, 0, 0, 0]] * 1000}
                with Client([ep], timeout=60) as cc:
                    while not stop.is_set():
                        try:
                            if kind == "plan":
                                cc.call("plan", {"model": model, "goal": (X[-1] + 0.01).tolist()})
                            elif kind == "refine":
                                cc.call("refine", {"model": model, "rewards": [{"term": "effort"}], "episodes": 5000,
                                                   "max_seconds": 20})
                            else:
                                cc.call("ik", {"robot": "panda", "poses": far})
                        except Exception:  # noqa: BLE001 - refused or the daemon is gone
                            time.sleep(0.05)
            threads = [threading.Thread(target=load, args=(k,), daemon=True) for k in ("plan", "plan", "refine", "ik")]
            for th in threads:
                th.start()
            time.sleep(1.0)
            c.call("execute", {"plan": c.call("plan", {"model": model})["id"], "target": "panda"})
            time.sleep(1.5)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        took = time.monotonic() - t0
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
    ep2 = loopback_endpoint()                  # the old port may still be held by the kernel for a moment
    proc2 = _start(ep2, data)
    try:
        with Client([ep2], timeout=30) as c:
            kept = (demo in [d["id"] for d in c.call("demos/list")["demos"]]
                    and model in [m["id"] for m in c.call("models/list")["models"]])
    finally:
        proc2.terminate()
        proc2.wait(30)
    return [row("SIGTERM under load: to exit", took, "the issue's bound (1 s)", 1.0, exit_code=proc.returncode,
                kept_demo_and_model=kept)]
