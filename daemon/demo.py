"""The main job (``make demo``): the daemon in-process on the embedded default, driven over Zenoh.

It adds a synthetic waving gesture (goal == start, the case where the classic
``(g − y0)`` DMP collapses), learns a DMP, plans it to a new goal and at twice the
duration, and prints a short summary.
"""

from __future__ import annotations

import socket
import tempfile
from pathlib import Path

import numpy as np

from .client import Client
from .codec import as_array
from .config import DEFAULT_ENDPOINT, Config
from .server import Daemon


def _endpoint() -> str:
    """The default endpoint, or a free loopback port when 7447 is taken."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", 7447))
            return DEFAULT_ENDPOINT
        except OSError:
            s.bind(("127.0.0.1", 0))
            return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def gesture(T: int = 200, duration: float = 2.0) -> dict:
    """A wave of a 3-joint arm: shoulder lifts and lowers, elbow and wrist wave twice."""
    t = np.linspace(0.0, duration, T)
    x = t / duration
    envelope = np.sin(np.pi * x) ** 2
    q = np.stack([0.6 * envelope, 0.4 * np.sin(4 * np.pi * x) * envelope,
                  0.3 * np.sin(4 * np.pi * x + 0.5) * envelope], axis=1) + np.array([0.0, 0.5, -0.2])
    return {"label": "wave", "joint_names": ["shoulder", "elbow", "wrist"], "t": t, "positions": q}


def main() -> int:
    data_dir = Path(".demo")
    data_dir.mkdir(exist_ok=True)
    data_dir = Path(tempfile.mkdtemp(prefix="run-", dir=data_dir))
    endpoint = _endpoint()
    cfg = Config.load(None, listen=[endpoint], data_dir=str(data_dir), name="demo")
    with Daemon(cfg), Client([endpoint]) as c:
        info = c.call("info")
        print(f"motiond {info['version']} on {endpoint}: learners {', '.join(info['learners'])}")
        g = gesture()
        demo = c.call("demos/add", g)["id"]
        print(f"demo {demo}: {len(g['t'])} samples of a {g['label']!r} gesture, goal == start")
        learned = c.call("learn", {"learner": "dmp", "demos": [demo]})
        m = learned["model"]
        rmse = np.array(learned["fit"]["rmse"]) / np.maximum(np.array(learned["fit"]["range"]), 1e-9)
        print(f"model {m['id']}: {learned['fit']['n_bases']} bases per joint, "
              f"reproduction RMSE {100 * rmse.max():.3f} % of the joint range")
        goal = (g["positions"][-1] + np.array([0.3, -0.2, 0.1])).tolist()
        for label, req in (("same movement", {}),
                           ("new goal", {"goal": goal, "goal_tolerance": 1e-3}),
                           ("twice as slow", {"duration": 4.0})):
            p = c.call("plan", req)
            t = as_array(p["t"], "t")
            q = as_array(p["positions"], "positions")
            print(f"plan {p['id']} ({label}): {len(t)} points, {t[-1]:.2f} s, stop {p['stop_reason']}, "
                  f"reached goal {p['reached_goal']}, end {np.round(q[-1], 3).tolist()}")
    print(f"data directory: {data_dir}")
    return 0
