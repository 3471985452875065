"""The ``cartesian_dmp`` learner: a pose-space DMP — position and unit-quaternion orientation.

Position: the joint DMP of ``dmp.py`` on x, y, z (same formulations and params).

Orientation, with the quaternion log/exp maps: the DMP runs on the rotation vector
from the current orientation to the goal, ``e = log(g ⊗ q̄)`` (3 numbers), as a
spring towards ``e = 0``:

    τ² ë + D τ ė + K e = G(s),   q = exp(e)‾ ⊗ g

This is the logarithmic-error form (Koutras & Doulgeri 2020, "A correct formulation
for the orientation DMP"), a variant of Ude et al. 2014. Ude et al. put the same
spring ``K·log(g ⊗ q̄)`` on the angular velocity and integrate q step by step. Here
the spring acts on the log itself. The two agree to first order. This one is linear
in ``e``, so a demo is reproduced exactly, convergence to the goal is the linear
spring's, and the rollout has the same closed form as the joint DMP: one ``lfilter``
for the six channels, with no per-step loop.

* A new goal orientation or start orientation changes e₀.
* Angular velocities come out exactly, ``ω = −J_r(e) ė``, where ``J_r`` is the right
  Jacobian of SO(3).
* A start angular velocity goes in as ``ė₀ = −J_r(e₀)⁻¹ ω₀``.

Input quaternions are made sign-continuous, because q and −q are the same rotation.
Wire order is ``[x, y, z, w]``.
"""

from __future__ import annotations

import numpy as np

from daemon import hookimpl
from daemon.codec import as_array
from daemon.errors import BadRequest
from daemon.learning import Learner, Model, PlanRequest, PlanResult, from_data, horizon, settle

from . import coupling
from . import quaternion as quat
from .dmp import DmpModel, arrive_on_time, auto_fit, fitted, one_demo, start_velocity

CHANNELS = ["x", "y", "z", "ex", "ey", "ez"]


def parse_pose(value, field: str, default_p: np.ndarray, default_q: np.ndarray):
    """``{position, orientation}`` (either part optional) → (p (3,), q (4,) unit)."""
    if value is None:
        return default_p.copy(), default_q.copy()
    if not isinstance(value, dict):
        raise BadRequest(f"{field}: a pose-space model takes {{position: [x,y,z], orientation: [x,y,z,w]}}")
    p = as_array(value["position"], f"{field}.position", ndim=1, cols=3) if "position" in value else default_p
    q = default_q
    if "orientation" in value:
        q = as_array(value["orientation"], f"{field}.orientation", ndim=1, cols=4)
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-3:
            raise BadRequest(f"{field}.orientation: norm {norm:.6g}; expected a unit quaternion [x, y, z, w]")
        q = q / norm
    return np.array(p, dtype=float), np.array(q, dtype=float)


