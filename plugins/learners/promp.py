"""The ``promp`` learner: probabilistic movement primitives (Paraschos et al. 2013).

Each demo of one skill is ``y_j(z) = φ(z)ᵀ w_j`` per joint, on normalised Gaussian
bases in the phase ``z = t / duration`` ∈ [0, 1] (centres evenly spaced,
``φ_i ∝ exp(−(z − c_i)²/(2h))`` with ``h = −1/(8 B² ln overlap)``, as in
movement_primitives). Every demo's weights are fitted by ridge regression
(DoF-major, n·B numbers). The model is the Gaussian of those weights: their mean
and covariance over the demos (maximum likelihood) plus a smoothness prior: per joint a
squared-exponential covariance over the basis centres, ``(prior · range_j)² exp(−Δc²/2ℓ²)``, weighted
as one pseudo-demo against the N − 1 degrees of freedom of the demos (``1/(N − 1)``: many demos, their spread).
With few demos the maximum-likelihood covariance has rank N − 1 (6 demos of 7 joints: rank
5 of 140), so a via point off the demos could not be met; with the prior it is met within
its std from as few as 2 demos.

Planning conditions the Gaussian (eq. 5–6 of the paper) on everything the
request fixes, all at once:

* ``via_points: [{t, positions, std?}]`` — t in seconds from the start;
* ``start`` — at z = 0, with std ``start_std``;
* ``goal`` — at z = 1, with std ``goal_tolerance`` when it is given;
* ``start_velocity`` — the velocity at z = 0 [rad/s], held to 1e-4.

The plan reports each condition's residual (``conditions: [{kind, t, residual, std}]``).

The default std for these is 1e-4, i.e. the point is held almost exactly. The plan
returns the conditioned mean as ``positions`` and the per-point standard deviation
of the trajectory distribution as ``std``, with the same shape. Velocities use the
bases' analytic derivative.
"""

from __future__ import annotations

import math

import numpy as np

from daemon import hookimpl
from daemon.codec import as_array
from daemon.errors import BadRequest
from daemon.learning import MAX_PLAN_POINTS, Learner, Model, PlanRequest, PlanResult, check_params, from_data

PARAMS = {
    "n_bases": (int, 20, lambda v: 2 <= v <= 500, "Gaussian bases per joint"),
    "overlap": (float, 0.7, lambda v: 0 < v < 1, "how much neighbouring bases overlap (movement_primitives' overlap)"),
    "ridge": (float, 1e-10, lambda v: v >= 0, "ridge of the per-demo regression, relative to the feature energy"),
    "cov_reg": (float, 1e-8, lambda v: v >= 0, "added to the weight covariance's diagonal, relative to its trace"),
    "prior": (float, 0.05, lambda v: 0 <= v <= 1e3, "smoothness prior on the weights: its std, relative to each "
              "joint's range in the demos (0: maximum likelihood only)"),
    "prior_length": (float, 0.1, lambda v: 0.01 <= v <= 1.0, "the prior's correlation length in phase (0..1)"),
}
DEFAULT_STD = 1e-4


def bases(z: np.ndarray, n_bases: int, overlap: float, derivative: bool = False):
    """Normalised RBF activations (len(z), B) — and their z-derivative when asked."""
    c = np.linspace(0.0, 1.0, n_bases)
    h = -1.0 / (8.0 * n_bases ** 2 * math.log(overlap))
    d = z[:, None] - c
    g = np.exp(-d * d / (2.0 * h))
    total = g.sum(axis=1, keepdims=True)
    phi = g / total
    if not derivative:
        return phi
    dg = -d / h * g
    dphi = (dg * total - g * dg.sum(axis=1, keepdims=True)) / (total * total)
    return phi, dphi


