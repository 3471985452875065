"""The safety gate: limits and collisions at every point and *between* points.

The interpolation contract
--------------------------
A robot (simulator or bridge) moves between consecutive command points along

* a straight line in joint space when the points carry no velocities (``linear``), or
* the cubic Hermite curve through the two positions with the two velocities when they
  do (``hermite``): ``h(s) = h00 q0 + h10 Δt v0 + h01 q1 + h11 Δt v1``, s ∈ [0, 1].

The gate checks exactly that curve. Continuous joints are unwrapped first (every step
wrapped to (−π, π]) and the executor sends the unwrapped values, so "the short way" is
the way that was checked and the way the robot turns.

Limits are never taken from the client: velocities and accelerations are recomputed
from positions and times (linear: the chord velocity of each segment, the robot starting
at rest; hermite: the exact maxima of |h'| and |h''| on each segment), and position
limits hold *between* points too (hermite: the extrema of each cubic). The robot leaves
the first point with the velocity it really has (at rest, or the measured velocity at
``execute``) whatever the plan's first velocity says, and it is at rest after the last
point: the first segment is checked from that velocity, and the stop after the last
point (from the final velocity within one more step) must respect the acceleration
limits. Supplied velocities that no motion within the acceleration limits through these
positions can have (farther than a·Δt/2 from the chords on both sides of their point;
tolerance 10 % of the limit + 0.05 rad/s) are failures of kind ``velocity_mismatch``;
supplied accelerations that disagree with ``np.gradient`` of the velocities (25 % +
0.5 rad/s²) are ``acceleration_mismatch`` (at the interior points: at the two ends a
one-sided difference cannot tell a jump from a lie, and the follower never uses them).

Between-point guarantee
-----------------------
For every joint j and segment, S_j is a bound on |dq_j/ds| along the followed curve
(linear: |Δq_j|; hermite: Δt · max |velocity|, exact: the velocity is quadratic in s).
For every collision pair (a, b) a configuration-independent bound on their *relative*
motion over a segment is

    δ_ab ≤ Σ_j S_j · L_j,ab

where j runs over the joints that move a or b but are not a common tree ancestor of
both (those move them rigidly), and L_j,ab is the sum of the lever arms of j on a and
on b: the sum of joint offsets along the chain from j plus the geometry's offset and
bounding radius (1 for a prismatic j; a mimic joint adds |scaling| × its lever arm to
its master). Obstacles do not move. A configuration inside a segment at s is within
S·s of the start and S·(1 − s) of the end, so within δ_ab/2 of the nearer end point.

Three levels, all with coal's security margin (a pair counts as colliding when
closer than its margin):

0. spans of segments are certified whole by one test inside each: the span [a, b]
   is tested at a point c in it with each pair's margin inflated to ``m + R_ab``,
   R_ab the cumulative δ of the segments from c back to a or on to b, whichever is
   larger (every configuration on the curve in the span is within R_ab of c). A pass
   certifies clearance ≥ margin on the whole span. Spans are cut coarse to fine where
   the summed motion crosses multiples of 2ρ, ρ = 15 cm, 7.5 cm, … (the cuts nest, so
   each level tests only the spans the last one left open) until they are two
   segments long. Groups of pairs that are close all along (a wrist beside its
   forearm) would fail every span for every pair: when the first level's middle span
   fails pair by pair, those groups are split off and certified on their own spans
   (their own, slower motion cut them; only their pairs active).
1. the end points of the segments no span certified are tested with each pair's
   margin inflated to ``μ_ab = max(margin, (margin + D_ab)/2)``, D_ab the pair's largest
   δ over those segments. A segment whose two end points pass is certified:
   clearance ≥ μ_ab ≥ margin at the points and ≥ μ_ab − D_ab/2 ≥ margin/2 in between.
2. only the segments next to a point that failed level 1 are sub-sampled on the
   followed curve, with ``n = ceil(max δ / margin)`` sub-steps (adjacent samples ≤ margin
   of relative motion apart) and tested at ``margin``: again clearance ≥ margin/2 in between.

Pairs that no joint of the trajectory moves relative to each other (δ = 0 on every
segment) are tested once, at the first point, and left out of the three levels.

A passing report therefore guarantees clearance ≥ ``margin`` at every point and
≥ ``margin / 2`` everywhere along the interpolated motion. In free space level 0
certifies most of a trajectory with a test per span, not per point (``checked``
counts the configurations tested: the panda's 600-point gesture takes about 170).

Collision tests run on pinocchio's broad-phase manager pool over the whole batch
of configurations on all cores (``computeCollisionsInParallel``; tests of a few
pairs on its plain geometry pool); only configurations found colliding are re-run
pair by pair to name the geometries.
"""

from __future__ import annotations

import hashlib
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import coal
import numpy as np
import pinocchio as pin

from . import tall
from .codec import as_array, pack
from .errors import BadRequest

