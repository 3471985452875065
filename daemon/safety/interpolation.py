"""The interpolation contract: the curve a follower takes between command points (linear, or cubic Hermite
with the points' velocities), sampled densely, and the velocities and accelerations of that followed motion."""

from __future__ import annotations

import threading

import numpy as np

from .. import tall


def hermite(X0, V0, X1, V1, dt, s):
    """Points of the cubic Hermite segments at s ∈ [0, 1]; all arguments broadcast."""
    s2, s3 = s * s, s * s * s
    return ((2 * s3 - 3 * s2 + 1) * X0 + (s3 - 2 * s2 + s) * dt * V0 + (-2 * s3 + 3 * s2) * X1
            + (s3 - s2) * dt * V1)


def curve_samples(t, X, V, segs, counts, first: int):
    """Points on the followed curve: ``counts[i]`` of segment ``segs[i]`` at s = k / (counts[i] + first) — ``first = 1``:
    strictly inside the segment (k = 1 … n), ``first = 0``: from its start (k = 0 … n−1).
    Returns (positions (N, k), segment of each (N,), s of each (N,))."""
    counts = np.asarray(counts, dtype=np.int64)
    seg_of = np.repeat(segs, counts)
    k = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts) + first
    lam = k / np.repeat(counts + first, counts)
    if V is None:
        return X[seg_of] + lam[:, None] * (X[seg_of + 1] - X[seg_of]), seg_of, lam
    dt = (t[seg_of + 1] - t[seg_of])[:, None]
    return hermite(X[seg_of], V[seg_of], X[seg_of + 1], V[seg_of + 1], dt, lam[:, None]), seg_of, lam


def time_gradient(f: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``np.gradient(f, t, axis=0)`` for f (T, k), T ≥ 3 — its non-uniform second-order formula inside and the
    one-sided differences at the ends — without its generality's cost (65 → 38 µs for 601 × 7)."""
    dx = np.diff(t)
    dx1, dx2 = dx[:-1, None], dx[1:, None]
    span = dx1 + dx2
    out = np.empty(f.shape)
    np.multiply(f[:-2], -dx2 / (dx1 * span), out=out[1:-1])
    out[1:-1] += f[1:-1] * ((dx2 - dx1) / (dx1 * dx2))
    out[1:-1] += f[2:] * (dx1 / (dx2 * span))
    out[0] = (f[1] - f[0]) / dx[0]
    out[-1] = (f[-1] - f[-2]) / dx[-1]
    return out


MEMO_VALUES = 70_000         # positions (points × joints) up to which the last followed motion is kept
_last = threading.local()    # per thread: the last followed motion and copies of what it was computed from


def _same(a, b) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and a.shape == b.shape
                                         and np.array_equal(a, b))


def _frozen(tree):
    """``tree`` (nested tuples of arrays) as read-only views: a cached result nobody may change (views: an
    array of the caller's own that the result holds, its ``t``, stays writable for the caller)."""
    if isinstance(tree, np.ndarray):
        view = tree.view()
        view.setflags(write=False)
        return view
    return tuple(_frozen(x) for x in tree)


def followed_motion(t: np.ndarray, X: np.ndarray, V: np.ndarray | None):
    """:func:`_followed_motion`, computed once for the same points in a row: a plan's timing and its gate
    follow the same points (0.3 ms of a 601-point plan's 5 ms). The cache holds one entry per thread and
    compares the points by value (a few microseconds); what it returns is read-only."""
    t, X = np.asarray(t, dtype=float), np.asarray(X, dtype=float)
    V = None if V is None else np.asarray(V, dtype=float)
    last = getattr(_last, "entry", None)
    if last is not None and _same(t, last[0]) and _same(X, last[1]) and _same(V, last[2]):
        return last[3]
    out = _frozen(_followed_motion(t, X, V))
    # a long trajectory's copies are not kept: the cache is for plans, and holds at most ~2 MB per thread
    _last.entry = (t.copy(), X.copy(), None if V is None else V.copy(), out) if X.size <= MEMO_VALUES else None
    return out


