"""The self-collision pair matrix: which link pairs can never collide (sampled), and the verification that
pairs an SRDF disables really cannot."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .constants import DEFAULT_MARGIN


class _PairSampler:
    """Which of a geometry model's collision pairs collide in a configuration, at each pair's request margin.

    A pair whose bounding spheres (each geometry's local AABB centre and radius, placed) are farther apart than
    the two radii plus ``margin`` cannot collide: only the other pairs go to coal (``pin.computeCollision``).
    On tiago's 1958 pairs that is ~210 a configuration, and sampling 2.4× faster than ``computeCollisions``
    on them all. The answers are coal's, pair by pair (GJK's warm start differs, so a pair touching to
    within its tolerance can read the other way once in a few hundred thousand tests)."""

    def __init__(self, model, geom_model, margin: float):
        self.model, self.geom = model, geom_model
        self.data, self.gd = model.createData(), pin.GeometryData(geom_model)
        for req in self.gd.collisionRequests:
            req.security_margin = margin
        self.pairs = np.array([(cp.first, cp.second) for cp in geom_model.collisionPairs], dtype=np.int64).reshape(-1, 2)
        centre, radius = [], []
        for g in geom_model.geometryObjects:
            g.geometry.computeLocalAABB()
            centre.append(np.asarray(g.geometry.aabb_center, dtype=float))
            radius.append(g.geometry.aabb_radius)
        self.centre = np.array(centre).reshape(-1, 3)
        radius = np.asarray(radius, dtype=float)
        self.reach = radius[self.pairs[:, 0]] + radius[self.pairs[:, 1]] + margin + 1e-9

    def __call__(self, q) -> np.ndarray:
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gd, q)
        H = np.array([M.homogeneous for M in self.gd.oMg])
        C = np.einsum("gij,gj->gi", H[:, :3, :3], self.centre) + H[:, :3, 3]
        near = np.nonzero(np.linalg.norm(C[self.pairs[:, 0]] - C[self.pairs[:, 1]], axis=1) <= self.reach)[0]
        hit = np.zeros(len(self.pairs), dtype=bool)
        for k in near.tolist():
            hit[k] = pin.computeCollision(self.geom, self.gd, k)
        return hit


def self_collision_matrix(robot, margin: float = DEFAULT_MARGIN, samples: int = 1000, seed: int = 0) -> list:
    """Pairs to disable for a robot without an SRDF (what MoveIt's setup assistant does).

    Adjacent links, pairs colliding in the default configuration, pairs colliding in
    nearly every random configuration, and pairs never colliding over ``samples``
    random configurations. Returns ``[[name_a, name_b, reason], ...]``.
    """
    m, gm = robot.model, robot.geom
    names = [g.name for g in gm.geometryObjects]
    pairs = [(cp.first, cp.second) for cp in gm.collisionPairs]
    disabled = {}
    for k, (a, b) in enumerate(pairs):
        ja, jb = gm.geometryObjects[a].parentJoint, gm.geometryObjects[b].parentJoint
        if m.parents[ja] == jb or m.parents[jb] == ja or ja == jb:
            disabled[k] = "adjacent"
    sample = _PairSampler(m, gm, margin)
    for k in np.flatnonzero(sample(robot.q_default)).tolist():
        disabled.setdefault(k, "default")
    rng_state = np.random.get_state()
    np.random.seed(seed)
    pin.seed(seed)
    try:
        hits = np.zeros(len(pairs), dtype=np.int64)
        for _ in range(samples):
            hits += sample(pin.randomConfiguration(m))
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


def verify_disabled_pairs(robot, samples: int = 2000, seed: int = 0, srdf_reasons: dict | None = None,
                          margin: float = DEFAULT_MARGIN) -> list:
    """Self-collision pairs that are disabled (by an SRDF or a computed matrix) checked, not trusted.

    Over ``samples`` random configurations within the limits (seeded: the same every run), with
    the geometry the gate uses (``robot.geom``: convex hulls for URDF robots) and no margin,
    every disabled pair is classified:

    * ``adjacent`` — parent and child links, or links fixed to the same joint: they touch by design;
    * ``never`` — collides in none of the samples;
    * ``always`` — collides in ≥ 95 % of them (a model whose hulls overlap for good; it cannot be checked);
    * ``default`` — collides in the default configuration at the gate's ``margin`` (so the robot could
      not start: e.g. gripper fingers that close on each other). Verified too: the reason says the pair's
      clearance at rest and in how many samples it comes closer than that by more than margin/2 — 0 % for a
      pair that overlaps by its mounting and never closes further (tiago's torso column and arm 1), many for
      a hand that closes on itself (its palm and fingers);
    * ``hull_only`` — the hulls collide in some samples but the robot's meshes never do
      (``robot.mesh_geometry()``, when the robot offers it): the meshes are apart, the hulls
      too coarse to check the pair without refusing good motions;
    * ``enabled`` — anything else really collides (the meshes confirm it where there are
      meshes): the pair is turned back on and the gate checks it from now on.

    Returns ``[[a, b, reason, hits], ...]`` for every pair that was disabled (geometry names;
    ``srdf_reasons`` {frozenset(link names): reason} adds what the SRDF said, as ``reason (srdf: X)``).
    """
    m, gm = robot.model, robot.geom
    full = gm.copy()
    full.addAllCollisionPairs()
    active = {(cp.first, cp.second) for cp in gm.collisionPairs} | {(cp.second, cp.first) for cp in gm.collisionPairs}
    pairs = [(cp.first, cp.second) for cp in full.collisionPairs]
    cand = [k for k, p in enumerate(pairs) if p not in active]
    if not cand:
        return []
    names = [g.name for g in full.geometryObjects]
    test = full.copy()
    test.removeAllCollisionPairs()
    for k in cand:
        test.addCollisionPair(pin.CollisionPair(*pairs[k]))
    lo = np.where(np.isfinite(m.lowerPositionLimit), m.lowerPositionLimit, -np.pi)
    hi = np.where(np.isfinite(m.upperPositionLimit), m.upperPositionLimit, np.pi)
    rng = np.random.default_rng(seed)
    hits = np.zeros(len(cand), dtype=np.int64)
    hit_qs: dict[int, list] = {}
    sample = _PairSampler(m, test, 0.0)
    sampled = []
    for _ in range(samples):
        q = pin.normalize(m, lo + rng.random(m.nq) * (hi - lo))
        sampled.append(q)
        col = sample(q)
        hits += col
        for i in np.nonzero(col)[0][:]:
            if len(hit_qs.setdefault(int(i), [])) < 50:
                hit_qs[int(i)].append(q)
    gd, data = sample.gd, sample.data
    for req in gd.collisionRequests:
        req.security_margin = margin
    pin.computeCollisions(m, data, test, gd, robot.q_default, False)
    at_default = np.fromiter((r.isCollision() for r in gd.collisionResults), dtype=bool, count=len(cand))
    mesh = robot.mesh_geometry() if hasattr(robot, "mesh_geometry") else None
    rest = _rest_clearance(m, test, [i for i in range(len(cand)) if at_default[i] and hits[i] < 0.95 * samples],
                           robot.q_default, sampled, margin)
    out = []
    for i, k in enumerate(cand):
        a, b = pairs[k]
        ja, jb = full.geometryObjects[a].parentJoint, full.geometryObjects[b].parentJoint
        if ja == jb or m.parents[ja] == jb or m.parents[jb] == ja:
            why = "adjacent"
        elif hits[i] == 0:
            why = "never"
        elif hits[i] >= 0.95 * samples:
            why = "always"
        elif at_default[i]:
            d0, closer = rest.get(i, (0.0, 0))
            why = (f"default (at rest {1000 * d0:.1f} mm apart; {100 * closer / samples:.1f} % of the samples "
                   f"{500 * margin:.0f} mm closer)")
        elif mesh is not None and not _meshes_collide(m, mesh, names[a], names[b], hit_qs.get(i, [])):
            why = "hull_only"
        else:
            why = "enabled"
        if srdf_reasons is not None:
            la, lb = (m.frames[full.geometryObjects[x].parentFrame].name for x in (a, b))
            said = srdf_reasons.get(frozenset((la, lb)))
            if said:
                why = f"{why} (srdf: {said})"
        out.append([names[a], names[b], why, int(hits[i])])
    return out


def _rest_clearance(model, geom, pairs: list, q_rest, configs: list, margin: float) -> dict:
    """{pair index in ``geom``: (its distance at ``q_rest``, how many of ``configs`` bring it closer than that by
    more than margin/2)} — what a pair that collides at rest does elsewhere."""
    if not pairs:
        return {}
    g = geom.copy()
    g.removeAllCollisionPairs()
    for k in pairs:
        cp = geom.collisionPairs[k]
        g.addCollisionPair(pin.CollisionPair(cp.first, cp.second))
    gd, data = pin.GeometryData(g), model.createData()

    def distances(q):
        pin.updateGeometryPlacements(model, data, g, gd, q)
        return np.array([pin.computeDistance(g, gd, j).min_distance for j in range(len(pairs))])
    d0 = distances(q_rest)
    closer = np.zeros(len(pairs), dtype=np.int64)
    for q in configs:
        closer += distances(q) < d0 - 0.5 * margin
    return {k: (float(d0[j]), int(closer[j])) for j, k in enumerate(pairs)}


def _meshes_collide(model, mesh_geom, a: str, b: str, configs: list) -> bool:
    """Whether geometries a and b of a mesh collision model touch in any of ``configs``."""
    if not (mesh_geom.existGeometryName(a) and mesh_geom.existGeometryName(b)) or not configs:
        return True                  # no meshes to tell: trust the hulls (conservative)
    g = mesh_geom.copy()
    g.removeAllCollisionPairs()
    g.addCollisionPair(pin.CollisionPair(g.getGeometryId(a), g.getGeometryId(b)))
    gd = pin.GeometryData(g)
    gd.collisionRequests[0].security_margin = 0.0
    data = model.createData()
    return any(pin.computeCollisions(model, data, g, gd, q, True) for q in configs)


def enable_pairs(robot, verified: list) -> None:
    """Turn the pairs :func:`verify_disabled_pairs` found colliding back on in the robot's collision model."""
    gm = robot.geom
    for a, b, why, _ in verified:
        if why.startswith("enabled") and gm.existGeometryName(a) and gm.existGeometryName(b):
            cp = pin.CollisionPair(gm.getGeometryId(a), gm.getGeometryId(b))
            if not gm.existCollisionPair(cp):
                gm.addCollisionPair(cp)


def disable_pairs(robot, disabled: list) -> None:
    """Remove ``[[a, b, reason], ...]`` pairs from the robot's collision model."""
    gm = robot.geom
    for a, b, _ in disabled:
        ia, ib = gm.getGeometryId(a), gm.getGeometryId(b)
        cp = pin.CollisionPair(ia, ib)
        if gm.existCollisionPair(cp):
            gm.removeCollisionPair(cp)