DEFAULT_MARGIN = 0.01       # [m]
MARGIN_STEP = 0.0005        # level-1 margins are rounded up to this [m]
MAX_VERTICES = 10_000       # vertices of one mesh obstacle
MIN_THICKNESS = 1e-4        # [m] RMS thickness of a mesh obstacle's vertices across their flattest direction
MAX_EXTENT = 1000.0         # [m] obstacle sizes and positions (coal's bounding volumes overflow far beyond)
V_TOL = (0.1, 0.05)         # supplied velocity may differ from the recomputed one by 10 % of the limit + 0.05 rad/s
A_TOL = (0.25, 0.5)         # supplied acceleration: 25 % of the limit + 0.5 rad/s²
MAX_CONFIGS = 2_000_000     # configurations one check may test
MAX_REPORTED = 200          # collisions / violations listed in one report (counts are exact)
TUBE_LEVELS = (0.00125, 0.0025, 0.005, 0.01, 0.02, 0.04, 0.08, 0.16)   # [m] clearance levels of the executed tube
MAX_TUBE = 200_000          # samples of one executed-motion tube
OBSTACLE_PREFIX = "obstacle:"  # obstacles' geometry names in the gate's model (reports show the bare name)
MAX_BUILT = 4096            # distinct obstacles' geometries kept built, per robot
MAX_BUILT_BYTES = 4_000_000  # and their descriptions' bytes (vertices), per robot
PROBE_PAIRS = 200          # level 0 probes pair by pair before its first test up to this many pairs (after, beyond)
PARALLEL_MIN = 32           # configurations from which a batch is tested on the pool's threads
FEW_PAIRS = 8              # tests of at most this many active pairs skip the broad phase
PLAIN_PAIRS = 64           # ... and of at most this many at inflated margins (level 0), where it culls little
SPAN_REACH = 0.15          # [m] widest relative motion a span's centre test is tried for
SPAN_FINEST = 0.002        # [m] the narrowest (spans shorter than SPAN_MIN segments end a class's descent first)
SPAN_MIN = 2               # spans shorter than this (segments) are left to level 1
MAX_DIAGNOSED = 20          # colliding configurations re-run pair by pair to name the geometries


# ---- obstacles ----

OBSTACLE_FIELDS = ("name", "shape", "size", "pose", "frame", "vertices", "robot")
SHAPES = {"box": 3, "sphere": 1, "cylinder": 2, "halfspace": 0, "mesh": 0}


def convex_hull(V: np.ndarray, field: str = "vertices"):
    """The convex hull of points ``V`` (n, 3) as a coal.Convex. scipy's Qhull builds it (it raises on
    degenerate input where coal's own hull code crashed the process on a nearly flat mesh); coal gets the
    hull's vertices and triangles only."""
    from scipy.spatial import ConvexHull, QhullError
    try:
        hull = ConvexHull(V)
    except (QhullError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise BadRequest(f"{field}: no convex hull ({first[:120]})") from None
    used = hull.vertices
    index = np.full(len(V), -1)
    index[used] = np.arange(len(used))
    pts = coal.StdVec_Vec3s()
    for v in V[used]:
        pts.append(np.asarray(v, dtype=float))
    tris = coal.StdVec_Triangle()
    for a, b, c in index[hull.simplices]:
        tris.append(coal.Triangle(int(a), int(b), int(c)))
    return coal.Convex(pts, tris)


def obstacle_geometry(ob: dict, i: int, robot=None, field: str | None = None):
    """A wire obstacle → (name, coal geometry, SE3 placement in the base frame); raises BadRequest naming the field.

    ``frame`` (optional) names a frame of ``robot`` fixed to its base that the pose is relative to;
    absent or ``"world"``: the robot's base frame. ``mesh`` obstacles give ``vertices`` [[x, y, z], ...]
    and are tested as their convex hull."""
    field = field or f"obstacles[{i}]"
    if not isinstance(ob, dict):
        raise BadRequest(f"{field}: expected an obstacle {{name, shape, size, pose}}")
    from .schemas import unknown_field
    for key in ob:
        if key not in OBSTACLE_FIELDS:
            raise unknown_field(str(key), OBSTACLE_FIELDS, f"{field}.")
    if isinstance(ob.get("pose"), dict):
        for key in ob["pose"]:
            if key not in ("position", "orientation"):
                raise unknown_field(str(key), ("position", "orientation"), f"{field}.pose.")
    shape = ob.get("shape")
    if shape not in SHAPES:
        raise BadRequest(f"{field}.shape: {shape!r} is not one of {sorted(SHAPES)}")
    size = as_array(ob["size"] if ob.get("size") is not None else [], f"{field}.size", ndim=1).tolist()
    if len(size) != SHAPES[shape]:
        raise BadRequest(f"{field}.size: a {shape} takes {SHAPES[shape]} value(s), got {len(size)}")
    if any(not 0 < x <= MAX_EXTENT for x in size):
        raise BadRequest(f"{field}.size: sizes must be positive and at most {MAX_EXTENT:g} m")
    if shape == "box":
        geom = coal.Box(*size)
    elif shape == "sphere":
        geom = coal.Sphere(size[0])
    elif shape == "cylinder":
        geom = coal.Cylinder(size[0], size[1])
    elif shape == "mesh":
        V = as_array(ob.get("vertices"), f"{field}.vertices", ndim=2, cols=3)
        if V.size and np.abs(V).max() > MAX_EXTENT:
            raise BadRequest(f"{field}.vertices: a vertex is more than {MAX_EXTENT:g} m from the origin")
        if not 4 <= len(V) <= MAX_VERTICES:
            raise BadRequest(f"{field}.vertices: a mesh takes 4 to {MAX_VERTICES} vertices, got {len(V)}")
        sv = np.linalg.svd(V - V.mean(axis=0), compute_uv=False)
        if sv.size < 3 or sv[2] < MIN_THICKNESS * math.sqrt(len(V)) or sv[2] < 1e-6 * sv[0]:
            # nearly coplanar (e.g. one vertex 1e-8 m off a plane) crashed the hull code: refused here
            raise BadRequest(f"{field}.vertices: the vertices are flat (coplanar to within "
                             f"{(sv[2] / math.sqrt(len(V)) if sv.size > 2 else 0.0):.2g} m); a mesh obstacle needs a "
                             f"volume at least {MIN_THICKNESS * 1000:g} mm thick and not 10⁶ times thinner than wide")
        geom = convex_hull(V, f"{field}.vertices")
    else:
        geom = coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0)   # solid below local z = 0
    pose = ob.get("pose") or {}
    if not isinstance(pose, dict):
        raise BadRequest(f"{field}.pose: expected {{position, orientation}}")
    p = as_array(pose.get("position", [0, 0, 0]), f"{field}.pose.position", ndim=1, cols=3)
    if np.abs(p).max() > MAX_EXTENT:
        raise BadRequest(f"{field}.pose.position: more than {MAX_EXTENT:g} m from the origin")
    q = as_array(pose.get("orientation", [0, 0, 0, 1]), f"{field}.pose.orientation", ndim=1, cols=4)
    with np.errstate(over="ignore"):          # 1e308 components: an inf norm, refused below (no warning)
        nq = np.linalg.norm(q)
    if abs(nq - 1) > 1e-3:
        raise BadRequest(f"{field}.pose.orientation: norm {nq:.6g}; expected a unit quaternion [x, y, z, w]")
    M = pin.SE3(pin.Quaternion(q[3], q[0], q[1], q[2]).normalized().matrix(), p)
    frame = ob.get("frame")
    if frame not in (None, "world") and robot is not None:
        M = base_frame_placement(robot, frame, f"{field}.frame") * M
    return str(ob.get("name") or f"obstacle_{i}"), geom, M


