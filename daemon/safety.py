"""The safety gate: limits and collisions at every point and *between* points.

Between-point guarantee
-----------------------
Consecutive trajectory points are joined by linear interpolation in joint space
(continuous joints along the shortest way, as ``pin.interpolate``). For every
collision pair (a, b) a configuration-independent bound on their *relative*
motion over a segment is

    δ_ab ≤ Σ_j |Δq_j| · L_j,ab

where j runs over the joints that move a but not b or b but not a (common
ancestors move both rigidly), and L_j,ab is a lever arm: the sum of joint
offsets along the chain from j plus the geometry's offset and bounding radius
(1 for a prismatic j). Obstacles do not move. The bound over part of a segment is
proportional to its length, so a configuration inside a segment is within δ_ab/2
of relative motion of the nearer end point.

Two levels, both with coal's security margin (a pair counts as colliding when
closer than its margin):

1. every point is tested with each pair's margin inflated to
   ``μ_ab = max(margin, (margin + D_ab)/2)``, D_ab the pair's largest δ over any
   segment. A segment whose two end points pass is certified: clearance ≥ μ_ab ≥
   margin at the points and ≥ μ_ab − D_ab/2 ≥ margin/2 in between.
2. only the segments next to a point that failed level 1 are sub-sampled, with
   ``n = ceil(max δ / margin)`` sub-steps (adjacent samples ≤ margin of relative
   motion apart) and tested at ``margin``: again clearance ≥ margin/2 in between.

Pairs that no joint of the trajectory moves relative to each other (δ = 0 on every
segment) are tested once, at the first point, and left out of both levels.

A passing report therefore guarantees clearance ≥ ``margin`` at every point and
≥ ``margin / 2`` everywhere along the interpolated motion. In free space the
whole trajectory is certified by level 1 alone (one test per point).

Collision tests run on pinocchio's broad-phase manager pool over the whole batch
of configurations on all cores (``computeCollisionsInParallel``); only
configurations found colliding are re-run pair by pair to name the geometries.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from .codec import as_array
from .errors import BadRequest

DEFAULT_MARGIN = 0.01       # [m]
MAX_CONFIGS = 2_000_000     # configurations one check may test
MAX_REPORTED = 200          # collisions / violations listed in one report (counts are exact)
MAX_DIAGNOSED = 20          # colliding configurations re-run pair by pair to name the geometries


# ---- obstacles ----

def obstacle_geometry(ob: dict, i: int):
    """A wire obstacle → (name, coal geometry, SE3 placement); raises BadRequest naming the field."""
    field = f"obstacles[{i}]"
    shape = ob.get("shape")
    size = [float(x) for x in (ob.get("size") or [])]
    need = {"box": 3, "sphere": 1, "cylinder": 2, "halfspace": 0}
    if shape not in need:
        raise BadRequest(f"{field}.shape: {shape!r} is not one of {sorted(need)}")
    if len(size) != need[shape]:
        raise BadRequest(f"{field}.size: a {shape} takes {need[shape]} value(s), got {len(size)}")
    if any(not math.isfinite(x) or x <= 0 for x in size):
        raise BadRequest(f"{field}.size: sizes must be positive and finite")
    if shape == "box":
        geom = coal.Box(*size)
    elif shape == "sphere":
        geom = coal.Sphere(size[0])
    elif shape == "cylinder":
        geom = coal.Cylinder(size[0], size[1])
    else:
        geom = coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0)   # solid below local z = 0
    pose = ob.get("pose") or {}
    p = as_array(pose.get("position", [0, 0, 0]), f"{field}.pose.position", ndim=1, cols=3)
    q = as_array(pose.get("orientation", [0, 0, 0, 1]), f"{field}.pose.orientation", ndim=1, cols=4)
    nq = np.linalg.norm(q)
    if abs(nq - 1) > 1e-3:
        raise BadRequest(f"{field}.pose.orientation: norm {nq:.6g}; expected a unit quaternion [x, y, z, w]")
    M = pin.SE3(pin.Quaternion(q[3], q[0], q[1], q[2]).normalized().matrix(), p)
    return str(ob.get("name") or f"obstacle_{i}"), geom, M


@dataclass
class Setup:
    geom: object          # pin.GeometryModel with obstacles
    gdata: object         # pin.GeometryData (pair-by-pair diagnosis)
    pool: object          # broad-phase manager pool
    groups: np.ndarray    # (n_joints, n_groups) relative-motion lever arms
    pair_group: np.ndarray  # group index of each collision pair
    names: list
    margins: np.ndarray | None = None  # security margins currently set in the pool
    active: np.ndarray | None = None   # pairs currently active in the pool


class Gate:
    """Checks trajectories of one robot; obstacle sets are cached (pools copy the geometry)."""

    def __init__(self, robot, obstacles: list | None = None, margin: float = DEFAULT_MARGIN, threads: int = 2):
        self.robot = robot
        self.margin = float(margin)
        self.threads = threads
        self.persistent = list(obstacles or [])
        self._setups: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def setup(self, obstacles: list) -> Setup:
        key = repr(obstacles)
        if key in self._setups:
            self._setups.move_to_end(key)
            return self._setups[key]
        r = self.robot
        gm = r.geom.copy()
        n_robot = len(gm.geometryObjects)
        all_obs = self.persistent + list(obstacles)
        for i, ob in enumerate(all_obs):
            name, geom, M = obstacle_geometry(ob, i - len(self.persistent) if i >= len(self.persistent) else i)
            if gm.existGeometryName(name):
                raise BadRequest(f"obstacles[{i}].name: {name!r} is already the name of a geometry")
            oid = gm.addGeometryObject(pin.GeometryObject(name, 0, 0, M, geom))
            for g in range(n_robot):
                if gm.geometryObjects[g].parentJoint != 0:
                    gm.addCollisionPair(pin.CollisionPair(g, oid))
        gdata = pin.GeometryData(gm)
        for req in gdata.collisionRequests:
            req.security_margin = self.margin
        pool = pin.BroadPhaseManagerPool_DynamicAABBTreeCollisionManager(r.model, gm, self.threads)
        for gd in pool.getGeometryDatas():
            for req in gd.collisionRequests:
                req.security_margin = self.margin
        groups, pair_group = self._groups(gm, n_robot)
        s = Setup(gm, gdata, pool, groups, pair_group, [g.name for g in gm.geometryObjects])
        self._setups[key] = s
        while len(self._setups) > 8:
            self._setups.popitem(last=False)
        return s

    def _groups(self, gm, n_robot: int) -> np.ndarray:
        """Lever arms of relative motion per (joint of a, joint of b) group of collision pairs."""
        L = np.zeros((self.robot.lever.shape[0], len(gm.geometryObjects)))
        L[:, :n_robot] = self.robot.lever
        anc = L > 0
        cols, index, pair_group = {}, {}, []
        for cp in gm.collisionPairs:
            a, b = cp.first, cp.second
            key = (gm.geometryObjects[a].parentJoint, gm.geometryObjects[b].parentJoint, a >= n_robot or b >= n_robot)
            lev = L[:, a] * ~anc[:, b] + L[:, b] * ~anc[:, a]
            cols[key] = np.maximum(cols[key], lev) if key in cols else lev
            pair_group.append(index.setdefault(key, len(index)))
        groups = np.stack(list(cols.values()), axis=1) if cols else np.zeros((L.shape[0], 1))
        return groups, np.array(pair_group, dtype=np.intp)

    def _set_margins(self, s: Setup, margins: np.ndarray) -> None:
        """Per-pair security margins in every pool geometry data (skipped when unchanged)."""
        if s.margins is not None and np.array_equal(s.margins, margins):
            return
        values = margins.tolist()
        for gd in s.pool.getGeometryDatas():
            for req, mu in zip(gd.collisionRequests, values):
                req.security_margin = mu
        s.margins = margins.copy()

    def _set_active(self, s: Setup, active: np.ndarray) -> None:
        """Activate exactly the pairs in ``active`` in every pool geometry data."""
        prev = s.active if s.active is not None else np.ones_like(active)
        changed = np.nonzero(prev != active)[0].tolist()
        if not changed:
            s.active = active.copy()
            return
        on = active.tolist()
        for gd in s.pool.getGeometryDatas():
            for k in changed:
                (gd.activateCollisionPair if on[k] else gd.deactivateCollisionPair)(k)
        s.active = active.copy()

    def _collide(self, s: Setup, Q: np.ndarray) -> np.ndarray:
        """Indices of the columns of Q (nq, M) in collision under the pool's margins."""
        if Q.shape[1] == 0:
            return np.zeros(0, dtype=np.intp)
        res = pin.computeCollisionsInParallel(self.threads, s.pool, Q, True, False)
        return np.nonzero(np.array(res, dtype=bool))[0]   # copied while `res` is alive

    # ---- the check ----
    def check(self, names: list[str], t: np.ndarray, X: np.ndarray, velocities=None, accelerations=None,
              obstacles: list | None = None) -> dict:
        """Check a trajectory: names (k joints), t (T,) [s], X (T, k) positions; returns a CheckReport.

        Checks of one robot take turns (its pinocchio data and collision pools are shared)."""
        with self._lock:
            return self._check(names, t, X, velocities, accelerations, obstacles)

    def _check(self, names, t, X, velocities, accelerations, obstacles) -> dict:
        t0 = time.perf_counter()
        r = self.robot
        joints = r.columns(names)
        violations, n_viol = self.limits(joints, names, t, X, velocities, accelerations)
        s = self.setup(list(obstacles or []))
        T, m = X.shape[0], self.margin
        cols = [r.joints.index(j) for j in joints]
        d = r.difference(names, X[:-1], X[1:])                               # (T-1, k)
        bound = np.abs(d) @ s.groups[cols]                                    # (T-1, groups): relative motion
        worst = bound.max(axis=0) if T > 1 else np.ones(s.groups.shape[1])
        Q = np.ascontiguousarray(r.to_q(names, X).T)
        # pairs the trajectory never moves relative to each other: one test, at the first point
        static = worst[s.pair_group] == 0
        n_static = 0
        if static.any():
            self._set_active(s, np.ones(len(static), dtype=bool))
            self._set_margins(s, np.full(len(static), m))
            hits0 = self._collide(s, Q[:, :1])
            n_static = 1
        else:
            hits0 = np.zeros(0, dtype=np.intp)
        self._set_active(s, ~static)
        # level 1: every point, each pair inflated by half its largest motion over any segment
        self._set_margins(s, np.maximum(m, 0.5 * (m + worst))[s.pair_group])
        coarse = self._collide(s, Q)
        self._set_margins(s, np.full(len(s.pair_group), m))
        hits_pt = coarse[self._collide(s, Q[:, coarse])] if coarse.size else coarse
        hits_pt = np.union1d(hits_pt, hits0)
        # level 2: the segments next to a point that failed level 1 are sub-sampled at the margin
        segs = np.unique(np.concatenate([coarse - 1, coarse]))
        segs = segs[(segs >= 0) & (segs < T - 1)]
        Xs, seg_of, lam = self.substeps(X, d, bound, segs)
        Qs = np.ascontiguousarray(r.to_q(names, Xs).T) if len(Xs) else np.zeros((r.model.nq, 0))
        hits_sub = self._collide(s, Qs)
        found = sorted([(float(t[i]), int(i), Q[:, i], False) for i in hits_pt] +
                       [(float(t[seg_of[h]] + lam[h] * (t[seg_of[h] + 1] - t[seg_of[h]])), int(seg_of[h]), Qs[:, h], True)
                        for h in hits_sub], key=lambda x: x[0])
        collisions = []
        for tt, index, q, between in found[:MAX_DIAGNOSED]:
            for a, b, point in self.pairs_in_collision(q, s):
                collisions.append({"index": index, "time": tt, "a": a, "b": b, "between": between, "point": point})
        n_hits = len(found)
        n_checked = int(Q.shape[1] + coarse.size + Qs.shape[1] + n_static)
        failures = [(c["time"], c["index"], "collision") for c in collisions]
        failures += [(v["time"], v["index"], v["kind"]) for v in violations]
        first = min(failures) if failures else None
        return {
            "ok": not failures,
            "first_failure": None if first is None else {"index": first[1], "time": first[0], "kind": first[2]},
            "collisions": collisions,
            "collision_count": n_hits,
            "limit_violations": violations,
            "violation_count": n_viol,
            "unreachable": [],
            "checked": n_checked,
            "margin": self.margin,
            "guarantee": "clearance >= margin at checked configurations, >= margin/2 between them",
            "seconds": time.perf_counter() - t0,
        }

    def substeps(self, X, d, bound, segs):
        """Sub-steps of segments ``segs`` so adjacent samples differ by ≤ margin of relative motion."""
        if segs.size == 0:
            return np.zeros((0, X.shape[1])), np.zeros(0, dtype=np.intp), np.zeros(0)
        extra = np.maximum(np.ceil(bound[segs].max(axis=1) / self.margin).astype(np.int64) - 1, 0)
        if extra.sum() > MAX_CONFIGS:
            raise BadRequest(f"trajectory: checking it needs {int(extra.sum())} configurations (limit {MAX_CONFIGS}); "
                             "the motion between points is too large — use a finer time step")
        seg_of = np.repeat(segs, extra)
        starts = np.cumsum(extra) - extra
        k = np.arange(int(extra.sum())) - np.repeat(starts, extra) + 1
        lam = k / np.repeat(extra + 1, extra)
        return X[seg_of] + lam[:, None] * d[seg_of], seg_of, lam

    def pairs_in_collision(self, q: np.ndarray, s: Setup) -> list[tuple[str, str, list[float]]]:
        """The colliding pairs at q, each with the contact point [m, base frame]: the midpoint of the two
        geometries' nearest points (within the margin they need not touch)."""
        r = self.robot
        pin.computeCollisions(r.model, r.data, s.geom, s.gdata, q, False)
        out = []
        for k, cp in enumerate(s.geom.collisionPairs):
            if s.gdata.collisionResults[k].isCollision():
                dr = pin.computeDistance(s.geom, s.gdata, k)
                point = 0.5 * (np.asarray(dr.getNearestPoint1()) + np.asarray(dr.getNearestPoint2()))
                out.append((s.names[cp.first], s.names[cp.second], [float(x) for x in point]))
        return out

    def limits(self, joints, names, t, X, V=None, A=None):
        """Every position/velocity/acceleration limit violation (at most MAX_REPORTED listed)."""
        eps = 1e-9
        out, count = [], 0
        lo = np.array([j.lower for j in joints])
        hi = np.array([j.upper for j in joints])
        vmax = np.array([j.velocity for j in joints])
        amax = np.array([j.acceleration for j in joints])
        if V is None and len(t) > 1:
            V = np.zeros_like(X)
            V[1:] = self.robot.difference(names, X[:-1], X[1:]) / np.diff(t)[:, None]
        if A is None and V is not None and len(t) > 1:
            A = np.zeros_like(X)
            A[1:] = np.diff(V, axis=0) / np.diff(t)[:, None]
        checks = [("position", X, lambda v: (v < lo - eps) | (v > hi + eps), lambda v, c: lo[c] if v < lo[c] else hi[c])]
        if V is not None:
            checks.append(("velocity", V, lambda v: np.abs(v) > vmax * (1 + 1e-6) + eps, lambda v, c: vmax[c]))
        if A is not None and np.isfinite(amax).any():
            checks.append(("acceleration", A, lambda v: np.abs(v) > amax * (1 + 1e-6) + eps, lambda v, c: amax[c]))
        for kind, values, bad, limit in checks:
            mask = bad(values)
            count += int(mask.sum())
            for i, c in np.argwhere(mask)[: max(0, MAX_REPORTED - len(out))]:
                v = float(values[i, c])
                out.append({"index": int(i), "time": float(t[i]), "joint": names[c], "kind": kind,
                            "value": v, "limit": float(limit(v, c))})
        return out, count


