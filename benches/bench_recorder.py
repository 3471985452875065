"""The recorder keeps up with 4 robots publishing joint states at 1 kHz for 10 s each (at once)."""

from __future__ import annotations

import os
import tempfile
import threading
import time

from benches.common import loopback_endpoint, row
from daemon import codec
from daemon.client import Client
from daemon.config import Config
from daemon.server import Daemon

ROBOTS = {"panda": "panda_joint1", "ur5": "shoulder_pan_joint", "tiago": "arm_1_joint", "talos": "arm_left_1_joint"}


def rows(seconds: float = float(os.environ.get("MOTIOND_BENCH_RECORD_S", "10")), rate: float = 1000.0) -> list[dict]:
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-"))
    out = []
    with Daemon(cfg) as d, Client([ep], timeout=120) as c:
        for r in ROBOTS:
            d.robots.get(r)           # load the models before the clock starts
        sessions = {r: c.call("record/start", {"robot": r, "input": "joint"})["session"] for r in ROBOTS}
        time.sleep(0.3)
        sent = {}

        def publish(robot, joint):
            key = f"motiond/robots/{robot}/joint_states"
            n, t0 = 0, time.perf_counter()
            while True:
                due = t0 + n / rate
                now = time.perf_counter()
                if due - t0 >= seconds:
                    break
                if due > now:
                    time.sleep(due - now)
                c.bus.publish(key, codec.pack({"t": time.time(), "names": [joint], "positions": [n * 1e-4]}))
                n += 1
            sent[robot] = n
        threads = [threading.Thread(target=publish, args=item) for item in ROBOTS.items()]
        t0 = time.perf_counter()
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        elapsed = time.perf_counter() - t0
        t_last_sent = time.time()
        stored = {}
        lag = 0.0
        for r, sid in sessions.items():
            demo = c.call("record/stop", {"session": sid, "smoothing": "none"})["demo"]
            stored[r] = demo["samples"]
            lag = max(lag, time.time() - t_last_sent)
        total_sent, total_got = sum(sent.values()), sum(stored.values())
        out.append(row("recorder_4_robots_1kHz", elapsed / max(total_got, 1), "target: no sample lost",
                       elapsed / max(total_sent, 1), sent=total_sent, received=total_got,
                       lost=total_sent - total_got, samples_per_s=total_got / elapsed,
                       stop_lag_s=lag))
    return out