def _followed_motion(t: np.ndarray, X: np.ndarray, V: np.ndarray | None):
    """What the robot follows between points (module docstring, "The interpolation contract").

    Returns S (T-1, k): a bound on |dq/ds| per segment and joint; velocity and acceleration
    samples as (values (N, k), index (N,), time (N,)) for the limit checks; and the positions
    the motion reaches *between* points (hermite: the extrema of each cubic, where its velocity
    is zero inside the segment; linear: none, a segment stays between its two points).

    The robot is at rest after the last point (the follower holds it there): the last sample
    of the accelerations is the stop from the final velocity within one more step of the
    last segment's length, so a plan that ends at full speed fails its acceleration limit."""
    T = X.shape[0]
    k = X.shape[1]
    none = (np.zeros((0, k)), np.zeros(0, int), np.zeros(0))
    if T < 2:
        z = np.zeros((0, k))
        return z, none, none, none
    dt = (t[1:] - t[:-1])[:, None]
    d = X[1:] - X[:-1]
    idx = np.arange(T)
    if V is None:
        vel = np.empty_like(X)
        vel[0] = 0.0
        np.divide(d, dt, out=vel[1:])                     # the chord of the segment arriving at each point
        acc = np.empty((T + 1, k))
        acc[0] = 0.0
        np.subtract(vel[1:], vel[:-1], out=acc[1:T])      # the robot starts at rest
        acc[1:T] /= dt
        acc[T] = -vel[-1] / dt[-1]                        # ... and stops after the last point
        acc_idx = np.concatenate([idx, [T - 1]])
        acc_t = np.concatenate([t, [t[-1]]])
        return np.abs(d), (vel, idx, t), (acc, acc_idx, acc_t), none
    c, v0, v1 = d / dt, V[:-1], V[1:]
    alpha = 3.0 * (v0 + v1) - 6.0 * c                  # v(s) = alpha s² + beta s + v0
    beta = 6.0 * c - 4.0 * v0 - 2.0 * v1
    with np.errstate(divide="ignore", invalid="ignore"):
        s_star = beta / (-2.0 * alpha)                 # ±inf or NaN where alpha = 0: never inside
        inside = (s_star > 0) & (s_star < 1)
        v_star = np.where(inside, (alpha * s_star + beta) * s_star + v0, 0.0)
    abs0, abs1, abs_star = np.abs(v0), np.abs(v1), np.abs(v_star)
    ends = np.maximum(abs0, abs1)
    vmax = np.maximum(ends, abs_star)
    a0, a1 = beta / dt, (2 * alpha + beta) / dt
    amax = np.where(np.abs(a0) >= np.abs(a1), a0, a1)
    vsigned = np.where(abs_star >= ends, v_star, np.where(abs0 >= abs1, v0, v1))
    seg = idx[:-1]
    # the position extrema inside each segment: the roots of v(s) in (0, 1). One exists only where v changes
    # sign, or where its extremum inside reaches zero from v0's or v1's side: the roots are solved on those
    # segments' rows alone (most segments of a smooth plan have none)
    maybe = (v0 * v1 < 0) | (inside & ((v_star * v0 <= 0) | (v_star * v1 <= 0)))
    rows_c = np.flatnonzero(tall.rows(np.any, maybe))
    pos, pidx, ptime = [], [], []
    if rows_c.size:
        al, be, w0 = alpha[rows_c], beta[rows_c], v0[rows_c]
        with np.errstate(divide="ignore", invalid="ignore"):
            disc = be * be - 4 * al * w0
            sq = np.sqrt(np.maximum(disc, 0.0))
            quad = al != 0
            r1 = np.where(quad, (-be - sq) / (2 * al), np.where(be != 0, -w0 / be, -1.0))
            r2 = np.where(quad, (-be + sq) / (2 * al), -1.0)
            r1 = np.where(quad & (disc < 0), -1.0, r1)
            r2 = np.where(quad & (disc < 0), -1.0, r2)
        for r in (r1, r2):
            ok = np.isfinite(r) & (r > 0) & (r < 1)
            sel = np.nonzero(ok.any(axis=1))[0]
            if sel.size == 0:
                continue
            rows = rows_c[sel]
            rs = np.where(ok[sel], r[sel], 0.0)               # s = 0: the segment's first point, already checked
            P = hermite(X[rows], V[rows], X[rows + 1], V[rows + 1], dt[rows], rs)
            pos.append(P)
            pidx.append(rows)
            ptime.append(t[rows] + rs.max(axis=1) * dt[rows, 0])
    between = (np.vstack(pos), np.concatenate(pidx), np.concatenate(ptime)) if pos else none
    acc = np.vstack([amax, -V[-1:] / dt[-1]])               # the stop after the last point
    return (vmax * dt, (vsigned, seg, t[:-1]),
            (acc, np.concatenate([seg, [T - 1]]), np.concatenate([t[:-1], [t[-1]]])), between)

