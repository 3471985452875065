"""Configuration-independent bounds on how far the robot's geometry moves: lever arms per joint (the
between-point guarantee's relative-motion bound) and the robot's reach from its base frame."""

from __future__ import annotations

import math

import numpy as np


def world_reach(robot) -> float:
    """A bound on how far from the base frame's origin any point of the robot's moving geometries gets, in any
    configuration (the sum of joint offsets along each chain, prismatic travel, the geometry's own offset and
    radius); inf when a joint can carry it anywhere (a free-flyer, planar or unbounded prismatic joint)."""
    m = robot.model
    best = 0.0
    for g in robot.geom.geometryObjects:
        if g.parentJoint == 0:
            continue
        g.geometry.computeLocalAABB()
        reach = (np.linalg.norm(g.placement.translation) + np.linalg.norm(g.geometry.aabb_center)
                 + g.geometry.aabb_radius)
        k = g.parentJoint
        while k > 0:
            jm = m.joints[k]
            kind = jm.shortname()
            if "FreeFlyer" in kind or "Planar" in kind:
                return math.inf
            if "Prismatic" in kind:
                lo, hi = m.lowerPositionLimit[jm.idx_q], m.upperPositionLimit[jm.idx_q]
                if not (math.isfinite(lo) and math.isfinite(hi)):
                    return math.inf
                reach += max(abs(lo), abs(hi))
            reach += np.linalg.norm(m.jointPlacements[k].translation)
            k = m.parents[k]
        best = max(best, reach)
    return best


def lever_arms(robot) -> tuple[np.ndarray, np.ndarray]:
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
    m = robot.model
    col = {j.index: c for c, j in enumerate(robot.joints)}
    by_q = {j.idx_q: c for c, j in enumerate(robot.joints) if j.kind != "continuous"}
    L = np.zeros((len(robot.joints), len(robot.geom.geometryObjects)))
    A = np.zeros(L.shape, dtype=bool)
    for gi, g in enumerate(robot.geom.geometryObjects):
        reach = (np.linalg.norm(g.placement.translation) + np.linalg.norm(g.geometry.aabb_center)
                 + g.geometry.aabb_radius)
        k = g.parentJoint
        while k > 0:
            jm = m.joints[k]
            if k in col:
                j = robot.joints[col[k]]
                L[col[k], gi] += 1.0 if j.kind == "prismatic" else reach
                A[col[k], gi] = True
                if j.kind == "prismatic":
                    reach += max(abs(j.lower), abs(j.upper)) if math.isfinite(j.upper) else 0.0
            elif jm.shortname() == "JointModelMimic" and jm.idx_q in by_q:
                mimic = jm.extract()
                master = robot.joints[by_q[jm.idx_q]]
                L[by_q[jm.idx_q], gi] += abs(mimic.scaling) * (1.0 if master.kind == "prismatic" else reach)
                if master.kind == "prismatic":
                    reach += abs(mimic.scaling) * max(abs(master.lower), abs(master.upper)) + abs(mimic.offset) \
                        if math.isfinite(master.upper) else 0.0
            reach += np.linalg.norm(m.jointPlacements[k].translation)
            k = m.parents[k]
    return L, A

