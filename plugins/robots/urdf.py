"""Robots from URDF (+ optional SRDF): a :class:`daemon.robot.Robot` built by pinocchio's URDF parser.

The SRDF gives the disabled self-collision pairs, the default configuration
(a ``group_state``) and the end effector. Collision meshes become their convex
hulls by default (conservative, and ~50× faster to test with a security margin).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import re
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from daemon.errors import BadRequest
from daemon.robot import Robot


def erd_share() -> Path:
    """The folder that contains the ``example-robot-data`` package (its ``package://`` root)."""
    return Path(importlib.metadata.distribution("example-robot-data").locate_file("cmeel.prefix/share"))


_MODELS: dict = {}     # (URDF bytes, package dirs, convex) -> (model, geometry, visual): parsed once per process
_MAX_MODELS = 16


def _models(urdf: Path, dirs: list[str], convex: bool):
    """pinocchio's models of a URDF (collision meshes replaced by their convex hulls when ``convex``), parsed
    and hulled once per process (daemons started one after another in one process — a test suite, a fleet —
    took 0.8 s each for the panda): each robot gets copies of the models; the hulls, never changed after
    they are built, are shared."""
    key = (hashlib.sha256(urdf.read_bytes()).hexdigest(), tuple(dirs), bool(convex))
    hit = _MODELS.get(key)
    if hit is None:
        model, geom, visual = pin.buildModelsFromUrdf(str(urdf), package_dirs=dirs, mimic=True)
        for g in geom.geometryObjects:
            if convex and isinstance(g.geometry, coal.BVHModelBase):
                g.geometry.buildConvexHull(True, "Qt")
                g.geometry = g.geometry.convex
        while len(_MODELS) >= _MAX_MODELS:
            _MODELS.pop(next(iter(_MODELS)))
        hit = _MODELS[key] = (model, geom, visual)
    model, geom, visual = hit
    return model.copy(), geom.copy(), visual.copy()


class UrdfRobot(Robot):
    """A robot from a URDF file (+ SRDF).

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
        urdf = Path(urdf)
        self.srdf = Path(srdf) if srdf else None
        dirs = [str(p) for p in package_dirs] or [str(erd_share())]
        if not urdf.exists():
            raise BadRequest(f"robot {name!r}: URDF {urdf} does not exist")
        model, geom, self.visual = _models(urdf, dirs, convex)
        geom.addAllCollisionPairs()
        has_srdf = self.srdf is not None and self.srdf.exists()
        q_default = pin.neutral(model)
        srdf_text = self.srdf.read_text() if has_srdf else ""
        if has_srdf:
            pin.removeCollisionPairs(model, geom, str(self.srdf))
            if default_state and default_state in re.findall(r'group_state name="([^"]+)"', srdf_text):
                pin.loadReferenceConfigurations(model, str(self.srdf), False)
                q_default = model.referenceConfigurations[default_state].copy()
        if end_effector is None and has_srdf:
            ee = re.findall(r'end_effector name="[^"]+" parent_link="([^"]+)"', srdf_text)
            end_effector = ee[0] if ee else None
        self.convex = convex
        super().__init__(name, model, geom, q_default=q_default, end_effector=end_effector,
                         acceleration_limits=acceleration_limits, default_acceleration=default_acceleration,
                         description=description, urdf=urdf, package_dirs=dirs, has_srdf=has_srdf)
        if default:
            self.q_default = self.to_q(list(default), np.array([list(default.values())], dtype=float))[0]
        self.groups = {g: [j for j in names if j in self.joint_names]
                       for g, names in srdf_groups(srdf_text).items()} if has_srdf else {}

    def mesh_geometry(self):
        """The collision model with the URDF's meshes as they are (not their hulls): used once, to tell a
        self-collision of the hulls from one of the meshes (``daemon.safety.verify_disabled_pairs``)."""
        if not self.convex:
            return self.geom
        _, geom = pin.buildModelsFromUrdf(str(self.urdf), package_dirs=self.package_dirs, mimic=True,
                                          geometry_types=pin.GeometryType.COLLISION)
        return geom

    def srdf_reasons(self) -> dict:
        """{frozenset((link_a, link_b)): reason} of the SRDF's disabled pairs ({} without an SRDF)."""
        if not self.has_srdf:
            return {}
        found = re.findall(r'<disable_collisions\s+link1="([^"]+)"\s+link2="([^"]+)"(?:\s+reason="([^"]*)")?',
                           self.srdf.read_text())
        return {frozenset((a, b)): r or "unspecified" for a, b, r in found}

    def shipped_verdict(self, key: str):
        """The self-collision verdict shipped for this model under the daemon's cache ``key`` (None: none)."""
        from .pair_verdicts import shipped
        return shipped(key)

    def fingerprint(self) -> str:
        h = hashlib.sha256(self.urdf.read_bytes())
        if self.has_srdf:
            h.update(self.srdf.read_bytes())
        h.update(b"convex" if self.convex else b"mesh")
        return h.hexdigest()[:16]


def srdf_groups(text: str) -> dict[str, list[str]]:
    """An SRDF's planning groups as joint names, nested groups expanded (``arm_and_hand`` = arm + hand)."""
    import xml.etree.ElementTree as ET
    try:
        root = ET.fromstring(text)
    except ET.ParseError:
        return {}
    raw = {g.get("name"): g for g in root.findall("group") if g.get("name")}
    out: dict[str, list[str]] = {}

    def expand(name: str, seen: frozenset) -> list[str]:
        if name in out:
            return out[name]
        joints: list[str] = []
        for child in raw[name]:
            if child.tag == "joint" and child.get("name"):
                joints.append(child.get("name"))
            elif child.tag == "group" and child.get("name") in raw and child.get("name") not in seen:
                joints += expand(child.get("name"), seen | {name})
        out[name] = list(dict.fromkeys(joints))
        return out[name]
    for g in raw:
        expand(g, frozenset())
    return {g: j for g, j in out.items() if j}
