"""Timing a planned path to the robot's limits instead of refusing it (a plan's ``timing``).

* ``demo`` (the default): the learned or requested duration, stretched uniformly — the demonstrated velocity
  profile kept, as a DMP's τ does — by the least factor s ≥ 1 that keeps every velocity and acceleration limit of
  the motion the robot follows (the gate's own measure: :func:`daemon.safety.followed_motion` on the points and
  velocities, the stop after the last point included). Times scale by s, velocities by 1/s, accelerations by
  1/s²: the Hermite curves between points keep their shape, so the gate sees the limits hold.
* ``fastest``: time-optimal along the same path within the limits, by TOPP-RA (``toppra``; MoveIt uses TOTG and
  Ruckig for the same job), sampled at the plan's dt; the gate judges the Hermite curves through the samples, not
  TOPP-RA's spline, so the samples are then stretched by the least factor that keeps the gate's measure inside
  the limits (a few per cent where TOPP-RA switches between accelerating and braking).
* ``exact``: the duration as given; a plan that breaks a limit fails its check, naming the joint and the limit.

Velocity and acceleration only: jerk limits are not configured for any robot yet.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from . import tall
from .errors import BadRequest
from .safety import followed_motion, time_gradient

MODES = ("demo", "fastest", "exact")
MARGIN = 1.0 + 1e-6      # the least stretch lands this far inside the limits (rounding)
FASTEST_SHARE = 0.97     # TOPP-RA's limits: this share of the robot's (the gate judges the curves through samples)
MAX_STRETCH = 1000.0     # a plan that must be slowed more than this is refused (a goal far away at dt 0.02)


@dataclass
class Timing:
    """What timing did to a plan: the reply's ``timing``."""
    mode: str
    requested: float          # [s] the duration the model planned
    duration: float           # [s] the duration now
    stretch: float            # duration / requested
    limiting: str | None      # "panda_joint4 acceleration": the limit that set it (None: no limit reached)

    def wire(self) -> dict:
        return {"mode": self.mode, "requested": self.requested, "duration": self.duration,
                "stretch": self.stretch, "limiting": self.limiting}


def limits_of(joints) -> tuple[np.ndarray, np.ndarray]:
    """(velocity, acceleration) limits of ``joints`` (inf where none)."""
    return (np.array([j.velocity for j in joints], dtype=float),
            np.array([j.acceleration for j in joints], dtype=float))


def limit_ratio(names, joints, t, X, V) -> tuple[float, str | None]:
    """How close the followed motion comes to the limits: the largest of |v|/v_max and sqrt(|a|/a_max) over
    joints and samples (the time factor that would just reach it), and which limit that is."""
    vmax, amax = limits_of(joints)
    _, (vel, _, _), (acc, _, _), _ = followed_motion(t, X, V)
    # each joint's largest |v| and |a| (tall.columns: numpy reduces a tall array along its rows in short loops)
    top_v, top_a = (tall.columns(np.max, np.abs(S)) if len(S) else np.zeros(S.shape[1]) for S in (vel, acc))
    with np.errstate(divide="ignore", invalid="ignore"):
        rv = np.where(np.isfinite(vmax), top_v / vmax, 0.0)
        ra = np.where(np.isfinite(amax), top_a / amax, 0.0)
    rv, ra = np.nan_to_num(rv), np.sqrt(np.nan_to_num(ra))
    jv, ja = int(np.argmax(rv)), int(np.argmax(ra))
    if rv[jv] >= ra[ja]:
        return float(rv[jv]), (f"{names[jv]} velocity" if rv[jv] > 0 else None)
    return float(ra[ja]), f"{names[ja]} acceleration"


def least_stretch(names, joints, t, X, V) -> tuple[float, str | None]:
    """The least s ≥ 1 that keeps the followed motion within the velocity and acceleration limits, and the limit
    that sets it ("<joint> velocity" / "<joint> acceleration"; None when s = 1 with room to spare)."""
    ratio, limiting = limit_ratio(names, joints, t, X, V)
    return (ratio * MARGIN, limiting) if ratio > 1.0 else (1.0, None)


def stretched(t, X, V, A, s: float):
    """The same points at times t·s: velocities /s, accelerations /s²."""
    return t[0] + (t - t[0]) * s, X, None if V is None else V / s, None if A is None else A / s ** 2


@functools.lru_cache(maxsize=64)
def _constraints(vmax: bytes, amax: bytes) -> tuple:
    """TOPP-RA's joint velocity and acceleration constraints within FASTEST_SHARE of these limits (float64
    bytes), built once per robot: each one's constructor prints its limits as text (numpy's array printing, 0.15 ms
    a constraint), and nothing changes a constraint after it (TOPP-RA only reads it)."""
    import toppra.constraint as constraint
    v, a = np.frombuffer(vmax), np.frombuffer(amax)
    return (constraint.JointVelocityConstraint(np.stack([-v, v], axis=1) * FASTEST_SHARE),
            constraint.JointAccelerationConstraint(np.stack([-a, a], axis=1) * FASTEST_SHARE))


def fastest(names, joints, t, X, dt: float):
    """Time-optimal along the path through X (parameterised by t) within FASTEST_SHARE of the limits, by
    TOPP-RA, sampled every ``dt``: (t, X, V, A, the limiting joint or None)."""
    import toppra as ta
    import toppra.algorithm as algo
    vmax, amax = limits_of(joints)
    if not (np.isfinite(vmax).all() and np.isfinite(amax).all()):
        missing = [n for n, v, a in zip(names, vmax, amax) if not (np.isfinite(v) and np.isfinite(a))]
        raise BadRequest(f"timing: 'fastest' needs velocity and acceleration limits; {missing[0]} has none "
                         "(configure acceleration_limits, or use timing: 'demo')")
    # parameterised by arc length, not by the given times: a path whose times make it start and end at rest has
    # dq/ds = 0 at its ends, and TOPP-RA found no parameterisation of it; the geometry is the same
    chord = np.linalg.norm(np.diff(X, axis=0), axis=1)
    if not chord.sum() > 0:
        raise BadRequest("timing: the path does not move; nothing to time")
    ss = np.concatenate([[0.0], np.cumsum(chord)]) / chord.sum()
    keep = np.concatenate([[True], np.diff(ss) > 1e-12])
    path = ta.SplineInterpolator(ss[keep], X[keep])
    inst = algo.TOPPRA(list(_constraints(vmax.tobytes(), amax.tobytes())), path, parametrizer="ParametrizeConstAccel")
    traj = inst.compute_trajectory(0, 0)
    if traj is None:
        raise BadRequest("timing: TOPP-RA found no time parameterisation of this path within the limits")
    T = float(traj.duration)
    n = max(2, int(math.ceil(T / dt)) + 1)
    ts = np.linspace(0.0, T, n)
    Xs, Vs = traj(ts), traj(ts, 1)
    Vs[0], Vs[-1] = 0.0, 0.0
    As = time_gradient(Vs, ts)       # what the gate compares supplied accelerations with (TOPP-RA's jump at switches)
    Xs[0], Xs[-1] = X[0], X[-1]                      # the same ends, exactly
    # the Hermite curves through the samples round TOPP-RA's acceleration switches: the least stretch that puts
    # the gate's measure back inside the limits (usually a few per cent)
    s, _ = least_stretch(names, joints, ts, Xs, Vs)
    ts, Xs, Vs, As = stretched(ts, Xs, Vs, As, s)
    return t[0] + ts, Xs, Vs, As
