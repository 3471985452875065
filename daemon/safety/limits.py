"""Limits of the followed motion: position (at and between points), velocity and acceleration against the
robot's joints, and supplied velocities / accelerations that disagree with the positions."""

from __future__ import annotations

import numpy as np

from .. import tall
from .constants import A_TOL, MAX_REPORTED, V_TOL
from .interpolation import time_gradient


class JointLimitChecks:
    """:class:`~daemon.safety.gate.Gate`'s limit checks (the robot's joint limits, cached per joint list)."""

    def _joint_arrays(self, joints) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Of ``joints``: the robot's joint indices (the rows of its lever arms) and the (lower, upper, velocity,
        acceleration) limits as arrays, worked out once per joint list."""
        key = tuple(j.name for j in joints)
        hit = self._per_joints.get(key)
        if hit is None:
            if len(self._per_joints) >= 64:
                self._per_joints.clear()
            hit = self._per_joints[key] = ([self.robot.joints.index(j) for j in joints],) + tuple(
                np.array([getattr(j, a) for j in joints], dtype=float)
                for a in ("lower", "upper", "velocity", "acceleration"))
        return hit

    def limits(self, joints, names, t, X, vel, acc, between=None, measured_start=None):
        """Every position/velocity/acceleration limit violation of the followed motion (at most MAX_REPORTED listed).

        ``vel``, ``acc`` and ``between`` (the positions reached between points) are (values, index, time)
        from :func:`followed_motion`; a position limit crossed between points is reported with
        ``between: true`` at the index of the segment's first point.

        ``measured_start`` (k,): where the robot is measured to be before it follows this motion (an execution's
        check). A joint that is outside its range there may move back toward it and never further out: its bound
        on that side is where it is, so a robot pushed past a limit can be brought back by a checked motion."""
        eps = 1e-9
        out, count = [], 0
        _, lo, hi, vmax, amax = self._joint_arrays(joints)
        if measured_start is not None:
            q = np.asarray(measured_start, dtype=float)
            lo, hi = np.minimum(lo, q), np.maximum(hi, q)
        idx = np.arange(len(t))
        pos_bad = lambda v: (v < lo - eps) | (v > hi + eps)  # noqa: E731
        pos_limit = lambda v, c: lo[c] if v < lo[c] else hi[c]  # noqa: E731
        checks = [("position", (X, idx, t), pos_bad, pos_limit),
                  ("velocity", vel, lambda v: np.abs(v) > vmax * (1 + 1e-6) + eps, lambda v, c: vmax[c])]
        if np.isfinite(amax).any():
            checks.append(("acceleration", acc, lambda v: np.abs(v) > amax * (1 + 1e-6) + eps, lambda v, c: amax[c]))
        if between is not None and len(between[0]):
            checks.append(("between", between, pos_bad, pos_limit))
        for kind, (values, index, times), bad, limit in checks:
            mask = bad(values)
            if not mask.any():
                continue
            count += int(mask.sum())
            for i, c in np.argwhere(mask)[: max(0, MAX_REPORTED - len(out))]:
                v = float(values[i, c])
                item = {"index": int(index[i]), "time": float(times[i]), "joint": names[c], "kind": kind,
                        "value": v, "limit": float(limit(v, c))}
                if kind == "between":
                    item.update(kind="position", between=True)
                out.append(item)
        return out, count

    def mismatches(self, joints, names, t, X, V, A):
        """Supplied velocities / accelerations that disagree with the motion the positions and times describe.

        Velocities are judged against physics, not against a finite difference: over a segment of
        length Δt the mean velocity is its chord, and a motion within the acceleration limit a
        differs from its mean by at most a·Δt/2 anywhere on it. So a supplied velocity consistent
        with the positions lies within a·Δt/2 of the chords on both sides of its point (plus the
        tolerance) — an exact velocity always does, however coarse the time step. For a joint
        without an acceleration limit the recomputed ``np.gradient`` is the reference."""
        out, count = [], 0
        if len(t) < 2 or (V is None and A is None):
            return out, count
        V_ref = time_gradient(X, t) if len(t) > 2 else np.tile((X[1] - X[0]) / (t[1] - t[0]), (2, 1))
        _, _, _, vlim, alim = self._joint_arrays(joints)
        pairs = []
        if V is not None:
            pairs.append(("velocity_mismatch", V, self._consistent_velocity(t, X, V, V_ref, alim), vlim, V_TOL))
        if A is not None:
            base = V if V is not None else V_ref
            A_ref = time_gradient(base, t) if len(t) > 2 else np.zeros_like(X)
            pairs.append(("acceleration_mismatch", A, A_ref, alim, A_TOL))
        for kind, given, ref, lim, (rel, absolute) in pairs:
            scale = np.where(np.isfinite(lim), lim, tall.columns(np.max, np.abs(ref)))
            tol = rel * scale + absolute
            err = np.abs(given - ref)
            mask = err > tol
            if kind == "acceleration_mismatch" and len(t) > 2:
                # at the two ends a one-sided difference cannot tell a jump (a DMP starts with one) from a lie,
                # and supplied accelerations never steer the robot: the interior points are compared
                mask[0] = mask[-1] = False
            count += int(mask.sum())
            for i, c in np.argwhere(mask)[: max(0, MAX_REPORTED - len(out))]:
                out.append({"index": int(i), "time": float(t[i]), "joint": names[c], "kind": kind,
                            "value": float(err[i, c]), "limit": float(tol[c]),
                            "supplied": float(given[i, c]), "expected": float(ref[i, c])})
        return out, count

    @staticmethod
    def _consistent_velocity(t, X, V, V_ref, alim):
        """The velocity nearest the supplied one that a motion within the acceleration limits through these
        positions can have at each point (``V_ref`` for joints without a limit)."""
        dt = np.diff(t)[:, None]
        chord = (X[1:] - X[:-1]) / dt
        a = np.where(np.isfinite(alim), alim, 0.0)[None, :]
        lo = np.full(X.shape, -np.inf)
        hi = np.full(X.shape, np.inf)
        lo[1:], hi[1:] = chord - a * dt / 2, chord + a * dt / 2               # the segment arriving
        lo[:-1] = np.maximum(lo[:-1], chord - a * dt / 2)                      # the segment leaving
        hi[:-1] = np.minimum(hi[:-1], chord + a * dt / 2)
        nearest = np.where(lo <= hi, np.clip(V, lo, hi), 0.5 * (lo + hi))
        return np.where(np.isfinite(alim)[None, :], nearest, V_ref)