def base_frame_placement(robot, frame, field: str):
    """The placement of a frame fixed to the robot's base (obstacles are given relative to it)."""
    m = robot.model
    if not isinstance(frame, str) or not m.existFrame(frame):
        raise BadRequest(f"{field}: robot {robot.name!r} has no frame {frame!r}")
    f = m.frames[m.getFrameId(frame)]
    if f.parentJoint != 0:
        raise BadRequest(f"{field}: frame {frame!r} moves with joint {m.names[f.parentJoint]!r}; scene obstacles "
                         "are static: give a frame fixed to the base, or 'world'")
    return f.placement


def hermite(X0, V0, X1, V1, dt, s):
    """Points of the cubic Hermite segments at s ∈ [0, 1]; all arguments broadcast."""
    s2, s3 = s * s, s * s * s
    return ((2 * s3 - 3 * s2 + 1) * X0 + (s3 - 2 * s2 + s) * dt * V0 + (-2 * s3 + 3 * s2) * X1
            + (s3 - s2) * dt * V1)


def curve_samples(t, X, V, segs, counts, first: int):
    """Points on the followed curve: ``counts[i]`` of segment ``segs[i]`` at s = k / (counts[i] + first) — ``first = 1``:
    strictly inside the segment (k = 1 … n), ``first = 0``: from its start (k = 0 … n−1).
    Returns (positions (N, k), segment of each (N,), s of each (N,))."""
    counts = np.asarray(counts, dtype=np.int64)
    seg_of = np.repeat(segs, counts)
    k = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts) + first
    lam = k / np.repeat(counts + first, counts)
    if V is None:
        return X[seg_of] + lam[:, None] * (X[seg_of + 1] - X[seg_of]), seg_of, lam
    dt = (t[seg_of + 1] - t[seg_of])[:, None]
    return hermite(X[seg_of], V[seg_of], X[seg_of + 1], V[seg_of + 1], dt, lam[:, None]), seg_of, lam