class ProMpModel(Model):
    learner = "promp"
    version = 1

    def __init__(self, *, joint_names, robot, duration, mean, cov, noise, n_bases, overlap, params, n_demos):
        self.joint_names = list(joint_names)
        self.robot = robot
        self.duration = float(duration)
        self.mean = np.asarray(mean, float)
        self.cov = np.asarray(cov, float)
        self.noise = float(noise)
        self.n_bases = int(n_bases)
        self.overlap = float(overlap)
        self.params = params
        self.n_demos = int(n_demos)

    def to_data(self) -> dict:
        return {"version": self.version, "joint_names": self.joint_names, "robot": self.robot,
                "duration": self.duration, "mean": self.mean, "cov": self.cov, "noise": self.noise,
                "n_bases": self.n_bases, "overlap": self.overlap, "params": self.params, "n_demos": self.n_demos}

    def insides(self, demo=None) -> dict:
        """Mean ± std of the learned distribution per joint, and the bases."""
        plan = self.plan(PlanRequest(dt=self.duration / 399))
        out = {"t": plan.t, "series": {"bases": bases(plan.t / self.duration, self.n_bases, self.overlap)}}
        for j, name in enumerate(self.joint_names):
            m, s = plan.positions[:, j], plan.extra["std"][:, j]
            out["series"].update({f"{name}/mean": m, f"{name}/upper": m + s, f"{name}/lower": m - s})
        return out

    def conditions(self, req: PlanRequest, duration: float):
        """(z (m,), values (m, n), std (m, n), order (m,), labels) of the via points, start, goal and start
        velocity (order 1: a velocity, in units per second)."""
        n = len(self.joint_names)
        zs, ys, ss, orders, labels = [], [], [], [], []

        def add(z, value, std, field, order=0):
            zs.append(z)
            ys.append(as_array(value, f"{field}.positions" if "via" in field else field, ndim=1, cols=n))
            s = np.broadcast_to(np.asarray(DEFAULT_STD if std is None else std, float), (n,))
            if (s <= 0).any() or not np.isfinite(s).all():
                raise BadRequest(f"{field}: std must be positive and finite")
            ss.append(s)
            orders.append(order)
            labels.append(field)

        for i, vp in enumerate(req.raw.get("via_points") or []):
            if not isinstance(vp, dict) or "t" not in vp or "positions" not in vp:
                raise BadRequest(f"via_points[{i}]: expected {{t, positions, std?}}")
            t = float(vp["t"])
            if not 0.0 <= t <= duration:
                raise BadRequest(f"via_points[{i}].t: {t} s is outside the movement [0, {duration}] s")
            add(t / duration, vp["positions"], vp.get("std"), f"via_points[{i}]")
        if req.start is not None:
            add(0.0, req.start, req.raw.get("start_std"), "start")
        if req.goal is not None:
            add(1.0, req.goal, req.goal_tolerance, "goal")
        if req.start_velocity is not None:
            add(0.0, req.start_velocity, None, "start_velocity", order=1)
        return (np.array(zs), np.array(ys).reshape(-1, n), np.array(ss).reshape(-1, n), np.array(orders, int),
                labels)

    def features(self, z: np.ndarray, orders: np.ndarray, duration: float) -> np.ndarray:
        """Rows of basis values (order 0) or time derivatives (order 1) at the phases z, (m, B)."""
        phi, dphi = bases(np.asarray(z, float), self.n_bases, self.overlap, derivative=True)
        return np.where(np.asarray(orders)[:, None] == 1, dphi / duration, phi)

    def conditioned(self, z: np.ndarray, values: np.ndarray, std: np.ndarray, orders=None, duration=None):
        """The weight Gaussian given y_j(z_k) = values[k, j] ± std[k, j] (eq. 5–6 of Paraschos 2013)."""
        if len(z) == 0:
            return self.mean, self.cov
        n, B = len(self.joint_names), self.n_bases
        orders = np.zeros(len(z), int) if orders is None else orders
        phi = self.features(z, orders, duration or self.duration)        # (m, B)
        m = len(z)
        H = np.zeros((n * m, n * B))                                     # rows DoF-major: (joint, point)
        for j in range(n):
            H[j * m:(j + 1) * m, j * B:(j + 1) * B] = phi
        y = values.T.reshape(-1)
        R = np.diag((std.T.reshape(-1)) ** 2)
        SH = self.cov @ H.T
        S = H @ SH + R
        gain = np.linalg.solve(S, SH.T).T
        mean = self.mean + gain @ (y - H @ self.mean)
        cov = self.cov - gain @ SH.T
        return mean, 0.5 * (cov + cov.T)

    def plan(self, req: PlanRequest) -> PlanResult:
        n, B = len(self.joint_names), self.n_bases
        duration = float(req.duration) if req.duration is not None else self.duration
        if req.t0:
            raise BadRequest("t0: promp plans the whole movement; condition on via_points instead")
        steps = int(round(duration / req.dt))
        if steps < 1:
            raise BadRequest(f"duration: {duration} s is shorter than one step dt = {req.dt} s")
        if (steps + 1) * n > MAX_PLAN_POINTS:
            raise BadRequest(f"dt: {steps + 1} points × {n} joints exceeds the plan cap {MAX_PLAN_POINTS}")
        z_c, y_c, s_c, o_c, labels = self.conditions(req, duration)
        mean, cov = self.conditioned(z_c, y_c, s_c, o_c, duration)
        t = np.arange(steps + 1) * req.dt
        z = t / duration
        phi, dphi = bases(np.minimum(z, 1.0), B, self.overlap, derivative=True)
        W = mean.reshape(n, B).T                                          # (B, n)
        y = phi @ W
        v = dphi @ W / duration
        a = np.gradient(v, t, axis=0) if len(t) > 2 else np.zeros_like(v)
        blocks = cov.reshape(n, B, n, B)[np.arange(n), :, np.arange(n), :]   # (n, B, B) per-joint blocks
        var = np.einsum("tb,jbc,tc->tj", phi, blocks, phi)
        std = np.sqrt(np.maximum(var, 0.0))
        goal_error, reached = 0.0, True
        met = []
        if len(z_c):
            got = self.features(z_c, o_c, duration) @ W                    # (m, n) at the conditions themselves
            for k, label in enumerate(labels):
                met.append({"kind": label, "t": float(z_c[k] * duration),
                            "residual": np.abs(got[k] - y_c[k]), "std": s_c[k].copy()})
        if req.goal is not None:
            goal_error = float(np.abs(y[-1] - y_c[labels.index("goal")]).max())
            reached = goal_error <= (req.goal_tolerance if req.goal_tolerance is not None else 1e-2)
        return PlanResult(t=t, positions=y, velocities=v, accelerations=a, reached_goal=bool(reached),
                          stop_reason="duration", goal_error=goal_error, extra={"std": std, "conditions": met})


