"""The safety gate: a trajectory checked against limits and collisions at every point and between points
(the levels of the between-point guarantee: see :mod:`daemon.safety`)."""

from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict

import coal
import numpy as np
import pinocchio as pin

from .. import tall
from ..codec import pack
from ..errors import BadRequest
from ..handoff import checkpoint
from .batches import in_collision
from .constants import (
    DEFAULT_MARGIN, FEW_PAIRS, MARGIN_STEP, MAX_BUILT, MAX_BUILT_BYTES, MAX_CONFIGS, MAX_DIAGNOSED, MAX_REPORTED,
    PLAIN_PAIRS, TUBE_LEVELS)
from .geometry import OBSTACLE_PREFIX, obstacle_geometry
from .interpolation import curve_samples, followed_motion
from .limits import JointLimitChecks
from .reach import lever_arms, world_reach
from .setup import Setup
from .tube import TubeCertifier




class Gate(TubeCertifier, JointLimitChecks):
    """Checks trajectories of one robot; obstacle sets are cached (pools copy the geometry)."""

    def __init__(self, robot, obstacles: list | None = None, margin: float = DEFAULT_MARGIN, threads: int = 2):
        self.robot = robot
        self.lever, self.ancestor = lever_arms(robot)
        self.margin = float(margin)
        self.threads = threads
        self.persistent = list(obstacles or [])
        self._setups: OrderedDict = OrderedDict()
        self._built: OrderedDict = OrderedDict()     # one obstacle's bytes -> (name, geometry, placement, far)
        self._built_bytes = 0
        self._lock = threading.Lock()
        self.reach = world_reach(robot)
        self._per_joints: dict = {}                  # joint names -> their indices and limits (_joint_arrays)

    def _obstacle(self, ob, i: int):
        """``obstacle_geometry`` and whether it is out of reach (:meth:`_far`), both worked out once per
        distinct obstacle (a scene of 1,000 boxes plus one request obstacle builds one geometry, not 1,001)."""
        key = pack(ob)
        hit = self._built.get(key)
        if hit is None:
            name, geom, M = obstacle_geometry(ob, i, self.robot)
            hit = self._built[key] = (name, geom, M, self._far(geom, M))
            self._built_bytes += len(key)
            # bounded by count and by size (a mesh's hull costs about what its vertices do): a stream of distinct
            # request obstacles cannot grow the daemon (the fuzz run grew 43 MB on check alone)
            while len(self._built) > MAX_BUILT or (self._built_bytes > MAX_BUILT_BYTES and len(self._built) > 1):
                old, _ = self._built.popitem(last=False)
                self._built_bytes -= len(old)
        else:
            self._built.move_to_end(key)
        return hit

    def _far(self, geom, M) -> bool:
        """Whether an obstacle lies beyond every moving geometry's reach, by more than the widest clearance the
        gate or the tube ever asks about: it can never be within any margin, so it gets no collision pairs."""
        if isinstance(geom, coal.Halfspace):
            return False
        geom.computeLocalAABB()
        centre = M.act(np.asarray(geom.aabb_center, dtype=float))
        slack = max(TUBE_LEVELS) + 2 * self.margin
        return bool(np.linalg.norm(centre) - geom.aabb_radius > self.reach + slack)

    def probe(self, obstacles: list | None = None):
        """A :class:`~daemon.safety.probe.ClearanceProbe` of this robot among ``obstacles`` (the config's are
        added, as in :meth:`check`), with geometry data of its own."""
        from .probe import ClearanceProbe
        with self._lock:
            geom = self.setup(list(obstacles or [])).geom.copy()
        return ClearanceProbe(self.robot, geom, 0.5 * self.margin)

    def setup(self, obstacles: list) -> Setup:
        # the whole obstacle list, exactly: repr() would abbreviate a large vertex array with "..."
        key = hashlib.sha256(pack(obstacles)).hexdigest() if obstacles else ""
        if key in self._setups:
            self._setups.move_to_end(key)
            return self._setups[key]
        r = self.robot
        gm = r.geom.copy()
        n_robot = len(gm.geometryObjects)
        all_obs = self.persistent + list(obstacles)
        shown = [g.name for g in gm.geometryObjects]
        moving = np.array([g.parentJoint != 0 for g in gm.geometryObjects], dtype=bool)
        seen, added, listed = set(), [], []
        for i, ob in enumerate(all_obs):
            name, geom, M, far = self._obstacle(ob, i - len(self.persistent) if i >= len(self.persistent) else i)
            # obstacles live in a namespace of their own: a scene obstacle named like one of the robot's
            # geometries (panda_link0_0) can neither replace nor block it
            if name in seen:
                raise BadRequest(f"obstacles[{i}].name: {name!r} is already the name of an obstacle")
            seen.add(name)
            listed.append(name)
            if far:
                continue                  # out of reach: reported as checked, costs no pair
            shown.append(name)            # by geometry index: diagnoses name pairs with it
            added.append(gm.addGeometryObject(pin.GeometryObject(OBSTACLE_PREFIX + name, 0, 0, M, geom), r.model))
        if added:
            # every moving robot geometry against every obstacle, the robot's own pairs as they were: one
            # boolean map (addCollisionPair one by one was quadratic: 1.4 s for 1,000 boxes)
            n = len(gm.geometryObjects)
            pairs = np.zeros((n, n), dtype=bool)
            for cp in gm.collisionPairs:
                pairs[min(cp.first, cp.second), max(cp.first, cp.second)] = True
            pairs[np.ix_(np.nonzero(moving)[0], np.asarray(added))] = True
            gm.setCollisionPairs(pairs, True)
        gdata = pin.GeometryData(gm)
        for req in gdata.collisionRequests:
            req.security_margin = self.margin
        pool = pin.BroadPhaseManagerPool_DynamicAABBTreeCollisionManager(r.model, gm, self.threads)
        for gd in pool.getGeometryDatas():
            for req in gd.collisionRequests:
                req.security_margin = self.margin
        groups, pair_group = self._groups(gm, n_robot)
        s = Setup(gm, gdata, pool, groups, pair_group, shown, listed=listed)
        self._setups[key] = s
        while len(self._setups) > 8:
            self._setups.popitem(last=False)
        return s

    def _groups(self, gm, n_robot: int) -> np.ndarray:
        """Lever arms of relative motion per (joint of a, joint of b, with an obstacle) group of collision
        pairs: (n_joints, n_groups) and each pair's group (vectorised over pairs)."""
        n_geom = len(gm.geometryObjects)
        L = np.zeros((self.lever.shape[0], n_geom))
        L[:, :n_robot] = self.lever
        anc = np.zeros(L.shape, dtype=bool)
        anc[:, :n_robot] = self.ancestor
        if len(gm.collisionPairs) == 0:
            return np.zeros((L.shape[0], 1)), np.zeros(0, dtype=np.intp)
        ab = np.array([(cp.first, cp.second) for cp in gm.collisionPairs], dtype=np.intp)
        a, b = ab[:, 0], ab[:, 1]
        parent = np.array([g.parentJoint for g in gm.geometryObjects], dtype=np.intp)
        keys = np.stack([parent[a], parent[b], (a >= n_robot) | (b >= n_robot)], axis=1)
        _, first, pair_group = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        # groups numbered in order of first appearance, as the pairs list them
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        pair_group = rank[pair_group.ravel()]
        lev = (L[:, a] + L[:, b]) * ~(anc[:, a] & anc[:, b])    # a common tree ancestor moves both rigidly
        groups = np.zeros((L.shape[0], len(order)))
        np.maximum.at(groups.T, pair_group, lev.T)
        return groups, pair_group.astype(np.intp)

    def _set_margins(self, s: Setup, margins: np.ndarray) -> None:
        """The per-pair security margins the next :meth:`_collide` tests with (set in a pool when it is used)."""
        s.margins = np.asarray(margins, dtype=float)
        s.margins_key = None

    def _static_hits(self, s: Setup, static: np.ndarray, q: np.ndarray) -> bool:
        """Whether a static pair collides (at the margin) at configuration q: a geometry data of its own,
        so the pool's activations and margins stay as level 1 needs them."""
        if s.static_gdata is None:
            s.static_gdata = pin.GeometryData(s.geom)
            for req in s.static_gdata.collisionRequests:
                req.security_margin = self.margin
        if s.static_mask is None or not np.array_equal(s.static_mask, static):
            s.static_gdata.setActiveCollisionPairs(s.geom, self._table(s, static), True)
            s.static_mask = static.copy()
        r = self.robot
        return bool(pin.computeCollisions(r.model, r.data, s.geom, s.static_gdata, q, True))

    def _table(self, s: Setup, per_pair: np.ndarray) -> np.ndarray:
        """A geometry-by-geometry map with each collision pair's value at (first, second) (first < second)."""
        if s.pair_flat is None:
            ab = np.array([(cp.first, cp.second) for cp in s.geom.collisionPairs], dtype=np.intp).reshape(-1, 2)
            s.pair_flat = ab[:, 0] * len(s.geom.geometryObjects) + ab[:, 1]
        n = len(s.geom.geometryObjects)
        table = np.zeros(n * n, dtype=per_pair.dtype)
        table[s.pair_flat] = per_pair
        return table.reshape(n, n)

    def _set_active(self, s: Setup, active: np.ndarray) -> None:
        """The pairs the next :meth:`_collide` tests (activated in a pool when it is used)."""
        s.active = np.asarray(active, dtype=bool)
        s.active_key = None

    def _collide(self, s: Setup, Q: np.ndarray) -> np.ndarray:
        """Indices of the columns of Q (nq, M) in collision, each pair at its margin (:meth:`_set_margins`),
        the pairs of :meth:`_set_active` only. The broad-phase pool (its AABB tree skips the far pairs) for
        many pairs near the gate's margin; the plain geometry pool, which tests only the active pairs and
        updates no tree of every geometry, for a few pairs, or for up to PLAIN_PAIRS at inflated margins
        (level 0: the tree then culls next to nothing and costs its update). A pool's margins and activations
        are set (one pinocchio call per thread's data, from a geometry-by-geometry map) only when they
        changed (compared by their bytes)."""
        if Q.shape[1] == 0:
            return np.zeros(0, dtype=np.intp)
        if s.active_key is None and s.active is not None:
            s.active_key = s.active.tobytes()
            s.n_active = int(s.active.sum())
        if s.margins_key is None and s.margins is not None:
            s.margins_key = s.margins.tobytes()
            s.wide = bool(s.margins.size) and float(s.margins.max()) > 2 * self.margin
        n_active = s.n_active if s.active is not None else len(s.pair_group)
        plain = n_active <= FEW_PAIRS or (n_active <= PLAIN_PAIRS and s.margins is not None and s.wide)
        if plain and s.plain_pool is None:
            s.plain_pool = pin.GeometryPool(self.robot.model, s.geom, self.threads)
        pool = s.plain_pool if plain else s.pool
        applied = s.applied.get(id(pool))
        if applied is None:             # the thread datas as a list: a pinocchio vector is slow to iterate
            applied = s.applied[id(pool)] = [None, None, list(pool.getGeometryDatas()), {}]
        if s.margins is not None and applied[0] != s.margins_key:
            table = self._table(s, s.margins)
            for gd in applied[2]:
                gd.setSecurityMargins(s.geom, table, True, True)
            applied[0] = s.margins_key
        if s.active is not None and applied[1] != s.active_key:
            table = self._table(s, s.active)
            for gd in applied[2]:
                gd.setActiveCollisionPairs(s.geom, table, True)
            applied[1] = s.active_key
        return in_collision(pool, Q, applied, self.threads)

    # ---- the check ----
    def check(self, names: list[str], t: np.ndarray, X: np.ndarray, velocities=None, accelerations=None,
              obstacles: list | None = None, start_velocity: np.ndarray | None = None,
              measured_start: np.ndarray | None = None) -> dict:
        """Check a trajectory: names (k joints), t (T,) [s], X (T, k) positions; returns a CheckReport.

        ``velocities`` (T, k), when given, are what the robot is sent: the motion between points
        is then the cubic Hermite curve (module docstring). The robot leaves the first point with
        the velocity it really has, ``start_velocity`` (k,) (default: at rest), whatever the
        plan's first velocity says: that is the curve of the first segment the follower takes
        and the one checked. ``accelerations`` are only compared with the recomputed ones.
        ``measured_start`` (k,): the robot's measured positions before it follows the trajectory; a joint
        outside its range there may only move back toward it (:meth:`limits`).
        Checks of one robot take turns (its pinocchio data and collision pools are shared)."""
        with self._lock:
            return self._check(names, t, X, velocities, accelerations, obstacles, start_velocity, measured_start)

    def _check(self, names, t, X, velocities, accelerations, obstacles, start_velocity=None,
               measured_start: np.ndarray | None = None) -> dict:
        t0 = time.perf_counter()
        r = self.robot
        joints = r.columns(names)
        if not (np.isfinite(X).all() and np.isfinite(t).all()):
            raise BadRequest("trajectory: positions and times must be finite")
        X = r.unwrap(names, X)
        supplied = velocities
        if velocities is not None and len(velocities):
            velocities = np.array(velocities, dtype=float, copy=True)
            velocities[0] = 0.0 if start_velocity is None else start_velocity
        S, vel, acc, between = followed_motion(t, X, velocities)
        violations, n_viol = self.limits(joints, names, t, X, vel, acc, between, measured_start)
        mismatch, n_mis = self.mismatches(joints, names, t, X, supplied, accelerations)
        violations += mismatch[: max(0, MAX_REPORTED - len(violations))]
        n_viol += n_mis
        s = self.setup(list(obstacles or []))
        T, m = X.shape[0], self.margin
        cols = self._joint_arrays(joints)[0]
        G = s.groups[cols]                       # (k, groups): relative motion per unit joint motion
        # a group's bound over segments is S @ G; it is zero everywhere exactly when S.max(0) @ G is
        worst = tall.columns(np.max, S) @ G if T > 1 else np.ones(G.shape[1])
        Q = r.to_q_columns(names, X)
        # pairs the trajectory never moves relative to each other: one test, at the first point
        static = worst[s.pair_group] == 0
        n_static = int(static.any())
        hits0 = np.zeros(int(n_static and self._static_hits(s, static, Q[:, 0])), dtype=np.intp)
        self._set_active(s, ~static)
        # level 0: spans of segments certified whole by a test at their centre (coarse to fine)
        segs, n_spans = self._spans(s, Q, S, G, m, worst > 0)
        self._set_active(s, ~static)
        ends = coarse = hits_sub = np.zeros(0, dtype=np.intp)
        hits_pt, Qs, seg_of, lam = hits0, np.zeros((r.model.nq, 0)), None, None
        if T == 1 or segs.size:          # (level 0 certified every segment: nothing left to test)
            # level 1: the end points of the segments no span certified, each pair inflated by half its largest
            # motion over those segments (rounded up to 0.5 mm: similar trajectories then share margins)
            ends = np.unique(np.concatenate([segs, segs + 1])) if T > 1 else np.arange(T)
            bound = S[segs] @ G                                                  # (segs, groups)
            worst_left = bound.max(axis=0) if segs.size else np.zeros(G.shape[1])
            inflated = np.ceil(np.maximum(m, 0.5 * (m + worst_left)) / MARGIN_STEP) * MARGIN_STEP
            self._set_margins(s, inflated[s.pair_group])
            coarse = ends[self._collide(s, Q[:, ends])]
            if coarse.size:
                self._set_margins(s, np.full(len(s.pair_group), m))
            hits_pt = coarse[self._collide(s, Q[:, coarse])] if coarse.size else coarse
            hits_pt = np.union1d(hits_pt, hits0)
            # level 2: those segments next to a point that failed level 1 are sub-sampled at the margin
            near = np.isin(segs, coarse) | np.isin(segs + 1, coarse)
            Xs, seg_of, lam = self.substeps(t, X, velocities, bound[near], segs[near])
            Qs = r.to_q_columns(names, Xs) if len(Xs) else np.zeros((r.model.nq, 0))
            if Qs.shape[1]:
                self._set_margins(s, np.full(len(s.pair_group), m))
            hits_sub = self._collide(s, Qs)
        found = sorted([(float(t[i]), int(i), Q[:, i], False) for i in hits_pt] +
                       [(float(t[seg_of[h]] + lam[h] * (t[seg_of[h] + 1] - t[seg_of[h]])), int(seg_of[h]), Qs[:, h], True)
                        for h in hits_sub], key=lambda x: x[0])
        collisions = []
        for tt, index, q, between in found[:MAX_DIAGNOSED]:
            for a, b, point in self.pairs_in_collision(q, s):
                collisions.append({"index": index, "time": tt, "a": a, "b": b, "between": between, "point": point})
        n_hits = len(found)
        n_checked = int(n_spans + ends.size + coarse.size + Qs.shape[1] + n_static)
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
            "interpolation": "linear" if velocities is None else "hermite",
            "obstacles": list(s.listed),
            "guarantee": "clearance >= margin at checked configurations, >= margin/2 between them "
                         "(on the interpolation the robot follows)",
            "seconds": time.perf_counter() - t0,
        }

    def substeps(self, t, X, V, bound, segs):
        """Sub-steps of segments ``segs`` (their relative-motion bounds ``bound`` (segs, groups)) on the followed
        curve, adjacent samples ≤ margin of relative motion apart."""
        if segs.size == 0:
            return np.zeros((0, X.shape[1])), np.zeros(0, dtype=np.intp), np.zeros(0)
        need = np.maximum(np.ceil(bound.max(axis=1) / self.margin) - 1, 0)      # float: no overflow
        if not np.isfinite(need).all() or need.sum() > MAX_CONFIGS:
            raise BadRequest(f"trajectory: checking it needs {need.sum():.3g} configurations (limit {MAX_CONFIGS}); "
                             "the motion between points is too large — use a finer time step")
        return curve_samples(t, X, V, segs, need.astype(np.int64), first=1)

    def pairs_in_collision(self, q: np.ndarray, s: Setup) -> list[tuple[str, str, list[float]]]:
        """The colliding pairs at q, each with the contact point [m, base frame]: the midpoint of the two
        geometries' nearest points (within the margin they need not touch). One call tests every pair, the
        GIL held (~2 ms among 200 boxes): a checkpoint comes before each."""
        r = self.robot
        checkpoint()
        pin.computeCollisions(r.model, r.data, s.geom, s.gdata, q, False)
        out = []
        for k, cp in enumerate(s.geom.collisionPairs):
            if s.gdata.collisionResults[k].isCollision():
                checkpoint()
                dr = pin.computeDistance(s.geom, s.gdata, k)
                point = 0.5 * (np.asarray(dr.getNearestPoint1()) + np.asarray(dr.getNearestPoint2()))
                out.append((s.names[cp.first], s.names[cp.second], [float(x) for x in point]))
        return out