def time_gradient(f: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``np.gradient(f, t, axis=0)`` for f (T, k), T ≥ 3 — its non-uniform second-order formula inside and the
    one-sided differences at the ends — without its generality's cost (65 → 38 µs for 601 × 7)."""
    dx = np.diff(t)
    dx1, dx2 = dx[:-1, None], dx[1:, None]
    span = dx1 + dx2
    out = np.empty(f.shape)
    np.multiply(f[:-2], -dx2 / (dx1 * span), out=out[1:-1])
    out[1:-1] += f[1:-1] * ((dx2 - dx1) / (dx1 * dx2))
    out[1:-1] += f[2:] * (dx1 / (dx2 * span))
    out[0] = (f[1] - f[0]) / dx[0]
    out[-1] = (f[-1] - f[-2]) / dx[-1]
    return out


def followed_motion(t: np.ndarray, X: np.ndarray, V: np.ndarray | None):
    """What the robot follows between points (module docstring, "The interpolation contract").

    Returns S (T-1, k): a bound on |dq/ds| per segment and joint; velocity and acceleration
    samples as (values (N, k), index (N,), time (N,)) for the limit checks; and the positions
    the motion reaches *between* points (hermite: the extrema of each cubic, where its velocity
    is zero inside the segment; linear: none, a segment stays between its two points).

    The robot is at rest after the last point (the follower holds it there): the last sample
    of the accelerations is the stop from the final velocity within one more step of the
    last segment's length, so a plan that ends at full speed fails its acceleration limit."""
    T = X.shape[0]
    k = X.shape[1]
    none = (np.zeros((0, k)), np.zeros(0, int), np.zeros(0))
    if T < 2:
        z = np.zeros((0, k))
        return z, none, none, none
    dt = (t[1:] - t[:-1])[:, None]
    d = X[1:] - X[:-1]
    idx = np.arange(T)
    if V is None:
        vel = np.empty_like(X)
        vel[0] = 0.0
        np.divide(d, dt, out=vel[1:])                     # the chord of the segment arriving at each point
        acc = np.empty((T + 1, k))
        acc[0] = 0.0
        np.subtract(vel[1:], vel[:-1], out=acc[1:T])      # the robot starts at rest
        acc[1:T] /= dt
        acc[T] = -vel[-1] / dt[-1]                        # ... and stops after the last point
        acc_idx = np.concatenate([idx, [T - 1]])
        acc_t = np.concatenate([t, [t[-1]]])
        return np.abs(d), (vel, idx, t), (acc, acc_idx, acc_t), none
    c, v0, v1 = d / dt, V[:-1], V[1:]
    alpha = 3.0 * (v0 + v1) - 6.0 * c                  # v(s) = alpha s² + beta s + v0
    beta = 6.0 * c - 4.0 * v0 - 2.0 * v1
    with np.errstate(divide="ignore", invalid="ignore"):
        s_star = beta / (-2.0 * alpha)                 # ±inf or NaN where alpha = 0: never inside
        inside = (s_star > 0) & (s_star < 1)
        v_star = np.where(inside, (alpha * s_star + beta) * s_star + v0, 0.0)
    abs0, abs1, abs_star = np.abs(v0), np.abs(v1), np.abs(v_star)
    ends = np.maximum(abs0, abs1)
    vmax = np.maximum(ends, abs_star)
    a0, a1 = beta / dt, (2 * alpha + beta) / dt
    amax = np.where(np.abs(a0) >= np.abs(a1), a0, a1)
    vsigned = np.where(abs_star >= ends, v_star, np.where(abs0 >= abs1, v0, v1))
    seg = idx[:-1]
    # the position extrema inside each segment: the roots of v(s) in (0, 1). One exists only where v changes
    # sign, or where its extremum inside reaches zero from v0's or v1's side: the roots are solved on those
    # segments' rows alone (most segments of a smooth plan have none)
    maybe = (v0 * v1 < 0) | (inside & ((v_star * v0 <= 0) | (v_star * v1 <= 0)))
    rows_c = np.flatnonzero(tall.rows(np.any, maybe))
    pos, pidx, ptime = [], [], []
    if rows_c.size:
        al, be, w0 = alpha[rows_c], beta[rows_c], v0[rows_c]
        with np.errstate(divide="ignore", invalid="ignore"):
            disc = be * be - 4 * al * w0
            sq = np.sqrt(np.maximum(disc, 0.0))
            quad = al != 0
            r1 = np.where(quad, (-be - sq) / (2 * al), np.where(be != 0, -w0 / be, -1.0))
            r2 = np.where(quad, (-be + sq) / (2 * al), -1.0)
            r1 = np.where(quad & (disc < 0), -1.0, r1)
            r2 = np.where(quad & (disc < 0), -1.0, r2)
        for r in (r1, r2):
            ok = np.isfinite(r) & (r > 0) & (r < 1)
            sel = np.nonzero(ok.any(axis=1))[0]
            if sel.size == 0:
                continue
            rows = rows_c[sel]
            rs = np.where(ok[sel], r[sel], 0.0)               # s = 0: the segment's first point, already checked
            P = hermite(X[rows], V[rows], X[rows + 1], V[rows + 1], dt[rows], rs)
            pos.append(P)
            pidx.append(rows)
            ptime.append(t[rows] + rs.max(axis=1) * dt[rows, 0])
    between = (np.vstack(pos), np.concatenate(pidx), np.concatenate(ptime)) if pos else none
    acc = np.vstack([amax, -V[-1:] / dt[-1]])               # the stop after the last point
    return (vmax * dt, (vsigned, seg, t[:-1]),
            (acc, np.concatenate([seg, [T - 1]]), np.concatenate([t[:-1], [t[-1]]])), between)


@dataclass
class Setup:
    geom: object          # pin.GeometryModel with obstacles
    gdata: object         # pin.GeometryData (pair-by-pair diagnosis)
    pool: object          # broad-phase manager pool
    groups: np.ndarray    # (n_joints, n_groups) relative-motion lever arms
    pair_group: np.ndarray  # group index of each collision pair
    names: list
    margins: np.ndarray | None = None  # per-pair security margins the next _collide uses (set in a pool then)
    active: np.ndarray | None = None   # pairs the next _collide tests (activated in a pool then)
    static_gdata: object = None        # pin.GeometryData with only the static pairs active (at the margin)
    static_mask: np.ndarray | None = None
    pair_flat: np.ndarray | None = None          # (pairs,) each collision pair's index in a flat geometry map
    margins_key: bytes | None = None             # the bytes of ``margins`` (compared with a pool's)
    active_key: bytes | None = None              # the bytes of ``active``
    n_active: int = 0                            # pairs ``active``
    wide: bool = False                           # some margin of ``margins`` is over twice the gate's
    probe_gdata: object = None                    # pin.GeometryData for level 0's pair-by-pair probe
    plain_pool: object = None                     # pin.GeometryPool: tests of a few pairs (no broad phase)
    applied: dict = field(default_factory=dict)   # id(pool) -> [margins, activations set, its datas]
    listed: list = field(default_factory=list)   # every obstacle checked, in order (those out of reach: no pairs)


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


class Gate:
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
            applied = s.applied[id(pool)] = [None, None, list(pool.getGeometryDatas())]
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
        # a short batch on one thread: a parallel region costs more than it saves below a few dozen configurations
        threads = self.threads if Q.shape[1] >= PARALLEL_MIN else 1
        res = pin.computeCollisionsInParallel(threads, pool, Q, True, False)
        return np.flatnonzero(res)      # indices (a new array) while `res` is alive

    # ---- the check ----
    def check(self, names: list[str], t: np.ndarray, X: np.ndarray, velocities=None, accelerations=None,
              obstacles: list | None = None, start_velocity: np.ndarray | None = None) -> dict:
        """Check a trajectory: names (k joints), t (T,) [s], X (T, k) positions; returns a CheckReport.

        ``velocities`` (T, k), when given, are what the robot is sent: the motion between points
        is then the cubic Hermite curve (module docstring). The robot leaves the first point with
        the velocity it really has, ``start_velocity`` (k,) (default: at rest), whatever the
        plan's first velocity says: that is the curve of the first segment the follower takes
        and the one checked. ``accelerations`` are only compared with the recomputed ones.
        Checks of one robot take turns (its pinocchio data and collision pools are shared)."""
        with self._lock:
            return self._check(names, t, X, velocities, accelerations, obstacles, start_velocity)

    def _check(self, names, t, X, velocities, accelerations, obstacles, start_velocity=None) -> dict:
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
        violations, n_viol = self.limits(joints, names, t, X, vel, acc, between)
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
        n_robot = len(r.geom.geometryObjects)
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

    def tube(self, names: list[str], t: np.ndarray, X: np.ndarray, velocities=None, obstacles: list | None = None,
             extras=TUBE_LEVELS, moving_start: bool = False, spans: bool = True) -> dict:
        """How far the measured robot may be from a trajectory that passed :meth:`check` and still keep
        ``margin / 2`` from everything: the executed-motion guarantee.

        The followed curve is sampled densely (adjacent samples at most margin/4 of relative motion
        apart for every pair) and each sample is tested at a uniform margin of margin/2 + e, from the
        largest e of (0, *extras) down; at the largest, spans of samples are certified by one test inside
        each (the check's level 0, the straight-line motion between neighbours bounding their relative
        motion), so free space costs a test per span, not per sample. ``extra[i]`` is the largest e sample
        i passed (0 for every sample of a certified path: its clearance is ≥ margin/2). A configuration q is certified by sample i when,
        for every group g of collision pairs, Σ_j L_jg |q_j − x_ij| ≤ extra[i] (for pairs the
        trajectory never moves, ``static_allow``: their distance at the first point − margin/2): each
        pair then moves relative to itself by at most that much, so its clearance stays ≥ margin/2.
        A robot exactly on the curve is within margin/8 of a sample. ``moving_start``: the trajectory is the
        rest of a running one (a retarget's remainder), so the robot leaves its first point at that point's
        velocity, not at rest. ``spans=False`` tests every sample on its own from the widest level down (a few
        batched calls when the levels are few: a short stretch, e.g. the first of a retarget's remainder).
        Returns ``{t (N,), X (N, k), groups (k, G), extra (N,), static (G,), static_allow (G,), allow (N, G),
        half_margin}``, ``allow[i, g]`` what group g may move from sample i (``static_allow[g]`` for a static
        group, else ``extra[i]``)."""
        with self._lock:
            r = self.robot
            X = r.unwrap(names, np.asarray(X, dtype=float))
            t = np.asarray(t, dtype=float)
            V = None if velocities is None else np.asarray(velocities, dtype=float)
            S = followed_motion(t, X, V)[0]
            s = self.setup(list(obstacles or []))
            m = self.margin
            cols = self._joint_arrays(r.columns(names))[0]
            groups = s.groups[cols]
            if X.shape[0] < 2:
                td, Xd = t.copy(), X.copy()
                static = np.ones(groups.shape[1], dtype=bool)
            else:
                bound = S @ groups
                static = bound.max(axis=0) == 0
                step = m / 4
                n_sub = np.maximum(np.ceil(bound.max(axis=1) / step), 1)
                if n_sub.sum() > MAX_TUBE:
                    n_sub = np.maximum(np.ceil(n_sub * MAX_TUBE / n_sub.sum()), 1)
                if V is not None and not moving_start:  # the robot leaves the first point at rest (as check())
                    V = V.copy()
                    V[0] = 0.0
                Xd, seg, lam = curve_samples(t, X, V, np.arange(len(n_sub)), n_sub, first=0)
                td = np.concatenate([t[seg] + lam * (t[seg + 1] - t[seg]), t[-1:]])
                Xd = np.vstack([Xd, X[-1:]])
            Q = r.to_q_columns(names, Xd)
            # pairs the trajectory never moves: their own distance, once (what the deviation may use of it)
            static_allow = np.full(groups.shape[1], np.inf)
            pairs = np.nonzero(static[s.pair_group])[0]
            if pairs.size:
                pin.updateGeometryPlacements(r.model, r.data, s.geom, s.gdata, Q[:, 0])
                for k in pairs.tolist():
                    dist = pin.computeDistance(s.geom, s.gdata, k).min_distance
                    g = s.pair_group[k]
                    static_allow[g] = min(static_allow[g], max(dist - 0.5 * m, 0.0))
            N = Xd.shape[0]
            extra = np.zeros(N)
            pending = np.ones(N, dtype=bool)
            Sd = np.abs(np.diff(Xd, axis=0))  # the straight-line motion between neighbours bounds theirs
            # from the widest level down, span by span (the check's level 0 on the samples): a span that passes
            # at margin/2 + e + R certifies all its samples at e with one test, so free space costs a test per
            # span at the widest level; the samples no span certified are then tested one by one, from the
            # widest level down, and the others climb on their own (below)
            for e in sorted(extras, reverse=True):
                if not spans or not pending.any() or N <= SPAN_MIN:
                    break
                between = pending[:-1] | pending[1:]   # spans may take in certified samples: they keep theirs
                left, _ = self._spans(s, Q, Sd, groups, 0.5 * m + e, ~static, between)
                closed = between.copy()
                closed[left] = False
                cert = np.zeros(N, dtype=bool)
                cert[:-1] |= closed
                cert[1:] |= closed
                cert &= pending
                extra[cert] = e
                pending &= ~cert
            self._set_active(s, ~static[s.pair_group])
            # a span's R takes a little of its samples' clearance: each sample a span certified climbs on its
            # own, one level up at a time until one fails — so every sample ends at the widest level it
            # passes alone (what testing each sample at every level gave), at one or two tests per sample
            climbing = ~pending
            for e in sorted(extras):
                cand = np.nonzero(climbing & (extra < e))[0]
                if cand.size == 0:
                    continue
                ok = self._free_at(s, Q, cand, 0.5 * m + e)
                extra[cand[ok]] = e
                climbing[cand[~ok]] = False
            rest = np.nonzero(pending)[0]
            for e in sorted(extras, reverse=True):
                if rest.size == 0:
                    break
                ok = self._free_at(s, Q, rest, 0.5 * m + e)
                extra[rest[ok]] = e
                rest = rest[~ok]
            static_allow = np.where(static, static_allow, 0.0)
            return {"t": td, "X": Xd, "groups": groups, "extra": extra, "static": static, "static_allow": static_allow,
                    "allow": np.where(static[None, :], static_allow[None, :], extra[:, None]), "half_margin": 0.5 * m}

    def _spans(self, s: Setup, Q: np.ndarray, S: np.ndarray, G: np.ndarray, m: float,
               moving: np.ndarray, open_: np.ndarray | None = None) -> tuple[np.ndarray, int]:
        """Level 0 (module docstring): certify spans of segments by one test inside each.

        A span [a, b] of segments is tested at a point c inside it with each pair's margin inflated to m + R,
        R the pair group's largest relative motion from c to anywhere on the followed curve in the span (the
        cumulative segment bounds from c back to a and on to b; the largest over the spans tested together,
        rounded up to MARGIN_STEP). A pass certifies clearance ≥ m on the whole curve of the span. Spans are
        cut where the cumulative motion W (the largest group's, summed over segments) crosses a multiple of
        2ρ, for ρ = SPAN_REACH, SPAN_REACH/2, … down to SPAN_FINEST: each ρ halves the last one's uncertified
        spans (the cuts nest), so a test costs one configuration per span still open. Spans of fewer than
        SPAN_MIN segments are left to level 1.

        Groups that are close all along (a wrist next to its forearm) would fail every span for everyone: the
        first level's middle span is probed pair by pair (before its first test when there are few pairs,
        else after a first level that mostly failed); the slow groups colliding there are split off and
        certified on their own spans (cut by their own, smaller motion) with only their pairs active, and the
        others start at the level their motion fits the gap they had. ``moving`` are the groups to certify, ``open_`` (T-1,) the segments to (default: all). Returns
        the segments no span certified (level 1 tests them with every pair) and the number of configurations
        tested."""
        T = Q.shape[1]
        start = np.ones(T - 1, dtype=bool) if open_ is None else open_.copy()
        if T <= SPAN_MIN or not moving.any():
            return np.nonzero(start)[0], 0
        CS = np.vstack([np.zeros((1, S.shape[1])), np.cumsum(S, axis=0)])  # cumulative joint motion (T, k)
        still = np.zeros(T - 1, dtype=bool)
        jobs = [(moving, start, SPAN_REACH)]
        tested, probe = 0, True
        while jobs:
            cls, open_, rho = jobs.pop()
            open_, n, split = self._span_pass(s, Q, CS, G, m, cls, open_, rho, probe)
            tested += n
            if split is not None:
                probe = False
                jobs.append(split)
            still |= open_
        return np.nonzero(still)[0], tested

    def _span_pass(self, s: Setup, Q, CS, G, m: float, cls: np.ndarray, open_: np.ndarray, rho: float,
                   probe: bool):
        """The coarse-to-fine span tests of :meth:`_spans` for the groups ``cls`` (a mask) on the segments ``open_``,
        from span reach ``rho`` down. With ``probe``, the first level's middle span is first tested pair by
        pair: the groups failing there are split off. Returns the segments left open, the configurations
        tested and, when groups were split off, (those groups, the segments open when they were, the reach
        to start them at: where R, about 2ρ, fits in the clearance they had there)."""
        T = Q.shape[1]
        split, tested, W_of = None, 0, None
        while rho >= SPAN_FINEST * (1 - 1e-9) and open_.any():
            if W_of is not cls:           # per class: its motion, cumulative, and its pairs
                Gc = G[:, cls]
                W = CS @ Gc.max(axis=1)   # bounds the motion of every group of the class: cuts spans
                CG = CS @ Gc              # each group's cumulative motion (T, groups of the class)
                W_of, n_cls, act = cls, int(cls.sum()), cls[s.pair_group]
                self._set_active(s, act)
            level = np.floor(W * (0.5 / rho))
            cuts = (level[1:] != level[:-1]).nonzero()[0] + 1          # the first point past each multiple
            lo = np.concatenate(([0], cuts))
            hi = np.concatenate((cuts, [T - 1]))
            keep = (hi - lo >= SPAN_MIN) & open_[np.minimum(lo, T - 2)]
            lo, hi = lo[keep], hi[keep]
            if lo.size == 0:
                rho *= 0.5
                continue
            c = np.minimum(np.maximum(np.searchsorted(W, 0.5 * (W[lo] + W[hi])), lo + 1), hi - 1)
            Cc = CG[c]
            R = np.maximum(Cc - CG[lo], CG[hi] - Cc).max(axis=0)   # (groups of the class,)
            mu = np.zeros(G.shape[1])
            mu[cls] = np.ceil((m + R) / MARGIN_STEP) * MARGIN_STEP
            self._set_margins(s, mu[s.pair_group])
            # the probe (module docstring): before the first test when it is cheap (few pairs), else only
            # after a first level that mostly failed
            done = False
            if probe and n_cls > 1 and int(act.sum()) > PROBE_PAIRS:
                passed = self._certify(s, Q, lo, hi, c, open_)
                tested += lo.size
                done, probe = True, 2 * passed < lo.size
            if probe and n_cls > 1:
                probe = False
                gap = self._group_gaps(s, Q[:, c[lo.size // 2]])
                tested += 1
                # slow groups that fail anyway are close all along: they would drag the fast ones down to
                # spans of their own scale (the fast ones that fail are resolved by the same halvings)
                slow = mu - m < 0.5 * float((mu[cls] - m).max())
                close = cls & np.isfinite(gap) & slow
                if close.any() and (cls & ~close).any():
                    # their reach: what fits the gap with room for the margins' rounding up (without it, a
                    # ±1 cm change of the panda gesture tipped one in six checks over: a level failing 56 of 90)
                    reach = 0.5 * (float(gap[close].min()) - m - 0.5 * MARGIN_STEP)
                    split = (close, open_.copy(), max(reach, SPAN_FINEST))
                    cls = cls & ~close
                # the others that fail here start at the level where their motion fits the gap they had (R
                # shrinks about in proportion to ρ): the levels above it would fail wholesale
                hit = cls & np.isfinite(gap)
                if hit.any():
                    fits = float(np.min(np.maximum(gap[hit] - m, 0.0) / np.maximum(mu[hit] - m, 1e-12)))
                    rho = max(rho * min(fits, 1.0), SPAN_FINEST)
                if close.any() or hit.any():
                    continue                  # this level again (or a finer one), as decided
            probe = False
            if not done:
                self._certify(s, Q, lo, hi, c, open_)
                tested += lo.size
            rho *= 0.5
        return open_, tested, split

    def _certify(self, s: Setup, Q, lo, hi, c, open_) -> int:
        """Test the spans [lo, hi] at their points c under the pool's margins; close (in ``open_``, in place)
        the segments of those that pass. Returns how many passed."""
        bad = self._collide(s, np.ascontiguousarray(Q[:, c]))
        if bad.size == lo.size:
            return 0
        ok = np.ones(lo.size, dtype=bool)
        ok[bad] = False
        edge = np.zeros(Q.shape[1], dtype=np.int64)
        edge[lo[ok]] += 1                     # spans do not overlap: each index once per array
        edge[hi[ok]] -= 1
        open_ &= np.cumsum(edge[:-1]) == 0
        return int(ok.sum())

    def _group_gaps(self, s: Setup, q: np.ndarray) -> np.ndarray:
        """Each group's smallest distance at q among its pairs found colliding under the pool's current margins
        and activations (inf for the groups with none), pair by pair on a geometry data of the gate's own."""
        if s.probe_gdata is None:
            s.probe_gdata = pin.GeometryData(s.geom)
        gd = s.probe_gdata
        gd.setSecurityMargins(s.geom, self._table(s, s.margins), True, True)
        gd.setActiveCollisionPairs(s.geom, self._table(s, s.active), True)
        r = self.robot
        pin.computeCollisions(r.model, r.data, s.geom, gd, q, False)
        res = gd.collisionResults
        gap = np.full(s.groups.shape[1], np.inf)
        for k in np.nonzero(s.active)[0].tolist():
            if res[k].isCollision():
                g = s.pair_group[k]
                gap[g] = min(gap[g], pin.computeDistance(s.geom, gd, k).min_distance)
        return gap

    def _free_at(self, s: Setup, Q: np.ndarray, idx: np.ndarray, margin: float) -> np.ndarray:
        """Whether each configuration ``Q[:, idx]`` is free at a uniform ``margin`` (the pool's active pairs)."""
        self._set_margins(s, np.full(len(s.pair_group), margin))
        ok = np.ones(idx.size, dtype=bool)
        ok[self._collide(s, Q[:, idx])] = False
        return ok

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

    def _joint_arrays(self, joints) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Of ``joints``: the robot's joint indices (the rows of its lever arms) and the (lower, upper, velocity,
        acceleration) limits as arrays, worked out once per joint list."""
        key = tuple(j.name for j in joints)
        hit = self._per_joints.get(key)
        if hit is None:
            if len(self._per_joints) >= 64:
                self._per_joints.clear()
            hit = self._per_joints[key] = ([self.robot.joints.index(j) for j in joints],) + tuple(
                np.array([getattr(j, a) for j in joints], dtype=float)
                for a in ("lower", "upper", "velocity", "acceleration"))
        return hit

    def limits(self, joints, names, t, X, vel, acc, between=None):
        """Every position/velocity/acceleration limit violation of the followed motion (at most MAX_REPORTED listed).

        ``vel``, ``acc`` and ``between`` (the positions reached between points) are (values, index, time)
        from :func:`followed_motion`; a position limit crossed between points is reported with
        ``between: true`` at the index of the segment's first point."""
        eps = 1e-9
        out, count = [], 0
        _, lo, hi, vmax, amax = self._joint_arrays(joints)
        idx = np.arange(len(t))
        pos_bad = lambda v: (v < lo - eps) | (v > hi + eps)  # noqa: E731
        pos_limit = lambda v, c: lo[c] if v < lo[c] else hi[c]  # noqa: E731
        checks = [("position", (X, idx, t), pos_bad, pos_limit),
                  ("velocity", vel, lambda v: np.abs(v) > vmax * (1 + 1e-6) + eps, lambda v, c: vmax[c])]
        if np.isfinite(amax).any():
            checks.append(("acceleration", acc, lambda v: np.abs(v) > amax * (1 + 1e-6) + eps, lambda v, c: amax[c]))
        if between is not None and len(between[0]):
            checks.append(("between", between, pos_bad, pos_limit))
        for kind, (values, index, times), bad, limit in checks:
            mask = bad(values)
            if not mask.any():
                continue
            count += int(mask.sum())
            for i, c in np.argwhere(mask)[: max(0, MAX_REPORTED - len(out))]:
                v = float(values[i, c])
                item = {"index": int(index[i]), "time": float(times[i]), "joint": names[c], "kind": kind,
                        "value": v, "limit": float(limit(v, c))}
                if kind == "between":
                    item.update(kind="position", between=True)
                out.append(item)
        return out, count

    def mismatches(self, joints, names, t, X, V, A):
        """Supplied velocities / accelerations that disagree with the motion the positions and times describe.

        Velocities are judged against physics, not against a finite difference: over a segment of
        length Δt the mean velocity is its chord, and a motion within the acceleration limit a
        differs from its mean by at most a·Δt/2 anywhere on it. So a supplied velocity consistent
        with the positions lies within a·Δt/2 of the chords on both sides of its point (plus the
        tolerance) — an exact velocity always does, however coarse the time step. For a joint
        without an acceleration limit the recomputed ``np.gradient`` is the reference."""
        out, count = [], 0
        if len(t) < 2 or (V is None and A is None):
            return out, count
        V_ref = time_gradient(X, t) if len(t) > 2 else np.tile((X[1] - X[0]) / (t[1] - t[0]), (2, 1))
        _, _, _, vlim, alim = self._joint_arrays(joints)
        pairs = []
        if V is not None:
            pairs.append(("velocity_mismatch", V, self._consistent_velocity(t, X, V, V_ref, alim), vlim, V_TOL))
        if A is not None:
            base = V if V is not None else V_ref
            A_ref = time_gradient(base, t) if len(t) > 2 else np.zeros_like(X)
            pairs.append(("acceleration_mismatch", A, A_ref, alim, A_TOL))
        for kind, given, ref, lim, (rel, absolute) in pairs:
            scale = np.where(np.isfinite(lim), lim, tall.columns(np.max, np.abs(ref)))
            tol = rel * scale + absolute
            err = np.abs(given - ref)
            mask = err > tol
            if kind == "acceleration_mismatch" and len(t) > 2:
                # at the two ends a one-sided difference cannot tell a jump (a DMP starts with one) from a lie,
                # and supplied accelerations never steer the robot: the interior points are compared
                mask[0] = mask[-1] = False
            count += int(mask.sum())
            for i, c in np.argwhere(mask)[: max(0, MAX_REPORTED - len(out))]:
                out.append({"index": int(i), "time": float(t[i]), "joint": names[c], "kind": kind,
                            "value": float(err[i, c]), "limit": float(tol[c]),
                            "supplied": float(given[i, c]), "expected": float(ref[i, c])})
        return out, count

    @staticmethod
    def _consistent_velocity(t, X, V, V_ref, alim):
        """The velocity nearest the supplied one that a motion within the acceleration limits through these
        positions can have at each point (``V_ref`` for joints without a limit)."""
        dt = np.diff(t)[:, None]
        chord = (X[1:] - X[:-1]) / dt
        a = np.where(np.isfinite(alim), alim, 0.0)[None, :]
        lo = np.full(X.shape, -np.inf)
        hi = np.full(X.shape, np.inf)
        lo[1:], hi[1:] = chord - a * dt / 2, chord + a * dt / 2               # the segment arriving
        lo[:-1] = np.maximum(lo[:-1], chord - a * dt / 2)                      # the segment leaving
        hi[:-1] = np.minimum(hi[:-1], chord + a * dt / 2)
        nearest = np.where(lo <= hi, np.clip(V, lo, hi), 0.5 * (lo + hi))
        return np.where(np.isfinite(alim)[None, :], nearest, V_ref)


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
      not start: e.g. gripper fingers that close on each other);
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
    for _ in range(samples):
        q = pin.normalize(m, lo + rng.random(m.nq) * (hi - lo))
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
            why = "default"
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
