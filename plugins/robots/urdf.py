"""Robots from URDF (+ optional SRDF) on pinocchio (kinematics) and coal (geometry).

The interface to a robot is its *named joints*: one value per joint, in [rad] or
[m]. A continuous joint (pinocchio ``nq = 2, nv = 1``, e.g. a wheel) is one angle
at the interface; differences wrap to (−π, π] exactly as ``pin.difference`` does.
Joints a trajectory does not name stay at the robot's default configuration (the
executor fills them with their measured values before it checks). Mimic joints (the
panda's second finger) are parsed by pinocchio and follow their master everywhere
(FK, collision, the gate's lever arms); they are not interface joints. Free-flyer,
planar and spherical joints are held at the default configuration.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import math
import re
from dataclasses import dataclass
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from daemon.errors import BadRequest


def erd_share() -> Path:
    """The folder that contains the ``example-robot-data`` package (its ``package://`` root)."""
    return Path(importlib.metadata.distribution("example-robot-data").locate_file("cmeel.prefix/share"))


@dataclass
class Joint:
    name: str
    index: int          # pinocchio joint id
    idx_q: int
    idx_v: int
    kind: str           # revolute | prismatic | continuous
    lower: float
    upper: float
    velocity: float     # inf when the URDF gives none
    acceleration: float  # inf unless configured


class UrdfRobot:
    """A robot: pinocchio model + collision geometry with its self-collision pairs.

    urdf/srdf: file paths; package_dirs: folders that contain the packages named by
    ``package://`` URIs; default_state: SRDF group_state used as default configuration;
    default: {joint: value} overrides; end_effector: default IK/FK frame;
    acceleration_limits: {joint: rad/s²}; default_acceleration: the limit of every other joint
    (None: unlimited); convex: replace each collision mesh by its convex
    hull (conservative — a hull contains its mesh — and ~50× faster to test with a security
    margin: tiago 32 µs instead of 1.7 ms per configuration).
    """

    def __init__(self, name: str, urdf, srdf=None, package_dirs=(), default_state: str | None = "default",
                 default: dict | None = None, end_effector: str | None = None,
                 acceleration_limits: dict | None = None, description: str = "", convex: bool = True,
                 default_acceleration: float | None = None):
        self.name = name
        self.description = description
        self.urdf = Path(urdf)
        self.srdf = Path(srdf) if srdf else None
        dirs = [str(p) for p in package_dirs] or [str(erd_share())]
        self.package_dirs = dirs         # where package:// resolves (the viewer sets ROS_PACKAGE_PATH from it)
        if not self.urdf.exists():
            raise BadRequest(f"robot {name!r}: URDF {self.urdf} does not exist")
        self.model, self.geom, self.visual = pin.buildModelsFromUrdf(str(self.urdf), package_dirs=dirs, mimic=True)
        self.data = self.model.createData()
        self.geom.addAllCollisionPairs()
        self.has_srdf = self.srdf is not None and self.srdf.exists()
        if self.has_srdf:
            pin.removeCollisionPairs(self.model, self.geom, str(self.srdf))
        self.q_default = pin.neutral(self.model)
        if self.has_srdf and default_state:
            states = re.findall(r'group_state name="([^"]+)"', self.srdf.read_text())
            if default_state in states:
                pin.loadReferenceConfigurations(self.model, str(self.srdf), False)
                self.q_default = self.model.referenceConfigurations[default_state].copy()
        self.joints = self._joints(acceleration_limits or {}, default_acceleration)
        self.by_name = {j.name: j for j in self.joints}
        if default:
            self.q_default = self.to_q(list(default), np.array([list(default.values())], dtype=float))[0]
        self.frames = [f.name for f in self.model.frames if f.type == pin.FrameType.BODY]
        self.end_effector = end_effector or self._guess_end_effector()
        if not self.model.existFrame(self.end_effector):
            raise BadRequest(f"robot {name!r}: end_effector frame {self.end_effector!r} does not exist")
        self.convex = convex
        for g in self.geom.geometryObjects:
            if convex and isinstance(g.geometry, coal.BVHModelBase):
                g.geometry.buildConvexHull(True, "Qt")
                g.geometry = g.geometry.convex
            g.geometry.computeLocalAABB()
        self.lever, self.ancestor = self._lever_arms()

    # ---- structure ----
    def _joints(self, acc: dict, default_acc: float | None = None) -> list[Joint]:
        m = self.model
        out = []
        for i in range(1, m.njoints):
            jm = m.joints[i]
            short = jm.shortname()
            if jm.nq == 1 and jm.nv == 1:
                kind = "prismatic" if short.startswith("JointModelP") else "revolute"
            elif jm.nq == 2 and jm.nv == 1:
                kind = "continuous"
            else:
                continue  # mimic (nq = 0: follows its master), free-flyer, planar, spherical: held at the default
            lo, hi = (float(m.lowerPositionLimit[jm.idx_q]), float(m.upperPositionLimit[jm.idx_q])) \
                if kind != "continuous" else (-math.inf, math.inf)
            vel = float(m.velocityLimit[jm.idx_v])
            vel = vel if vel > 0 and math.isfinite(vel) else math.inf
            name = m.names[i]
            a = acc.get(name, default_acc if default_acc is not None else math.inf)
            out.append(Joint(name, i, jm.idx_q, jm.idx_v, kind, lo, hi, vel, float(a)))
        unknown = sorted(set(acc) - {j.name for j in out})
        if unknown:
            raise BadRequest(f"robot {self.name!r}: acceleration_limits name unknown joint(s) {unknown}")
        return out

    def _guess_end_effector(self) -> str:
        if self.has_srdf:
            ee = re.findall(r'end_effector name="[^"]+" parent_link="([^"]+)"', self.srdf.read_text())
            if ee:
                return ee[0]
        return self.model.frames[len(self.model.frames) - 1].name

    def _lever_arms(self) -> tuple[np.ndarray, np.ndarray]:
        """L[j, g]: a bound on how far any point of geometry g moves per unit motion of joint j,
        and A[j, g]: whether j is a tree ancestor of g (it then moves g rigidly with everything below it).

        Revolute/continuous j: the distance from j's origin to any point of g, bounded by
        the sum of joint offsets along the chain (+ prismatic travel) plus the geometry's
        offset and bounding radius — independent of the configuration. Prismatic j: 1.
        A mimic joint on g's chain adds |scaling| × its own lever arm to its master's L
        (the master then moves g, but not rigidly with the master's own subtree: A stays
        False there, so the two panda fingers count as moving relative to each other).
        Zero when j does not move g.
        """
        m = self.model
        col = {j.index: c for c, j in enumerate(self.joints)}
        by_q = {j.idx_q: c for c, j in enumerate(self.joints) if j.kind != "continuous"}
        L = np.zeros((len(self.joints), len(self.geom.geometryObjects)))
        A = np.zeros(L.shape, dtype=bool)
        for gi, g in enumerate(self.geom.geometryObjects):
            reach = (np.linalg.norm(g.placement.translation) + np.linalg.norm(g.geometry.aabb_center)
                     + g.geometry.aabb_radius)
            k = g.parentJoint
            while k > 0:
                jm = m.joints[k]
                if k in col:
                    j = self.joints[col[k]]
                    L[col[k], gi] += 1.0 if j.kind == "prismatic" else reach
                    A[col[k], gi] = True
                    if j.kind == "prismatic":
                        reach += max(abs(j.lower), abs(j.upper)) if math.isfinite(j.upper) else 0.0
                elif jm.shortname() == "JointModelMimic" and jm.idx_q in by_q:
                    mimic = jm.extract()
                    master = self.joints[by_q[jm.idx_q]]
                    L[by_q[jm.idx_q], gi] += abs(mimic.scaling) * (1.0 if master.kind == "prismatic" else reach)
                    if master.kind == "prismatic":
                        reach += abs(mimic.scaling) * max(abs(master.lower), abs(master.upper)) + abs(mimic.offset) \
                            if math.isfinite(master.upper) else 0.0
                reach += np.linalg.norm(m.jointPlacements[k].translation)
                k = m.parents[k]
        return L, A

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    def fingerprint(self) -> str:
        h = hashlib.sha256(self.urdf.read_bytes())
        if self.has_srdf:
            h.update(self.srdf.read_bytes())
        h.update(b"convex" if self.convex else b"mesh")
        return h.hexdigest()[:16]

    # ---- configurations ----
    def columns(self, names: list[str], field: str = "joint_names") -> list[Joint]:
        unknown = [n for n in names if n not in self.by_name]
        if unknown:
            raise BadRequest(f"{field}: robot {self.name!r} has no joint(s) {unknown}; its joints: {self.joint_names}")
        return [self.by_name[n] for n in names]

    def to_q(self, names: list[str], X: np.ndarray) -> np.ndarray:
        """Interface values X (T, k) of joints ``names`` → pinocchio configurations (T, nq);
        joints not named are at the default configuration."""
        Q = np.tile(self.q_default, (X.shape[0], 1))
        for c, j in enumerate(self.columns(names)):
            if j.kind == "continuous":
                Q[:, j.idx_q] = np.cos(X[:, c])
                Q[:, j.idx_q + 1] = np.sin(X[:, c])
            else:
                Q[:, j.idx_q] = X[:, c]
        return Q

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
            "urdf": str(self.urdf),
            "srdf": str(self.srdf) if self.has_srdf else None,
        }
