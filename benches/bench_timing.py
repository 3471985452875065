"""What timing a plan to the limits costs: a 601-point panda DMP planned with ``timing: demo`` (the default: the
least uniform stretch that keeps the limits, then the gate) against the same plan with ``timing: exact`` (no
timing; the same gate), over Zenoh, in turns, p50 of each. Issue 43's target: ≤ 1.2×.

    python -m benches --only timing

Each round plans to a goal of its own, with both timings in turn, so a slow spell of the machine falls on both
alike. The 6 s demo is planned in 0.3 s (601 points as asked), too fast for the panda, so ``demo`` really
stretches it (the stretch is in the notes; the stretched plan has as many more points) and ``exact`` fails its
check (the gate runs all the same).
"""

from __future__ import annotations

import tempfile
import time

import numpy as np

from benches.common import PANDA_ARM, PANDA_DEFAULT, loopback_endpoint, row
from daemon.client import Client
from daemon.config import Config
from daemon.server import Daemon

ROUNDS = 60


def rows() -> list[dict]:
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-timing-"),
                      rerun={"mode": "off"})
    d = Daemon(cfg).start()
    times = {"demo": [], "exact": []}
    stretch = []
    try:
        with Client([ep], timeout=60) as c:
            t = np.linspace(0, 6.0, 601)
            s = t / 6.0
            step = np.array([0.6, 0.3, 0.2, 0.4, 0.2, 0.3, 0.2])
            X = np.asarray(PANDA_DEFAULT) + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, step)
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA_ARM, "t": t, "positions": X})["id"]
            model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
            rng = np.random.default_rng(0)
            goal = np.asarray(PANDA_DEFAULT) + step
            for k in range(ROUNDS + 10):                   # the first 10 warm the caches and pools
                req = {"model": model, "dt": 0.3 / 600, "duration": 0.3, "goal": goal + rng.uniform(-0.02, 0.02, 7)}
                for timing in ("demo", "exact"):
                    t0 = time.perf_counter()
                    reply = c.call("plan", {**req, "timing": timing})
                    if k >= 10:
                        times[timing].append(time.perf_counter() - t0)
                    if timing == "demo" and k >= 10:
                        stretch.append(float((reply.get("timing") or {}).get("stretch", 1.0)))
    finally:
        d.stop()
    demo_p50, exact_p50 = float(np.median(times["demo"])), float(np.median(times["exact"]))
    return [row("plan with timing demo (stretched to the limits), a 601-point panda plan asked too fast (p50)", demo_p50,
                "the same plan with timing exact (target ≤ 1.2×)", exact_p50,
                over_anchor=round(demo_p50 / exact_p50, 3), stretch_median=round(float(np.median(stretch)), 3),
                rounds=ROUNDS)]
