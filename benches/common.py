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


def row(name: str, motiond_s: float, anchor: str, anchor_s: float, **extra) -> dict:
    return {"name": name, "motiond_s": motiond_s, "anchor": anchor, "anchor_s": anchor_s,
            "ratio": anchor_s / motiond_s if motiond_s > 0 else float("inf"), **extra}


def loopback_endpoint() -> str:
    """A free loopback Zenoh endpoint."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"
