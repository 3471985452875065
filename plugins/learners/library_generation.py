"""Generation and completion (seed 000 eq. 3.8, 3.9, 3.11, 3.13) as a part of ``MotionLibrary``: a force
from eigenforce weights or the recognised label's conditional mean, un-normalised towards a goal and integrated
through the transformation system."""

from __future__ import annotations

import math

import numpy as np

from daemon.codec import as_array
from daemon.errors import BadRequest
from daemon.learning import MAX_PLAN_POINTS, Demo, PlanRequest, PlanResult, horizon, settle

from .dmp import spring_response
from .library_forces import MIN_SAMPLES, unflat

SCALE_SHARE = 0.2  # a DoF is rescaled by its own goal offset (eq. 3.13) only when that offset is this share of its extent


class Generation:
    """Mixed into ``MotionLibrary``: plan a movement (a label's, a completion of an observed one, or weights)."""

    # ---- generation ----
    def rescale(self, fhat: np.ndarray, y0: np.ndarray, implied: np.ndarray, goal: np.ndarray | None,
                fallback_norm: float) -> tuple[np.ndarray, np.ndarray]:
        """Un-normalise a force (T, n): eq. 3.13 per DoF towards ``goal``. Returns (force, goal).

        ``implied`` is the goal offset the force ``fhat`` produces. A DoF whose implied offset is
        small against the extent of its own motion (a closed shape) is not rescaled by it — that
        is the (g − y0) collapse — but by the whole offset vector, or by ``fallback_norm``.
        """
        if goal is None:
            return fhat * fallback_norm, y0 + implied * fallback_norm
        want = goal - y0
        _, y, _, _ = self.integrate(fhat, np.zeros(self.n), implied, np.zeros(self.n), 1.0, 1.0 / self.T, 1.0)
        extent = np.ptp(y, axis=0)
        big = np.abs(implied) > SCALE_SHARE * np.maximum(extent, 1e-300)
        whole = float(np.linalg.norm(implied))
        uniform = (float(np.linalg.norm(want)) / whole if whole > SCALE_SHARE * float(np.linalg.norm(extent))
                   else fallback_norm)
        scale = np.where(big, want / np.where(big, implied, 1.0), uniform)
        return fhat * scale, goal

    def integrate(self, f: np.ndarray, y0, goal, v0, tau: float, dt: float, t_end: float):
        """Integrate τ²ÿ = K(g − y) − τDẏ + f(t/τ) from rest state (y0, v0) to t_end."""
        n_steps = max(1, int(round(t_end / dt)))
        tt = np.arange(n_steps + 1) * dt
        uu = np.linspace(0.0, 1.0, self.T)
        u = np.stack([np.interp(tt / tau, uu, f[:, j], right=0.0) for j in range(self.n)], axis=1) / tau ** 2
        e, v, a = spring_response(y0 - goal, v0, u, math.sqrt(self.K) / tau, dt, tt)
        return tt, e + goal, v, a

    def plan(self, req: PlanRequest) -> PlanResult:
        raw = req.raw
        n = self.n
        if req.t0:
            raise BadRequest("t0: the motion library plans whole movements; to continue a movement under way, "
                             "give its samples so far as observed (with fraction)")
        label = raw.get("label")
        observed = raw.get("observed")
        extra: dict = {}
        if observed is not None and raw.get("weights") is not None:
            raise BadRequest("weights: give either observed samples (completion) or weights, not both")
        if observed is not None:
            if not isinstance(observed, dict):
                raise BadRequest("observed: expected {t: [T], positions: [T, n]}")
            fraction = float(raw.get("fraction", 0.5))
            demo = observed_demo(observed, self.joint_names)
            rec = self.recognize(demo, fraction)
            fhat, c = unflat(rec["force"], n), rec["scale"]
            f_est = fhat / c
            y0, v0n, a0n, tau = rec["y0"], rec["v0"], rec["a0"], rec["tau"]
            if rec.get("goal") is not None:           # conditioned on the observed positions (with its std)
                g_est = rec["goal"]
                extra["goal_estimate"] = {"goal": rec["goal"], "std": rec["goal_std"]}
            else:
                g_est = y0 + (a0n * tau ** 2 + 2 * math.sqrt(self.K) * v0n * tau - f_est[0]) / self.K   # eq. 3.8
            goal = req.vector("goal", n, g_est) if req.goal is not None else None
            if goal is None:
                f, goal = f_est, g_est
            else:
                f, goal = self.rescale(f_est, y0, g_est - y0, goal, 1.0)
            v0 = v0n
            extra["recognized"] = {"label": rec["label"], "scores": rec["scores"][:5], "weights": rec["weights"],
                                   "method": rec["method"]}
            duration = float(req.duration) if req.duration is not None else tau
            if req.start is not None:
                y0 = req.vector("start", n, y0)
        else:
            if raw.get("weights") is not None:
                fhat = unflat(self.force_of(raw["weights"]), n)
                norm = self.norm_mean
                duration_default = self.duration_mean
            elif label is None and self.refined is not None:
                fhat = unflat(self.refined_force(), n)
                norm, duration_default = self.refined["norm"], self.refined["duration"]
            elif label is not None:
                if label not in self.labels:
                    raise BadRequest(f"label: {label!r} is not in the library; labels: {self.labels}")
                i = self.labels.index(label)
                fhat = unflat(self.label_mean[i], n)
                norm, duration_default = self.label_norm[i], self.label_duration[i]
                if req.goal is None:   # the label's mean size and goal offset, from wherever it starts
                    y0 = req.vector("start", n, np.zeros(n))
                    v0 = req.vector("start_velocity", n, np.zeros(n))
                    return self.finish(req, fhat * norm, y0, y0 + self.label_offset[i], v0,
                                       float(req.duration) if req.duration is not None else duration_default, extra)
            else:
                fhat, norm, duration_default = unflat(self.mean, n), self.norm_mean, self.duration_mean
            y0 = req.vector("start", n, np.zeros(n))
            v0 = req.vector("start_velocity", n, np.zeros(n))
            implied = -fhat[0] / self.K                                                     # eq. 3.9
            goal_in = req.vector("goal", n, np.zeros(n)) if req.goal is not None else None
            f, goal = self.rescale(fhat, y0, implied, goal_in, norm)
            duration = float(req.duration) if req.duration is not None else duration_default
        if req.start_velocity is not None:
            v0 = req.vector("start_velocity", n, v0)
        return self.finish(req, f, y0, goal, v0, duration, extra)

    def finish(self, req: PlanRequest, f, y0, goal, v0, duration: float, extra: dict) -> PlanResult:
        n = self.n
        t_end = horizon(req, duration)
        if (t_end / req.dt + 1) * n > MAX_PLAN_POINTS:
            raise BadRequest("dt: the plan would exceed the plan cap; use a larger dt")
        t, y, v, a = self.integrate(f, y0, goal, v0, duration, req.dt, t_end)
        end, stop = settle(np.abs(y - goal).max(axis=1), int(round(duration / req.dt)), req.goal_tolerance)
        t, y, v, a = t[:end + 1], y[:end + 1], v[:end + 1], a[:end + 1]
        goal_error = float(np.abs(y[-1] - goal).max())
        tol = req.goal_tolerance if req.goal_tolerance is not None else 1e-2 * max(1.0, float(np.abs(goal - y0).max()))
        extra["goal"] = goal
        return PlanResult(t=t, positions=y, velocities=v, accelerations=a, reached_goal=goal_error <= tol,
                          stop_reason=stop, goal_error=goal_error, extra=extra)


def observed_demo(observed: dict, joint_names: list[str]) -> Demo:
    t = as_array(observed.get("t"), "observed.t", ndim=1)
    if len(t) < MIN_SAMPLES:
        raise BadRequest(f"observed.t: needs at least {MIN_SAMPLES} samples, got {len(t)}")
    if (np.diff(t) <= 0).any():
        raise BadRequest("observed.t: time must be strictly increasing")
    y = as_array(observed.get("positions"), "observed.positions", ndim=2, rows=len(t), cols=len(joint_names))
    return Demo(t=t, positions=y, joint_names=list(joint_names))

