"""Logging must not slow the services: plan latency over Zenoh with rerun saving vs off."""

from __future__ import annotations

import tempfile

import numpy as np

from benches.common import loopback_endpoint, best_of, row
from daemon.client import Client
from daemon.config import Config
from daemon.server import Daemon

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])


def plan_latency(mode: str) -> float:
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-"), rerun={"mode": mode})
    with Daemon(cfg) as d, Client([ep]) as c:
        t = np.linspace(0, 2, 200)
        q = DEFAULT + np.outer(t / 2, [0.3, 0.1, 0, 0.1, 0, 0, 0])
        demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": q})["id"]
        c.call("learn", {"learner": "dmp", "demos": [demo]})
        c.call("plan", {})
        d.viz.flush(timeout=60)      # steady state: the logging process has started and caught up
        lat = best_of(lambda: c.call("plan", {}), repeat=5, number=10)
        d.viz.flush()
    return lat


def rows() -> list[dict]:
    on, off = plan_latency("save"), plan_latency("off")
    return [row("plan_latency_rerun_on_vs_off", on, "the same daemon with rerun off", off,
                note="ratio ≈ 1 means logging costs the client nothing")]