def self_collision_matrix(robot, margin: float = DEFAULT_MARGIN, samples: int = 1000, seed: int = 0) -> list:
    """Pairs to disable for a robot without an SRDF (what MoveIt's setup assistant does).

    Adjacent links, pairs colliding in the default configuration, pairs colliding in
    nearly every random configuration, and pairs never colliding over ``samples``
    random configurations. Returns ``[[name_a, name_b, reason], ...]``.
    """
    m, gm = robot.model, robot.geom
    gd = pin.GeometryData(gm)
    for req in gd.collisionRequests:
        req.security_margin = margin
    names = [g.name for g in gm.geometryObjects]
    pairs = [(cp.first, cp.second) for cp in gm.collisionPairs]
    disabled = {}
    for k, (a, b) in enumerate(pairs):
        ja, jb = gm.geometryObjects[a].parentJoint, gm.geometryObjects[b].parentJoint
        if m.parents[ja] == jb or m.parents[jb] == ja or ja == jb:
            disabled[k] = "adjacent"
    pin.computeCollisions(m, robot.data, gm, gd, robot.q_default, False)
    for k in range(len(pairs)):
        if k not in disabled and gd.collisionResults[k].isCollision():
            disabled[k] = "default"
    rng_state = np.random.get_state()
    np.random.seed(seed)
    pin.seed(seed)
    try:
        hits = np.zeros(len(pairs), dtype=np.int64)
        for _ in range(samples):
            q = pin.randomConfiguration(m)
            pin.computeCollisions(m, robot.data, gm, gd, q, False)
            hits += np.fromiter((r.isCollision() for r in gd.collisionResults), dtype=bool, count=len(pairs))
    finally:
        np.random.set_state(rng_state)
    for k in range(len(pairs)):
        if k in disabled:
            continue
        if hits[k] == 0:
            disabled[k] = "never"
        elif hits[k] >= 0.95 * samples:
            disabled[k] = "always"
    return [[names[pairs[k][0]], names[pairs[k][1]], why] for k, why in sorted(disabled.items())]


def disable_pairs(robot, disabled: list) -> None:
    """Remove ``[[a, b, reason], ...]`` pairs from the robot's collision model."""
    gm = robot.geom
    for a, b, _ in disabled:
        ia, ib = gm.getGeometryId(a), gm.getGeometryId(b)
        cp = pin.CollisionPair(ia, ib)
        if gm.existCollisionPair(cp):
            gm.removeCollisionPair(cp)
