"""Braking: stopping along the path the gate checked, within the acceleration limits, then ``{stop: true}``."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .. import handoff
from ..safety import hermite
from .options import follower_lag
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


BRAKE_STEP = 0.01     # [s] between brake points (at most: a stop shorter than 4 steps has 4 points)
MAX_BRAKE_S = 10.0    # [s] the longest brake: a stop slower than this is the plan's own end instead
MAX_COMMITTED_S = 0.5  # [s] the longest a brake waits for the follower to finish the segment it is on
ESTIMATE_AHEAD_S = 0.02  # [s] a long segment's brake starts this much past where the follower is estimated
SEARCH_STEPS = 8      # bisection steps of log(deceleration) between 0.1 and 50 /s: within 2.5 % of the best


@dataclass
class Brake:
    """A stop along the path from the last point sent: brake points at ``taus`` [s] after its plan time ``p_s``."""
    i: int                     # the last point sent: the brake continues the curve from it
    p_s: float                 # its plan time [s]
    r: float                   # the time-scaling's deceleration: ṗ = 1 − r·τ [1/s]
    taus: np.ndarray           # (k,) [s] of each brake point after p_s (the last one at rest)
    p: np.ndarray              # (k,) plan times the brake points are on the path at
    X: np.ndarray              # (k, n) their positions
    V: np.ndarray | None       # (k, n) their velocities (None: linear interpolation)
    ratio: float               # the largest commanded |acceleration| over its limit, junction included
    within_limits: bool        # ratio ≤ 1: no deceleration within the limits stops the robot on the path

    @property
    def seconds(self) -> float:
        return float(self.taus[-1])

    @property
    def p_end(self) -> float:
        """The plan time where the robot comes to rest."""
        return float(self.p[-1])


def profile(ex: Execution, i: int, r: float, t, X, V, p_s: float | None = None):
    """Brake points for deceleration ``r`` from point ``i`` (or plan time ``p_s`` on the segment before it):
    (taus, p, positions, velocities or None)."""
    p_s, t_end = float(t[i]) if p_s is None else float(p_s), float(t[-1])
    T = 1.0 / r
    h = min(BRAKE_STEP, T / 4)
    taus = np.arange(1, int(math.ceil(T / h - 1e-9)) + 1) * h
    taus[-1] = T
    p = np.minimum(p_s + taus - 0.5 * r * taus ** 2, t_end)
    sdot = np.maximum(1.0 - r * taus, 0.0)
    P, dP = path_of(t, X, V, p)
    if V is None:      # linear: a corner of the path is sent as a point of its own, so no corner is cut
        corners = t[(t > p_s) & (t < p[-1])]
        if corners.size:
            tau_c = (1 - np.sqrt(np.maximum(1 - 2 * r * (corners - p_s), 0))) / r
            order = np.argsort(np.concatenate([taus, tau_c]), kind="stable")
            taus = np.concatenate([taus, tau_c])[order]
            p = np.concatenate([p, corners])[order]
            P = np.vstack([P, X[np.searchsorted(t, corners)]])[order]
        return taus, p, P, None
    return taus, p, P, dP * sdot[:, None]


def commanded_acceleration(t, X, V, i: int, taus, p, P, W, start=None) -> np.ndarray:
    """(n,) the largest |acceleration| of the command stream from point ``i`` through the brake points to rest,
    under the interpolation contract. Hermite: the cubic of each segment (its acceleration is linear in s, so its
    ends bound it), the junction at point i included. Linear: the change of chord velocity at each brake point
    over the segment arriving there, as the gate measures a linear plan; at the path's own corners the change of
    direction is the plan's, which the gate accepted, so only the brake's slowing down is judged there."""
    tt = np.concatenate([[t[i]], t[i] + taus])
    dt = np.diff(tt)[:, None]
    q_s, v_s = (X[i], None if V is None else V[i]) if start is None else start
    Q = np.vstack([q_s[None], P])
    dq = Q[1:] - Q[:-1]
    if V is not None:
        Wq = np.vstack([v_s[None], W])
        a0 = (6 * dq - 2 * dt * (2 * Wq[:-1] + Wq[1:])) / dt ** 2
        a1 = (-6 * dq + 2 * dt * (Wq[:-1] + 2 * Wq[1:])) / dt ** 2
        return np.maximum(np.abs(a0).max(axis=0), np.abs(a1).max(axis=0))
    chords = dq / dt
    corner = np.isin(p[:-1], t)                           # brake points that are corners of the path
    speed = np.linalg.norm(chords, axis=1)
    change = np.where(corner[:, None],
                      np.abs(speed[1:] - speed[:-1])[:, None] * np.abs(chords[1:]) / np.maximum(speed[1:], 1e-12)[:, None],
                      np.abs(chords[1:] - chords[:-1]))
    out = (change / dt[1:]).max(axis=0, initial=0.0)
    return np.maximum(out, np.abs(chords[-1]) / dt[-1, 0])  # ... and at rest after the last point


def plan_brake(ex: Execution, i: int | None = None, p_s: float | None = None) -> Brake:
    """The fastest stop along the path from the last point sent (``ex.index``, or ``i``) that keeps every joint's
    commanded acceleration within its limit, the junction at that point included: the time-scaling ṗ = 1 − r·τ
    from the point's plan time, r the largest of a bisection between a stop at the path's end (or in
    MAX_BRAKE_S) and one in 20 ms. Velocities are the path's scaled by ṗ ≤ 1: within the limits the gate
    checked. When no r keeps the accelerations (a path at its limits), the slowest stop is taken and
    ``within_limits`` says so."""
    with ex.lock:
        t, X, V = ex.t, ex.X, ex.V
    i = max(0, min(ex.index if i is None else i, len(t) - 2))
    start = None
    if p_s is not None:              # from where the follower is on the segment to point i: its path state there
        q, v = path_of(t, X, V, np.array([p_s]))
        start = (q[0], None if V is None else v[0])
    amax = ex.amax if ex.amax is not None else np.full(X.shape[1], np.inf)
    lim = np.isfinite(amax) & (amax > 0)
    left = max(float(t[-1] - (t[i] if p_s is None else p_s)), 1e-3)
    r_lo, r_hi = max(1.0 / (2 * left), 1.0 / MAX_BRAKE_S), 50.0
    if r_lo >= r_hi:
        r_lo = r_hi

    def ratio(r):
        taus, p, P, W = profile(ex, i, r, t, X, V, p_s)
        a = commanded_acceleration(t, X, V, i, taus, p, P, W, start)
        return (float(np.max(a[lim] / amax[lim])) if lim.any() else 0.0), (taus, p, P, W)

    best = None
    if not lim.any():
        best = (r_hi, *ratio(r_hi))              # no limits: at rest in 20 ms
    else:
        lo, hi = math.log(r_lo), math.log(r_hi)
        found = ratio(r_hi)
        if found[0] <= 1.0 + 1e-6:
            best = (r_hi, *found)
        else:
            for _ in range(SEARCH_STEPS):
                mid = 0.5 * (lo + hi)
                found = ratio(math.exp(mid))
                if found[0] <= 1.0 + 1e-6:
                    best, lo = (math.exp(mid), *found), mid
                else:
                    hi = mid
            if best is None:
                best = (r_lo, *ratio(r_lo))
    r, worst, (taus, p, P, W) = best
    return Brake(i, float(t[i]) if p_s is None else float(p_s), float(r), taus, p, P, W, float(worst),
                 worst <= 1.0 + 1e-6)


def path(ex: Execution, p: np.ndarray):
    """Positions and velocities of the followed path (the interpolation contract) at plan times p."""
    return path_of(ex.t, ex.X, ex.V, p)


def path_of(t, Xp, Vp, p: np.ndarray):
    """:func:`path` of the points (t, Xp, Vp)."""
    i = np.clip(np.searchsorted(t, p, side="right") - 1, 0, len(t) - 2)
    dt = (t[i + 1] - t[i])[:, None]
    s = ((p - t[i])[:, None] / dt).clip(0, 1)
    X0, X1 = Xp[i], Xp[i + 1]
    if Vp is None:
        return X0 + s * (X1 - X0), (X1 - X0) / dt
    V0, V1 = Vp[i], Vp[i + 1]
    s2 = s * s                      # positions: the gate's own curve; velocities: its derivative / Δt
    dX = (6 * s2 - 6 * s) * (X0 - X1) + (3 * s2 - 4 * s + 1) * dt * V0 + (3 * s2 - 2 * s) * dt * V1
    return hermite(X0, V0, X1, V1, dt, s), dX / dt


def brake(d, ex: Execution) -> None:
    """Stream the rest of the path slowed down to rest (:func:`plan_brake`): command points on the same path,
    continuing the curve from the last point sent — its position, velocity and (within the limits) acceleration
    — so stopping never leaves the certified tube and never turns back.

    A follower reaches each point ``follower_lag`` after its plan time (the points it was sent ahead of that are
    queued: execution.lead and execution.lookahead). The first brake point goes out as the follower nears the
    last point sent (``i``), each next one as it nears the one before, ``lead_of``'s margin ahead: brake point
    k, on the path at p(τ_k) = t_i + τ_k − r τ_k²/2, has ``t`` = t_i + τ_k."""
    b = ex.brake
    if b is None or b.i != max(0, min(ex.index, len(ex.t) - 2)):     # planned ahead for another point: again
        b = plan_brake(ex)
    i = b.i                                              # the last point sent: the brake points' times follow it
    with ex.lock:
        t = ex.t
    opts = d.executor.opts if hasattr(d, "executor") else {"lead": 0.0}
    lag = follower_lag(opts, t)
    lead, lookahead = opts["lead"], opts.get("lookahead", 0.0)
    t0 = ex.started + float(t[i]) + lag                  # when the follower is at point i
    now = time.monotonic()
    if t0 - now > MAX_COMMITTED_S:
        # a long committed segment (a sparse plan): the follower would go on for seconds before the brake took
        # over — brake from where it is instead, at once: where the follower is, to within the streaming loop's
        # wake-up (WATCH_S) and a simulator's step, taken ESTIMATE_AHEAD_S further along, so the brake never
        # starts behind the follower and turns it back; on the segment it is on (the look-ahead may have sent
        # the point after it already)
        p_now = float(np.clip(now - ex.started - lag + ESTIMATE_AHEAD_S, t[0], t[i]))
        j = int(np.clip(np.searchsorted(t, p_now, side="left"), 1, i)) if i > 0 else 0
        b, t0 = plan_brake(ex, j, p_s=p_now), now
    interpolation = "linear" if b.V is None else "hermite"
    replace = t0 == now           # from where the follower is on its segment: this brake replaces it at once
    for k, tau in enumerate(b.taus):
        step = float(tau - (b.taus[k - 1] if k else 0.0))
        ahead = 0.0 if (replace and k == 0) else min(lead, 0.9 * step) + lookahead   # queued, as points are
        delay = t0 + (b.taus[k - 1] if k else 0.0) - ahead - time.monotonic()
        if delay > 0:
            handoff.sleep(delay)
        point = {"execution": ex.id, "index": i, "t": float(t[i]) + float(tau), "names": ex.names,
                 "positions": b.X[k].tolist(), "interpolation": interpolation, "stopping": True}
        if replace and k == 0:
            point["replace"] = True
        if b.V is not None:
            point["velocities"] = b.V[k].tolist()
        command(d, ex.robot, point)
    # the robot reaches the last point one step after it is sent; then one more joint state shows it at rest
    handoff.sleep(max(0.0, t0 + b.seconds + 0.03 - time.monotonic()))
    ex.stop_info = {"from": b.p_s, "to": b.p_end, "seconds": b.seconds, "deceleration": b.r,
                    "acceleration_ratio": b.ratio, "within_limits": b.within_limits}