class CartesianDmpModel(Model):
    learner = "cartesian_dmp"
    version = 1
    space = "pose"
    retargetable = True          # continues from its phase and the frame's pose and twist toward a new pose goal

    def __init__(self, *, frame, robot, p0, q0, pg, qg, inner: dict, joint_names=None):
        self.frame = frame
        self.robot = robot
        self.joint_names = list(joint_names or [])          # the robot joints IK solves for (may be empty)
        self.p0, self.q0 = np.asarray(p0, float), np.asarray(q0, float)
        self.pg, self.qg = np.asarray(pg, float), np.asarray(qg, float)
        self.inner = DmpModel(**inner) if isinstance(inner, dict) else inner
        self.duration = self.inner.tau
        self.params = self.inner.params

    # ---- refinement (daemon/refine.py): the inner DMP's weights, position and log-orientation channels ----
    def parameters(self, options: dict):
        return self.inner.parameters(options)

    def with_parameters(self, theta) -> "CartesianDmpModel":
        return CartesianDmpModel(frame=self.frame, robot=self.robot, p0=self.p0, q0=self.q0, pg=self.pg, qg=self.qg,
                                 inner=self.inner.with_parameters(theta), joint_names=self.joint_names)

    def to_data(self) -> dict:
        inner = self.inner.to_data()
        inner.pop("version")
        return {"version": self.version, "frame": self.frame, "robot": self.robot, "joint_names": self.joint_names,
                "p0": self.p0, "q0": self.q0, "pg": self.pg, "qg": self.qg, "inner": inner}

    def insides(self, demo=None) -> dict:
        """The inner DMP's phase, forcing terms (x, y, z and the log error ex, ey, ez) and bases."""
        out = self.inner.insides(None)
        if demo is not None and demo.space == "pose":
            _, E = orientation_path(demo)
            td = demo.t - demo.t[0]
            t = out["t"]
            for j, name in enumerate(CHANNELS):
                src = demo.positions[:, j] if j < 3 else E[:, j - 3]
                out["series"][f"demo/{name}"] = np.interp(t, td, src)
        return out

    def rollout(self, p0, q0, pg, qg, tau, dt, t_end, v0=None, w0=None, t0=0.0, origin=None, coupled=None,
                arrival: str = "asymptotic"):
        """Poses from (p0, q0) to (pg, qg): t, P (N,3), Q (N,4), V (N,3), W (N,3), A (N,3), Wd (N,3).
        ``arrival`` "on_time": the six channels (position and log error) land at τ at rest, as the joint DMP's
        (:func:`plugins.learners.dmp.arrive_on_time`)."""
        # the way round the demo went (its rotation may exceed 180°): the branch of the log nearest the demo's
        e0 = quat.nearest_branch(quat.log(quat.mul(qg, quat.conj(q0))), self.inner.y0[3:])
        y0 = np.concatenate([p0, e0])
        goal = np.concatenate([pg, np.zeros(3)])
        vel0 = np.zeros(6)
        if v0 is not None:
            vel0[:3] = v0
        if w0 is not None:
            vel0[3:] = -quat.right_jacobian_inv_apply(e0, w0)
        org = None
        if origin is not None:
            po, qo = origin
            org = np.concatenate([po, quat.nearest_branch(quat.log(quat.mul(qg, quat.conj(qo))), self.inner.y0[3:])])
        t, y, v, a = self.inner.rollout(y0, goal, tau, dt, t_end, v0=vel0, t0=t0, origin=org, coupled=coupled)
        if arrival == "on_time" and coupled is None:
            y, v, a = arrive_on_time(t, y, v, a, goal, t0, tau)
        E, Ed = y[:, 3:], v[:, 3:]
        Q = quat.mul(quat.conj(quat.exp(E)), qg[None, :])
        W = -quat.right_jacobian_apply(E, Ed)
        Wd = np.gradient(W, t, axis=0) if len(t) > 2 else np.zeros_like(W)
        return t, y[:, :3], Q, v[:, :3], W, a[:, :3], Wd

    def plan(self, req: PlanRequest) -> PlanResult:
        p0, q0 = parse_pose(req.start, "start", self.p0, self.q0)
        pg, qg = parse_pose(req.goal, "goal", self.pg, self.qg)
        v0 = w0 = None
        if req.start_velocity is not None:
            sv = as_array(req.start_velocity, "start_velocity", ndim=1, cols=6)
            v0, w0 = sv[:3], sv[3:]
        origin = None
        if req.t0 > 0:
            origin = parse_pose(req.origin, "origin", self.p0, self.q0)
        duration = float(req.duration) if req.duration is not None else self.duration
        tol = req.goal_tolerance
        t_end = horizon(req, duration)
        coupled = None
        if req.raw.get("coupling"):      # the obstacles act on the position channels directly
            coupled = (*coupling.parse(req.raw["coupling"], req.obstacles), lambda y, v: (y[:3], v[:3], None))
        arrival = req.raw.get("arrival", "on_time")
        if arrival not in ("on_time", "asymptotic"):
            raise BadRequest(f"arrival: {arrival!r} is not one of on_time, asymptotic")
        t, P, Q, V, W, A, Wd = self.rollout(p0, q0, pg, qg, duration, req.dt, t_end, v0, w0, req.t0, origin,
                                            coupled, arrival)
        pos_err = np.linalg.norm(P - pg, axis=1)
        ang_err = quat.angle_between(Q, qg[None, :])
        end, stop = settle(np.maximum(pos_err, ang_err), int(round((duration - req.t0) / req.dt)), tol)
        t, P, Q, V, W, A, Wd = (x[:end + 1] for x in (t, P, Q, V, W, A, Wd))
        pos_err, ang_err = pos_err[:end + 1], ang_err[:end + 1]
        goal_error = float(max(pos_err[-1], ang_err[-1]))
        reached = goal_error <= (tol if tol is not None else 1e-2)
        poses = {"frame": self.frame, "positions": P, "orientations": Q,
                 "velocities": np.hstack([V, W]), "accelerations": np.hstack([A, Wd]),
                 "goal_position_error": float(pos_err[-1]), "goal_orientation_error": float(ang_err[-1])}
        return PlanResult(t=t, positions=P, velocities=V, accelerations=A, reached_goal=bool(reached),
                          stop_reason=stop, goal_error=goal_error, extra={"poses": poses})


