"""Timing helpers shared by the benchmarks."""

from __future__ import annotations

import time


def best_of(fn, repeat: int = 7, number: int | None = None, budget: float = 0.3) -> float:
    """Best per-call time in [s] of ``fn()`` over ``repeat`` rounds (calls per round sized to ``budget``)."""
    if number is None:
        t0 = time.perf_counter()
        fn()
        one = max(time.perf_counter() - t0, 1e-7)
        number = max(1, min(1000, int(budget / repeat / one)))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def best_of_interleaved(fns, repeat: int = 7, budget: float = 0.3) -> list[float]:
    """Best per-call time in [s] of each of ``fns`` with their rounds taken in turn (a round of each, then the
    next), so a slow spell of a shared machine falls on both columns of a ratio and not on one."""
    numbers = []
    for fn in fns:
        t0 = time.perf_counter()
        fn()
        one = max(time.perf_counter() - t0, 1e-7)
        numbers.append(max(1, min(1000, int(budget / repeat / one))))
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for i, (fn, number) in enumerate(zip(fns, numbers)):
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            best[i] = min(best[i], (time.perf_counter() - t0) / number)
    return best


def row(name: str, motiond_s: float, anchor: str, anchor_s: float, **extra) -> dict:
    return {"name": name, "motiond_s": motiond_s, "anchor": anchor, "anchor_s": anchor_s,
            "ratio": anchor_s / motiond_s if motiond_s > 0 else float("inf"), **extra}


def loopback_endpoint() -> str:
    """A free loopback Zenoh endpoint."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


PANDA_ARM = [f"panda_joint{i}" for i in range(1, 8)]
PANDA_DEFAULT = [0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398]


def seed(c, library_demos: int = 4, label: str | None = None) -> dict:
    """A panda reach demo with its active DMP, and four labelled pen strokes ("a", "b") with a motion library
    learned from the first ``library_demos``; returns their ids."""
    import numpy as np
    t = np.linspace(0, 1, 51)
    q = np.array(PANDA_DEFAULT) + np.outer(t, [0.3, 0.1, 0, 0.1, 0, 0, 0])
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA_ARM, "t": t, "positions": q,
                                **({"label": label} if label else {})})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    strokes = []
    for k in range(4):
        tt = np.linspace(0, 1, 40)
        shape = np.sin(np.pi * tt) if k % 2 else np.sin(2 * np.pi * tt)
        strokes.append(c.call("demos/add", {"joint_names": ["x", "y"], "t": tt, "label": "ab"[k % 2],
                                            "positions": np.stack([tt, (1 + 0.1 * k) * shape], 1)})["id"])
    library = c.call("learn", {"learner": "motion_library", "demos": strokes[:library_demos], "activate": False,
                               "params": {"samples": 30, "d": 2}})["model"]["id"]
    return {"demo": demo, "model": model, "library": library, "strokes": strokes}
