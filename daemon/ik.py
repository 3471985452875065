"""Inverse kinematics: damped least squares on ``pin.log6`` (pinocchio has no IK solver).

Warm-started from the previous solution along a path (so joint motion stays
continuous), random restarts for cold starts, joint limits by clamping after each
step, and solutions in self-collision rejected. Every pose gets a success flag
and its residual (position in [m], orientation in [rad]).
"""

from __future__ import annotations

import threading

import numpy as np
import pinocchio as pin

from .errors import Conflict
from .handoff import checkpoint


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions [x, y, z, w] (T, 4) → rotation matrices (T, 3, 3)."""
    x, y, z, w = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    out = np.empty((R.shape[0], 4))
    for i, r in enumerate(R):
        q = pin.Quaternion(r)
        out[i] = [q.x, q.y, q.z, q.w]
    return out


#: random restarts along one pose path (a plan's, a retarget's remainder): its poses are warm-started from the one
#: before and rarely need one, while a goal out of reach cost 31 cold descents for every pose past the reach
#: (750 restarts, 4.5 s, for the 25 of 31 poses out of reach); the poses still unreached when it runs out
#: are reported unreachable
PATH_RESTART_BUDGET = 60


def joint_path(solver, t: np.ndarray, positions: np.ndarray, orientations: np.ndarray, seed=None,
               restart_budget: int | None = PATH_RESTART_BUDGET, stop=None):
    """A pose path (T, 3) + (T, 4) at times t as joints of ``solver.joint_names``: warm-started IK along it
    (seed: a configuration (nq,) or None), velocities by ``np.gradient``. ``restart_budget`` and ``stop`` as
    in :meth:`IkSolver.solve`. Returns (X (T, k), V (T, k), reached (T,))."""
    X, ok, _, _ = solver.solve(np.asarray(positions, dtype=float), np.asarray(orientations, dtype=float), seed,
                               restart_budget=restart_budget, stop=stop)
    V = np.gradient(X, t, axis=0) if len(t) > 2 else np.zeros_like(X)
    return X, V, ok


class IkSolver:
    """IK for one robot frame. ``solve(positions (T,3), orientations (T,4), seed?)``."""

    def __init__(self, robot, frame: str | None = None, pos_tol: float = 1e-4, rot_tol: float = 1e-3,
                 max_iter: int = 100, damping: float = 1e-6, restarts: int = 30, check_collisions: bool = True):
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        self.fid = robot.frame_id(frame)
        self.frame = self.model.frames[self.fid].name
        self.pos_tol, self.rot_tol = pos_tol, rot_tol
        self.max_iter, self.damping, self.restarts = max_iter, damping, restarts
        self.check_collisions = check_collisions
        self.gdata = pin.GeometryData(robot.geom)
        # the joints that move the frame: its ancestors among the robot's interface joints
        parent = self.model.frames[self.fid].parentJoint
        chain = set()
        while parent > 0:
            chain.add(parent)
            parent = self.model.parents[parent]
        self.joints = [j for j in robot.joints if j.index in chain]
        self.joint_names = [j.name for j in self.joints]
        self.v_idx = np.array([j.idx_v for j in self.joints])
        self.rng = np.random.default_rng(0)
        self._lock = threading.Lock()      # one pinocchio data per solver: service workers take turns

    def _clamp(self, q: np.ndarray) -> np.ndarray:
        for j in self.joints:
            if j.kind != "continuous":
                q[j.idx_q] = min(max(q[j.idx_q], j.lower), j.upper)
        return q

    def _random(self) -> np.ndarray:
        q = self.robot.q_default.copy()
        for j in self.joints:
            if j.kind == "continuous" or not np.isfinite(j.lower):
                a = self.rng.uniform(-np.pi, np.pi)
                if j.kind == "continuous":
                    q[j.idx_q], q[j.idx_q + 1] = np.cos(a), np.sin(a)
                else:
                    q[j.idx_q] = a
            else:
                q[j.idx_q] = self.rng.uniform(j.lower, j.upper)
        return q

    def _descend(self, M: pin.SE3, q: np.ndarray):
        model, data, fid = self.model, self.data, self.fid
        eye = np.eye(6)
        for _ in range(self.max_iter):
            checkpoint()              # np.linalg.solve releases the GIL: daemon/handoff.py
            pin.forwardKinematics(model, data, q)
            dM = pin.updateFramePlacement(model, data, fid).actInv(M)
            err = pin.log6(dM).vector
            if np.linalg.norm(err[:3]) < self.pos_tol and np.linalg.norm(err[3:]) < self.rot_tol:
                return q, err, True
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)[:, self.v_idx]
            J = pin.Jlog6(dM.inverse()) @ J
            dq = J.T @ np.linalg.solve(J @ J.T + self.damping * eye, err)
            v = np.zeros(model.nv)
            v[self.v_idx] = dq
            q = self._clamp(pin.integrate(model, q, v))
        pin.forwardKinematics(model, data, q)
        dM = pin.updateFramePlacement(model, data, fid).actInv(M)
        err = pin.log6(dM).vector
        return q, err, bool(np.linalg.norm(err[:3]) < self.pos_tol and np.linalg.norm(err[3:]) < self.rot_tol)

    def _free(self, q: np.ndarray) -> bool:
        if not self.check_collisions:
            return True
        return not pin.computeCollisions(self.model, self.data, self.robot.geom, self.gdata, q, True)

    def solve(self, positions: np.ndarray, orientations: np.ndarray, seed: np.ndarray | None = None,
              restart_budget: int | None = None, stop=None):
        """Poses (T, 3) + quaternions (T, 4) → joint values (T, k) of ``joint_names``, success (T,),
        position residual (T,) [m], orientation residual (T,) [rad]. ``restart_budget`` bounds the random
        restarts of the whole call (an unreachable pose otherwise costs ``restarts`` cold descents);
        ``stop()`` true ends the call early with Conflict (the daemon is stopping)."""
        with self._lock:
            return self._solve(positions, orientations, seed, restart_budget, stop)

    def _solve(self, positions, orientations, seed, budget=None, stop=None):
        T = positions.shape[0]
        self.restarts_used = 0
        R = quat_xyzw_to_matrix(orientations)
        q = self.robot.q_default.copy() if seed is None else seed.copy()
        Q = np.empty((T, self.model.nq))
        ok = np.zeros(T, dtype=bool)
        pos_res = np.empty(T)
        rot_res = np.empty(T)
        for i in range(T):
            if stop is not None and stop():
                raise Conflict("daemon is stopping")
            M = pin.SE3(R[i], positions[i])
            qi, err, good = self._descend(M, q)
            good = good and self._free(qi)
            tries = 0
            while not good and tries < self.restarts and (budget is None or budget > 0):
                tries += 1
                self.restarts_used += 1
                budget = None if budget is None else budget - 1
                qi2, err2, good2 = self._descend(M, self._random())
                good2 = good2 and self._free(qi2)
                if good2 or np.linalg.norm(err2) < np.linalg.norm(err):
                    qi, err, good = qi2, err2, good2
            Q[i], ok[i] = qi, good
            pos_res[i], rot_res[i] = np.linalg.norm(err[:3]), np.linalg.norm(err[3:])
            if good:
                q = qi   # warm start the next pose from this solution
        return self.robot.from_q(Q, self.joint_names), ok, pos_res, rot_res
