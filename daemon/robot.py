"""The robot contract: what the gate, IK, the recorder, the executor and the viewer need of a robot.

A robot is named joints on a pinocchio model with a coal collision model. Its
interface is one value per joint, in [rad] (revolute, continuous) or [m]
(prismatic), in the order of ``joint_names``; a continuous joint (pinocchio
``nq = 2, nv = 1``, e.g. a wheel) is one angle there, and differences wrap to
(−π, π] as ``pin.difference`` does. Joints a trajectory does not name stay at the
default configuration (the executor fills them with their measured values first).
Mimic joints (the panda's second finger) follow their master everywhere; they are
not interface joints. Free-flyer, planar and spherical joints are held at the
default configuration.

A robot plugin builds a :class:`Robot` from its own pinocchio model and collision
model (any source: a URDF, MJCF, code) and registers a factory for it::

    from daemon import hookimpl
    from daemon.robot import Robot

    def two_link(name: str, config: dict) -> Robot:
        model, collision, visual = pin.buildModelsFromUrdf(URDF, mimic=True)
        collision.addAllCollisionPairs()
        return Robot(name, model, collision, urdf=URDF, end_effector="tip")

    @hookimpl
    def register_robots(register):
        register(two_link, name="two_link")

What the core reads of a robot, and nothing else:

=====================  ===================================================================
``name``               the configured name (str)
``joints``             the interface joints (list of :class:`Joint`): kind, limits, indices
``joint_names``        ``[j.name for j in joints]``
``model``              the ``pinocchio.Model`` (kinematics, IK, the gate's placements)
``geom``               the collision ``pinocchio.GeometryModel`` with its active collision pairs
``q_default``          the default configuration, pinocchio layout (nq,)
``end_effector``       the default frame for IK and FK (str)
``frames``             body frame names (list of str)
``has_srdf``           False: the daemon computes a self-collision matrix once and caches it
``fingerprint()``      a short str that changes when the model or its collision pairs change
``urdf``               a URDF path the viewer draws the robot from, or None (not drawn)
``package_dirs``       folders ``package://`` URIs in that URDF resolve into
=====================  ===================================================================

and the methods below, which this class implements on ``model`` for every robot.
A subclass may override them (e.g. a faster FK) but must keep their units and shapes.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from .errors import BadRequest


@dataclass
class Joint:
    """One interface joint. Limits in [rad], [rad/s], [rad/s²] (prismatic: [m], [m/s], [m/s²])."""

    name: str
    index: int          # pinocchio joint id
    idx_q: int          # its first index in a configuration (nq,)
    idx_v: int          # its index in a velocity (nv,)
    kind: str           # revolute | prismatic | continuous
    lower: float        # −inf for a continuous joint
    upper: float        # +inf for a continuous joint
    velocity: float     # inf when the model gives none
    acceleration: float  # inf unless configured


def joints_of(model: pin.Model, acceleration_limits: dict | None = None,
              default_acceleration: float | None = None, robot: str = "robot") -> list[Joint]:
    """The interface joints of a pinocchio model (1-DoF revolute, prismatic and continuous joints)."""
    acc = acceleration_limits or {}
    out = []
    for i in range(1, model.njoints):
        jm = model.joints[i]
        short = jm.shortname()
        if jm.nq == 1 and jm.nv == 1:
            kind = "prismatic" if short.startswith("JointModelP") else "revolute"
        elif jm.nq == 2 and jm.nv == 1:
            kind = "continuous"
        else:
            continue  # mimic (nq = 0: follows its master), free-flyer, planar, spherical: held at the default
        lo, hi = (float(model.lowerPositionLimit[jm.idx_q]), float(model.upperPositionLimit[jm.idx_q])) \
            if kind != "continuous" else (-math.inf, math.inf)
        vel = float(model.velocityLimit[jm.idx_v])
        vel = vel if vel > 0 and math.isfinite(vel) else math.inf
        name = model.names[i]
        a = acc.get(name, default_acceleration if default_acceleration is not None else math.inf)
        out.append(Joint(name, i, jm.idx_q, jm.idx_v, kind, lo, hi, vel, float(a)))
    unknown = sorted(set(acc) - {j.name for j in out})
    if unknown:
        raise BadRequest(f"robot {robot!r}: acceleration_limits name unknown joint(s) {unknown}")
    return out


class Robot:
    """A robot on a pinocchio model and its collision model (see the module docstring).

    model: ``pinocchio.Model``; geom: collision ``pinocchio.GeometryModel`` whose
    ``collisionPairs`` are the pairs to check (self-collision pairs an SRDF disables
    already removed); q_default: default configuration (nq,), default ``pin.neutral``;
    end_effector: default IK/FK frame (default: the last frame); acceleration_limits:
    {joint: rad/s²}; default_acceleration: the limit of every other joint (None:
    unlimited); urdf/package_dirs: what the viewer draws.
    """

    def __init__(self, name: str, model: pin.Model, geom: pin.GeometryModel, q_default: np.ndarray | None = None,
                 end_effector: str | None = None, acceleration_limits: dict | None = None,
                 default_acceleration: float | None = None, description: str = "", urdf=None,
                 package_dirs=(), has_srdf: bool = False):
        self.name = name
        self.description = description
        self.model, self.geom = model, geom
        self.data = model.createData()
        self.urdf = Path(urdf) if urdf else None
        self.package_dirs = [str(p) for p in package_dirs]
        self.has_srdf = has_srdf
        self.q_default = pin.neutral(model) if q_default is None else np.asarray(q_default, dtype=float).copy()
        if self.q_default.shape != (model.nq,):
            raise BadRequest(f"robot {name!r}: q_default has shape {self.q_default.shape}, expected ({model.nq},)")
        self.joints = joints_of(model, acceleration_limits, default_acceleration, name)
        self.by_name = {j.name: j for j in self.joints}
        self._to_q: dict = {}         # joint names -> (columns, idx_q) of their plain and continuous joints (to_q)
        self.frames = [f.name for f in model.frames if f.type == pin.FrameType.BODY]
        self.end_effector = end_effector or model.frames[len(model.frames) - 1].name
        if not model.existFrame(self.end_effector):
            raise BadRequest(f"robot {name!r}: end_effector frame {self.end_effector!r} does not exist")
        for g in geom.geometryObjects:
            g.geometry.computeLocalAABB()

    def fingerprint(self) -> str:
        """A hash of the kinematic tree, the collision geometries and their pairs."""
        h = hashlib.sha256()
        m = self.model
        for i in range(m.njoints):
            h.update(m.names[i].encode())
            h.update(np.asarray(m.jointPlacements[i].homogeneous).tobytes())
        for g in self.geom.geometryObjects:
            h.update(g.name.encode())
            h.update(np.asarray(g.placement.homogeneous).tobytes())
        h.update(np.array([[cp.first, cp.second] for cp in self.geom.collisionPairs], dtype=np.int64).tobytes())
        return h.hexdigest()[:16]

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    # ---- configurations ----
    def in_range(self, names: list[str], values, field: str) -> None:
        """Raise BadRequest when a value of joints ``names`` lies outside its joint's position range, naming the
        field, the joint, the value and the range (goals and starts are refused before any planning)."""
        v = np.asarray(values, dtype=float).reshape(-1)
        joints = self.columns(names)
        lo = np.array([j.lower for j in joints])
        hi = np.array([j.upper for j in joints])
        bad = np.flatnonzero((v < lo - 1e-9) | (v > hi + 1e-9))
        if bad.size:
            k = int(bad[0])
            raise BadRequest(f"{field}[{k}]: {names[k]} = {v[k]:.6g} is outside its range "
                             f"[{lo[k]:.6g}, {hi[k]:.6g}] on robot {self.name!r}")

    def columns(self, names: list[str], field: str = "joint_names") -> list[Joint]:
        unknown = [n for n in names if n not in self.by_name]
        if unknown:
            raise BadRequest(f"{field}: robot {self.name!r} has no joint(s) {unknown}; its joints: {self.joint_names}")
        return [self.by_name[n] for n in names]

    def to_q(self, names: list[str], X: np.ndarray) -> np.ndarray:
        """Interface values X (T, k) of joints ``names`` → pinocchio configurations (T, nq);
        joints not named are at the default configuration."""
        return np.ascontiguousarray(self.to_q_columns(names, X).T)

    def to_q_columns(self, names: list[str], X: np.ndarray) -> np.ndarray:
        """:meth:`to_q` as the columns of a C-ordered (nq, T) array, what pinocchio's batch calls take — built
        row by row (column assignments into a (T, nq) array cost 2.4× more)."""
        pc, pq, cc, cq = self._q_columns(names)
        Q = np.empty((len(self.q_default), X.shape[0]))
        Q[:] = self.q_default[:, None]
        XT = X.T
        Q[pq] = XT[pc]
        if cc.size:
            Q[cq] = np.cos(XT[cc])
            Q[cq + 1] = np.sin(XT[cc])
        return Q

    def _q_columns(self, names: list[str]):
        """(columns, their idx_q) of the plain joints of ``names`` and of the continuous ones, once per list."""
        cache = self._to_q
        key = tuple(names)
        where = cache.get(key)
        if where is None:
            js = self.columns(names)
            plain = [(c, j.idx_q) for c, j in enumerate(js) if j.kind != "continuous"]
            turns = [(c, j.idx_q) for c, j in enumerate(js) if j.kind == "continuous"]
            where = tuple(np.array([p[i] for p in part], dtype=np.intp) for part in (plain, turns) for i in (0, 1))
            if len(cache) >= 64:
                cache.clear()
            cache[key] = where
        return where

    def from_q(self, Q: np.ndarray, names: list[str] | None = None) -> np.ndarray:
        """Pinocchio configurations (T, nq) → interface values (T, k)."""
        js = self.columns(names) if names is not None else self.joints
        out = np.empty((Q.shape[0], len(js)))
        for c, j in enumerate(js):
            out[:, c] = (np.arctan2(Q[:, j.idx_q + 1], Q[:, j.idx_q]) if j.kind == "continuous" else Q[:, j.idx_q])
        return out

    def default_values(self, names: list[str] | None = None) -> np.ndarray:
        return self.from_q(self.q_default[None, :], names)[0]

    def difference(self, names: list[str], Xa: np.ndarray, Xb: np.ndarray) -> np.ndarray:
        """Xb − Xa per joint, continuous joints wrapped to (−π, π] (= ``pin.difference``)."""
        d = Xb - Xa
        for c, j in enumerate(self.columns(names)):
            if j.kind == "continuous":
                d[..., c] = np.remainder(d[..., c] + np.pi, 2 * np.pi) - np.pi
        return d

    def unwrap(self, names: list[str], X: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
        """X with every continuous joint made continuous: steps wrapped to (−π, π], and with ``near``
        (values per joint, e.g. the measured state) the first point moved by whole turns next to it.

        The gate checks, and the executor sends, the unwrapped path: a robot that turns a
        continuous joint by the value difference then turns it the way that was checked."""
        X = np.array(X, dtype=float, copy=True)
        for c, j in enumerate(self.columns(names)):
            if j.kind != "continuous" or X.shape[0] == 0:
                continue
            x = X[:, c]
            steps = np.remainder(np.diff(x) + np.pi, 2 * np.pi) - np.pi
            first = x[0]
            if near is not None:
                first = near[c] + (np.remainder(x[0] - near[c] + np.pi, 2 * np.pi) - np.pi)
            X[:, c] = first + np.concatenate([[0.0], np.cumsum(steps)])
        return X

    # ---- kinematics ----
    def ik_solver(self, frame: str | None = None):
        """A warm-started IK solver of ``frame`` (default: the end effector); the host caches it."""
        from .ik import IkSolver
        return IkSolver(self, frame)

    def frame_id(self, frame: str | None, field: str = "frame") -> int:
        frame = frame or self.end_effector
        if not self.model.existFrame(frame):
            raise BadRequest(f"{field}: robot {self.name!r} has no frame {frame!r} (e.g. {self.end_effector!r})")
        return self.model.getFrameId(frame)

    def fk(self, Q: np.ndarray, frame: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Frame positions (T, 3) in [m] and rotation matrices (T, 3, 3) in the base frame."""
        fid = self.frame_id(frame)
        P = np.empty((Q.shape[0], 3))
        R = np.empty((Q.shape[0], 3, 3))
        for i, q in enumerate(Q):
            pin.framesForwardKinematics(self.model, self.data, q)
            M = self.data.oMf[fid]
            P[i], R[i] = M.translation, M.rotation
        return P, R

    def geometry_poses(self, q: np.ndarray, geometries: list[str]) -> list[dict]:
        """Base-frame poses of the named collision geometries at configuration q (nq,): for drawing them.

        Each is {name, mesh (file or None), scale, rotation (3, 3), translation (3,)}, and for primitives
        shape (box | sphere | cylinder) with size as in obstacles; unknown names are skipped.
        """
        data = self.model.createData()
        gdata = pin.GeometryData(self.geom)
        pin.updateGeometryPlacements(self.model, data, self.geom, gdata, q)
        out = []
        for name in geometries:
            if not self.geom.existGeometryName(name):
                continue
            k = self.geom.getGeometryId(name)
            go, M = self.geom.geometryObjects[k], gdata.oMg[k]
            g = {"name": name, "mesh": go.meshPath if go.meshPath and go.meshPath != "BOX" else None,
                 "scale": np.asarray(go.meshScale, float),
                 "rotation": np.asarray(M.rotation), "translation": np.asarray(M.translation)}
            geom = go.geometry
            if isinstance(geom, coal.Box):
                g.update(shape="box", size=(2 * np.asarray(geom.halfSide)).tolist())
            elif isinstance(geom, coal.Sphere):
                g.update(shape="sphere", size=[float(geom.radius)])
            elif isinstance(geom, (coal.Cylinder, coal.Capsule)):
                g.update(shape="cylinder", size=[float(geom.radius), 2 * float(geom.halfLength)])
            out.append(g)
        return out

    def frame_state(self, names: list[str], x: np.ndarray, xd: np.ndarray, frame: str | None = None):
        """A frame's pose and twist at joint values ``x`` and velocities ``xd`` of ``names``: position (3,),
        quaternion [x, y, z, w] (4,), linear and angular velocity (3,) each, in the base frame. Its own
        pinocchio data (safe beside other users)."""
        from .ik import matrix_to_quat_xyzw
        fid = self.frame_id(frame)
        v_idx = np.array([j.idx_v for j in self.columns(names)])
        data = self.model.createData()
        q = self.to_q(names, np.asarray(x, dtype=float)[None, :])[0]
        pin.framesForwardKinematics(self.model, data, q)
        J = pin.computeFrameJacobian(self.model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:, v_idx]
        twist = J @ np.asarray(xd, dtype=float)
        M = data.oMf[fid]
        return (M.translation.copy(), matrix_to_quat_xyzw(M.rotation[None])[0], twist[:3].copy(), twist[3:].copy())

    def point_kinematics(self, names: list[str], frame: str | None = None):
        """``f(x, ẋ) -> (p, ṗ, J)`` for a frame's position: joint values of ``names`` in, J (3, len(names)).

        Used by the DMP obstacle coupling term. Its own pinocchio data, so it is safe beside other users.
        """
        fid = self.frame_id(frame, "coupling.frame")
        cols = self.columns(names)
        v_idx = np.array([j.idx_v for j in cols])
        model, data = self.model, self.model.createData()

        def f(x: np.ndarray, xd: np.ndarray):
            q = self.to_q(names, x[None, :])[0]
            pin.framesForwardKinematics(model, data, q)
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3, v_idx]
            return data.oMf[fid].translation.copy(), J @ xd, J
        return f

    def describe(self) -> dict:
        lim = lambda x: None if not math.isfinite(x) else x  # noqa: E731
        return {
            "name": self.name, "description": self.description,
            "joint_names": self.joint_names,
            "joint_kinds": [j.kind for j in self.joints],
            "position_limits": {"lower": [lim(j.lower) for j in self.joints], "upper": [lim(j.upper) for j in self.joints]},
            "velocity_limits": [lim(j.velocity) for j in self.joints],
            "acceleration_limits": [lim(j.acceleration) for j in self.joints],
            "default": self.default_values().tolist(),
            "end_effector": self.end_effector,
            "frames": self.frames,
            "collision_pairs": len(self.geom.collisionPairs),
            "self_collision": [{"a": a, "b": b, "reason": why, "hits": hits}
                               for a, b, why, hits in getattr(self, "self_collision", [])],
            "urdf": str(self.urdf) if self.urdf is not None else None,
            "srdf": str(self.srdf) if getattr(self, "srdf", None) and self.has_srdf else None,
            "groups": dict(getattr(self, "groups", {}) or {}),
        }
