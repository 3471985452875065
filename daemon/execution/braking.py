"""Braking: stopping along the path the gate checked, within the acceleration limits, then ``{stop: true}``."""

from __future__ import annotations

import math
import time

import numpy as np

from ..safety import hermite
from .outbox import command
from .state import Execution


def stop_robot(d, ex: Execution) -> None:
    """Bring the robot to rest: along its own checked path within its acceleration limits when it was
    moving along one (:func:`brake`), then ``{stop: true}`` (hold where you are)."""
    if ex.stopped:
        return
    ex.stopped = True
    try:
        if ex.index >= 0 and ex.index < len(ex.t) - 1:
            brake(d, ex)
    finally:
        command(d, ex.robot, {"execution": ex.id, "stop": True})


def stopping(ex: Execution, p0: float):
    """The stop along the path from plan time ``p0`` at full speed: the time-scaling ṗ = 1 − r·τ, with r
    the largest deceleration that keeps every joint within its acceleration limit given the path's own
    velocities and accelerations from p0 on (q̈ = a(p) ṗ² − v(p) r). Returns (r, stop time [s],
    plan time reached when at rest)."""
    i0 = int(np.searchsorted(ex.t, p0, side="right")) - 1
    i0 = max(0, min(i0, len(ex.t) - 2))
    dt = np.diff(ex.t[i0:])[:, None]
    dX = np.diff(ex.X[i0:], axis=0)
    v = np.abs(dX / dt).max(axis=0) if ex.V is None else \
        np.maximum(np.abs(ex.V[i0:]).max(axis=0), np.abs(dX / dt).max(axis=0))
    chord = dX / dt
    a = np.abs(np.diff(chord, axis=0) / dt[1:]).max(axis=0) if len(dt) > 1 else np.zeros_like(v)
    amax = ex.amax if ex.amax is not None else np.full(v.shape, np.inf)
    fin = np.isfinite(amax) & (v > 1e-9)
    if fin.any():
        head = np.maximum(amax[fin] - a[fin], 0.25 * amax[fin])       # what the path leaves of each limit
        r = float(np.min(head / v[fin]))
    else:
        r = 5.0                                                        # no limits: at rest in 0.2 s
    r = max(r, 1.0 / max(10.0, float(ex.t[-1])))                       # never slower than the plan itself
    return r, 1.0 / r, min(float(ex.t[-1]), p0 + 0.5 / r)


def path(ex: Execution, p: np.ndarray):
    """Positions and velocities of the followed path (the interpolation contract) at plan times p."""
    t = ex.t
    i = np.clip(np.searchsorted(t, p, side="right") - 1, 0, len(t) - 2)
    dt = (t[i + 1] - t[i])[:, None]
    s = ((p - t[i])[:, None] / dt).clip(0, 1)
    X0, X1 = ex.X[i], ex.X[i + 1]
    if ex.V is None:
        return X0 + s * (X1 - X0), (X1 - X0) / dt
    V0, V1 = ex.V[i], ex.V[i + 1]
    s2 = s * s                      # positions: the gate's own curve; velocities: its derivative / Δt
    dX = (6 * s2 - 6 * s) * (X0 - X1) + (3 * s2 - 4 * s + 1) * dt * V0 + (3 * s2 - 2 * s) * dt * V1
    return hermite(X0, V0, X1, V1, dt, s), dX / dt


def brake(d, ex: Execution) -> None:
    """Stream the rest of the path slowed down to rest: command points on the same path (sampled from the
    interpolation the gate checked), so stopping never leaves the certified tube.

    A follower is one segment behind the last point it was sent: its reference is now at plan time
    p0 = elapsed − Δt of the segment it is on. Each brake point is the path at the time-scaled
    p(τ + h), sent at τ, reached over h (its ``t`` is h after the previous point's)."""
    i = ex.index
    now = time.monotonic() - ex.started
    p0 = float(ex.t[0]) if i == 0 else float(np.clip(now - (ex.t[i] - ex.t[i - 1]), ex.t[i - 1], ex.t[i]))
    r, T, _ = stopping(ex, p0)
    h = min(0.01, T / 4)
    taus = np.arange(1, int(math.ceil(T / h)) + 1) * h
    taus[-1] = min(taus[-1], T)
    p = np.minimum(p0 + taus - 0.5 * r * taus ** 2, float(ex.t[-1]))
    sdot = np.maximum(1.0 - r * taus, 0.0)
    X, dX = path(ex, p)
    V = dX * sdot[:, None]
    if ex.V is None:      # linear: a corner of the path is sent as a point of its own, so no corner is cut
        corners = ex.t[(ex.t > p0) & (ex.t < p[-1])]
        if corners.size:
            tau_c = (1 - np.sqrt(np.maximum(1 - 2 * r * (corners - p0), 0))) / r
            taus = np.concatenate([taus, tau_c])
            order = np.argsort(taus, kind="stable")
            taus = taus[order]
            X = np.vstack([X, ex.X[np.searchsorted(ex.t, corners)]])[order]
    interpolation = "linear" if ex.V is None else "hermite"
    t0 = time.monotonic()
    for k, tau in enumerate(taus):
        delay = (taus[k - 1] if k else 0.0) - (time.monotonic() - t0)
        if delay > 0:
            time.sleep(delay)
        point = {"execution": ex.id, "index": i, "t": float(ex.t[i]) + float(tau), "names": ex.names,
                 "positions": X[k].tolist(), "interpolation": interpolation, "stopping": True}
        if ex.V is not None:
            point["velocities"] = V[k].tolist()
        command(d, ex.robot, point)
    # the robot reaches the last point one step after it is sent; then one more joint state shows it at rest
    time.sleep(max(0.0, float(taus[-1]) + h + 0.03 - (time.monotonic() - t0)))
    ex.stop_info = {"from": p0, "to": float(p[-1]), "seconds": float(T), "deceleration": float(r)}