class ProMpLearner(Learner):
    name = "promp"
    space = "joint"
    min_demos = 2
    max_demos = None

    def fit(self, demos, params):
        p = check_params(params, PARAMS, self.name)
        names = demos[0].joint_names
        for i, d in enumerate(demos):
            if d.space != "joint":
                raise BadRequest(f"demos[{i}]: demo {d.id} is in {d.space!r} space; promp learns joint-space demos")
            if d.joint_names != names:
                raise BadRequest(f"demos[{i}]: demo {d.id} has joint_names {d.joint_names}, the first has {names}")
        B, n = p["n_bases"], len(names)
        Ws, sq, count = [], 0.0, 0
        for d in demos:
            z = (d.t - d.t[0]) / d.duration
            phi = bases(z, B, p["overlap"])
            A = phi.T @ phi
            A[np.diag_indices_from(A)] += p["ridge"] * np.trace(A) / B
            W = np.linalg.solve(A, phi.T @ d.positions)                   # (B, n)
            sq += float(((phi @ W - d.positions) ** 2).sum())
            count += d.positions.size
            Ws.append(W.T.reshape(-1))                                    # DoF-major
        Ws = np.array(Ws)
        mean = Ws.mean(axis=0)
        cov = np.cov(Ws, rowvar=False, ddof=1) if len(Ws) > 1 else np.zeros((n * B, n * B))
        if p["prior"] > 0:      # a smooth squared-exponential prior over the bases, per joint, scaled to its range
            c = np.linspace(0.0, 1.0, B)
            K = np.exp(-(c[:, None] - c[None, :]) ** 2 / (2 * p["prior_length"] ** 2))
            spans = np.ptp(np.vstack([d.positions for d in demos]), axis=0)
            weight = 1.0 / max(len(demos) - 1, 1)     # one pseudo-demo against the N − 1 the demos give
            for j in range(n):
                sig = p["prior"] * max(float(spans[j]), 1e-3)
                cov[j * B:(j + 1) * B, j * B:(j + 1) * B] += weight * sig * sig * K
        cov[np.diag_indices_from(cov)] += p["cov_reg"] * max(float(np.trace(cov)), 1e-12) / (n * B)
        model = ProMpModel(joint_names=names, robot=demos[0].robot,
                           duration=float(np.mean([d.duration for d in demos])), mean=mean, cov=cov,
                           noise=sq / max(count, 1), n_bases=B, overlap=p["overlap"], params=p, n_demos=len(demos))
        std = np.sqrt(np.maximum(np.diag(cov), 0.0)).reshape(n, B)
        return model, {"demos": len(demos), "n_bases": B, "rmse": math.sqrt(sq / max(count, 1)),
                       "weight_std_mean": std.mean(axis=1).tolist()}

    def load(self, data):
        return from_data(ProMpModel, data, self.name)


@hookimpl
def register_learners(register):
    register(ProMpLearner, name="promp")
