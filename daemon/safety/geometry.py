"""Obstacles as coal geometry: the wire's shapes (box, sphere, cylinder, halfspace, convex mesh) validated
and placed in the robot's base frame."""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin

from ..codec import as_array
from ..errors import BadRequest

MAX_VERTICES = 10_000       # vertices of one mesh obstacle
MIN_THICKNESS = 1e-4        # [m] RMS thickness of a mesh obstacle's vertices across their flattest direction
MAX_EXTENT = 1000.0         # [m] obstacle sizes and positions (coal's bounding volumes overflow far beyond)
OBSTACLE_PREFIX = "obstacle:"  # obstacles' geometry names in the gate's model (reports show the bare name)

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
    from ..schemas import unknown_field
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