def orientation_path(demo) -> tuple[np.ndarray, np.ndarray]:
    """Sign-continuous quaternions of a demo and the log error to its final orientation (T, 3), continuous
    (a demo that turns 270° has errors up to 270°, not a jump at 180°)."""
    Q = quat.continuous(demo.orientations)
    E = quat.unwrap_log(quat.log(quat.mul(Q[-1][None, :], quat.conj(Q))))     # continuous past 180°
    return Q, E


class CartesianDmpLearner(Learner):
    name = "cartesian_dmp"
    space = "pose"

    def fit(self, demos, params):
        p, demo, t = one_demo(demos, params, self.name, "pose",
                              "frame, positions [T,3], orientations [T,4]; use dmp for joints")
        Q, E = orientation_path(demo)
        Y = np.hstack([demo.positions, E])

        def make(regression):
            inner = fitted(t, Y, p, regression, CHANNELS, None)
            model = CartesianDmpModel(frame=demo.frame, robot=demo.robot, p0=demo.positions[0], q0=Q[0],
                                      pg=demo.positions[-1], qg=Q[-1], inner=inner, joint_names=demo.joint_names)
            return model, {**fit_report(model, demo, t, Q), "regression": regression}
        return auto_fit(make, p["regression"])

    def load(self, data):
        return from_data(CartesianDmpModel, data, self.name)


def fit_report(model: CartesianDmpModel, demo, t: np.ndarray, Q: np.ndarray) -> dict:
    """Reproduction on the demo's own time grid: position RMSE/max [m], orientation RMSE/max [deg].

    ``position_*`` and ``orientation_*`` are what the default plan reproduces (``plan {}``: from rest, arriving
    on time); ``spring_position_*`` and ``spring_orientation_*`` the plain spring's from the demo's own start
    state and twist — what the regression fits (and ``auto`` judges)."""
    dt = float(t[-1]) / (len(t) - 1)
    vel = start_velocity(t, demo.positions)
    _, E = orientation_path(demo)
    e_dot0 = start_velocity(t, E)
    w0 = -quat.right_jacobian_apply(E[0], e_dot0)
    runs = {"spring_": model.rollout(model.p0, model.q0, model.pg, model.qg, model.duration, dt, model.duration,
                                     v0=vel, w0=w0),
            "": model.rollout(model.p0, model.q0, model.pg, model.qg, model.duration, dt, model.duration,
                              arrival="on_time")}
    tt = runs[""][0]
    ref_p = np.stack([np.interp(tt, t, demo.positions[:, j]) for j in range(3)], axis=1)
    ref_e = np.stack([np.interp(tt, t, E[:, j]) for j in range(3)], axis=1)      # the demo's orientation at tt
    ref_q = quat.mul(quat.conj(quat.exp(ref_e)), Q[-1][None, :])
    out = {}
    for prefix, (_, P, Qr, *_rest) in runs.items():
        perr = np.linalg.norm(P - ref_p, axis=1)
        ang = np.degrees(quat.angle_between(Qr, ref_q))
        out.update({f"{prefix}position_rmse": float(np.sqrt((perr ** 2).mean())),
                    f"{prefix}position_max_error": float(perr.max()),
                    f"{prefix}orientation_rmse_deg": float(np.sqrt((ang ** 2).mean())),
                    f"{prefix}orientation_max_error_deg": float(ang.max())})
    return {**out, "range": float(np.ptp(demo.positions, axis=0).max()), "n_bases": int(model.inner.weights.shape[0]),
            "samples": int(len(t)), "arrival": "on_time"}


@hookimpl
def register_learners(register):
    register(CartesianDmpLearner, name="cartesian_dmp")
