"""The logging process's preparer: plain data for each event (FK for end-effector paths, joint columns for the
robot's animation, a check's findings, a model's insides), and URDFs the viewer can show."""

from __future__ import annotations

import logging
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

log = logging.getLogger("motiond.viz")



class Preparer:
    """Child side: turns daemon events into logging frames (FK for paths, joint columns, insides)."""

    def __init__(self, robots, host, viz_dir: Path, loader=None):
        self._robots, self._host, self.viz_dir = robots, host, viz_dir
        self._loader = loader             # () -> (robots, host): the plugins load on the first frame needing them
        self._robots_sent: set = set()
        self.retargets: dict = {}         # goal switches drawn per execution

    def _load(self) -> None:
        if self._loader is not None:
            loader, self._loader = self._loader, None
            self._robots, self._host = loader()

    @property
    def robots(self):
        self._load()
        return self._robots

    @property
    def host(self):
        self._load()
        return self._host

    def _robot(self, name: str | None):
        """The robot (or None for abstract DoFs); its URDF frame goes out the first time."""
        if not name:
            return None, []
        try:
            robot = self.robots.get(name)
        except Exception:  # noqa: BLE001 - abstract DoFs or an unknown robot
            return None, []
        frames = []
        if name not in self._robots_sent:
            self._robots_sent.add(name)
            dirs = [d for d in getattr(robot, "package_dirs", []) if d]
            if dirs:                          # rerun resolves package:// through ROS_PACKAGE_PATH (this process)
                known = [p for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p]
                os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join(known + [d for d in dirs if d not in known])
            try:
                # the copy is named after the configured robot: its entities are robots/<name>/..., and
                # its frames are prefixed with <name>/ so two robots of one model do not share frames
                path = displayable_urdf(Path(robot.urdf), self.viz_dir / f"{name}.urdf", name=name)
                frames.append(["robot", {"name": name, "urdf": str(path)}])
                frames.append(self._animate(robot, "plan_time", np.zeros(1), [], np.zeros((1, 0))))
            except Exception:  # noqa: BLE001
                log.exception("could not prepare the URDF of %s", name)
        return robot, frames

    @staticmethod
    def _animate(robot, timeline: str, t, names, X) -> list:
        """Joint values of every joint of ``robot`` along a trajectory (the others at their default)."""
        X = np.asarray(X, dtype=float)
        col = {n: j for j, n in enumerate(names)}
        values = {}
        for joint in robot.joint_names:
            values[joint] = X[:, col[joint]] if joint in col else np.full(len(t), robot.default_values([joint])[0])
        return ["animate", {"robot": robot.name, "timeline": timeline, "t": np.asarray(t, float), "joints": values}]

    @staticmethod
    def _curves(prefix: str, timeline: str, t, names, X) -> list:
        return ["curves", {"prefix": prefix, "timeline": timeline, "t": np.asarray(t, float), "names": list(names),
                           "X": np.asarray(X, float)}]

    @staticmethod
    def _ee_path(prefix: str, robot, names, X) -> list:
        P, _ = robot.fk(robot.to_q(names, np.asarray(X)))
        return ["strip", {"path": f"{prefix}/ee_path", "points": P}]

    def demo(self, m: dict) -> list:
        demo_id, wire = m["id"], m["wire"]
        prefix = f"demos/{demo_id}"
        out = [self._curves(prefix, "demo_time", wire["t"], wire["joint_names"], wire["positions"])]
        raw = (wire.get("meta") or {}).get("raw")
        if raw is not None:
            out.append(self._curves(f"{prefix}/raw", "demo_time", np.asarray(raw["t"]) - raw["t"][0],
                                    wire["joint_names"], raw["positions"]))
        if wire.get("space", "joint") == "joint":
            robot, frames = self._robot(wire.get("robot"))
            out += frames
            if robot is not None:
                out.append(self._ee_path(prefix, robot, wire["joint_names"], wire["positions"]))
                out.append(self._animate(robot, "demo_time", wire["t"], wire["joint_names"], wire["positions"]))
        else:
            out.append(["strip", {"path": f"{prefix}/pose_path", "points": np.asarray(wire["positions"])}])
        return out

    def plan(self, m: dict) -> list:
        plan_id, plan = m["id"], m["plan"]
        prefix = f"plans/{plan_id}"
        out = [self._curves(prefix, "plan_time", plan["t"], plan["joint_names"], plan["positions"])]
        robot, frames = self._robot(plan.get("robot"))
        out += frames
        if robot is not None:
            out.append(self._ee_path(prefix, robot, plan["joint_names"], plan["positions"]))
            out.append(self._animate(robot, "plan_time", plan["t"], plan["joint_names"], plan["positions"]))
        if plan.get("poses") is not None:
            out.append(["strip", {"path": f"{prefix}/pose_path", "points": np.asarray(plan["poses"]["positions"])}])
        if plan.get("std") is not None:
            std, X = np.asarray(plan["std"]), np.asarray(plan["positions"])
            out.append(self._curves(f"{prefix}/upper", "plan_time", plan["t"], plan["joint_names"], X + std))
            out.append(self._curves(f"{prefix}/lower", "plan_time", plan["t"], plan["joint_names"], X - std))
        if plan.get("check") is not None:
            out += self._check(f"checks/{plan_id}", plan, plan["check"], robot)
            # what this check alone was checked against (the scene is drawn under scene/): beside its verdict
            out += self._obstacles(f"checks/{plan_id}/obstacles", plan.get("robot"), plan.get("obstacles") or [],
                                   [255, 170, 60, 160])
        return out

    @staticmethod
    def _check(prefix: str, plan: dict, report: dict, robot) -> list:
        out = [["text", {"path": f"{prefix}/verdict", "text": "ok" if report["ok"] else
                         f"UNSAFE: {report.get('first_failure')}"}]]
        if report["collisions"] and (robot is not None or all("point" in c for c in report["collisions"])):
            if all("point" in c for c in report["collisions"]):
                P = np.array([c["point"] for c in report["collisions"]], dtype=float)    # contact points
            else:
                idx = [c["index"] for c in report["collisions"]]
                P, _ = robot.fk(robot.to_q(plan["joint_names"], np.asarray(plan["positions"])[idx]))
            labels = [f"{c['a']} × {c['b']} at {c['time']:.2f} s" for c in report["collisions"]]
            out.append(["points", {"path": f"{prefix}/collisions", "points": P, "labels": labels}])
        if report["collisions"] and robot is not None and hasattr(robot, "geometry_poses"):
            # the colliding geometries at the first colliding configuration, drawn in red where they were
            first = report["collisions"][0]["index"]
            names = sorted({c[k] for c in report["collisions"] if c["index"] == first for k in ("a", "b")})
            q = robot.to_q(plan["joint_names"], np.asarray(plan["positions"])[first][None, :])[0]
            for g in robot.geometry_poses(q, names):
                if g["mesh"] and Path(g["mesh"]).suffix.lower() in (".stl", ".obj", ".glb", ".gltf"):
                    out.append(["mesh", {"path": f"{prefix}/links/{g['name']}", **g}])
                elif g.get("shape"):
                    out.append(["shape", {"path": f"{prefix}/links/{g['name']}", "color": [255, 40, 40, 200], **g}])
        by_joint: dict = {}
        for v in report["limit_violations"]:
            by_joint.setdefault(v["joint"], []).append(v)
        cols = {n: j for j, n in enumerate(plan["joint_names"])}
        X, t = np.asarray(plan["positions"]), np.asarray(plan["t"], dtype=float)
        for joint, vs in by_joint.items():
            # the violating samples as points on the joint's curve (plans/<id>/joints/<joint> is the curve)
            idx = np.array([v["index"] for v in vs])
            values = X[idx, cols[joint]] if joint in cols else np.array([v["value"] for v in vs], float)
            out.append(["limits", {"path": f"{prefix}/limits/{joint}", "name": f"{joint} limit", "t": t[idx],
                                   "values": values,
                                   "why": [f"{v['kind']} {v['value']:.3f} beyond {v['limit']:.3f}" for v in vs[:20]]}])
        if report.get("first_failure"):
            ff = report["first_failure"]
            out.append(["text", {"path": f"{prefix}/first_failure", "text": f"{ff['kind']} at index {ff['index']}",
                                 "timeline": "plan_time", "time": float(ff["time"]), "level": "ERROR"}])
        return out

    def model(self, m: dict) -> list:
        from ..learning import Demo
        cls = self.host.get("learners", m["learner"]) if self.host is not None else None
        if cls is None:
            return []
        model = cls().load(m["data"])
        demo = Demo.from_wire(m["demo"]) if m.get("demo") else None
        inside = model.insides(demo)
        return [["model", {"prefix": f"models/{m['id']}", "t": np.asarray(inside.get("t", []), float),
                           "series": {k: np.asarray(v, float) for k, v in inside.get("series", {}).items()},
                           "bars": {k: np.asarray(v, float) for k, v in inside.get("bars", {}).items()},
                           "text": dict(inside.get("text", {}))}]]

    def execution(self, m: dict) -> list:
        return [["execution", m]]

    def recognition(self, m: dict) -> list:
        return [["recognition", m]]

    def refine(self, m: dict) -> list:
        out = [["refine", {"session": m["session"], "returns": m["returns"]}]]
        if m.get("targets"):
            out.append(["points", {"path": f"refine/{m['session']}/targets",
                                   "points": np.array([p for _, p in m["targets"]], float),
                                   "labels": [label for label, _ in m["targets"]]}])
        return out

    def scene(self, m: dict) -> list:
        """Each obstacle under scene/<robot>/<name>, posed in the robot's base frame; old ones cleared."""
        out = [["clear", {"path": "scene"}]]
        for rname in m["robots"]:
            out += self._obstacles(f"scene/{rname}", rname, [ob for ob in m["obstacles"]
                                                             if ob.get("robot") in (None, rname)],
                                   [120, 160, 255, 160])
        return out

    def _obstacles(self, prefix: str, rname: str | None, obstacles: list, color: list) -> list:
        """Shapes of ``obstacles`` (wire form) under ``prefix/<name>``, in robot ``rname``'s base frame (an
        obstacle on one of its frames needs the robot; one that does not build here is not drawn)."""
        from ..safety import obstacle_geometry
        out, robot = [], None
        for i, ob in enumerate(obstacles):
            try:
                if ob.get("frame") not in (None, "world") and robot is None:
                    robot = self.robots.get(rname)
                _, geom, M = obstacle_geometry(ob, i, robot)
            except Exception:  # noqa: BLE001 - a robot that does not build here is not drawn
                continue
            shape = {"shape": ob["shape"], "size": [float(x) for x in (ob["size"] if ob.get("size") is not None else [])],
                     "rotation": np.asarray(M.rotation), "translation": np.asarray(M.translation)}
            if ob["shape"] == "mesh":
                shape["vertices"] = np.asarray(ob["vertices"], float)
            out.append(["shape", {"path": f"{prefix}/{ob.get('name') or f'obstacle_{i}'}", "color": color, **shape}])
        return out

    def executed(self, m: dict) -> list:
        robot, frames = self._robot(m["robot"])
        if robot is None:
            return frames
        return frames + [self._animate(robot, "wall_time", m["times"], m["names"], m["X"])]

    def retarget(self, m: dict) -> list:
        robot, frames = self._robot(m["robot"])
        if robot is None:
            return frames
        n = self.retargets[m["execution"]] = self.retargets.get(m["execution"], 0) + 1
        prefix = f"executions/{m['execution']}/retarget/{n}"
        return frames + [self._ee_path(f"{prefix}/old", robot, m["names"], m["old"]),
                         self._ee_path(f"{prefix}/new", robot, m["names"], m["new"])]


def make_preparer(opts: dict) -> Preparer:
    """The child's own plugin host and robots (FK only: no store, no self-collision matrix), loaded when a frame
    first needs them: a daemon stopped right after it started does not wait for the plugins to load here."""
    def load():
        from ..config import Config
        from ..plugins import PluginHost
        from ..robots import RobotManager
        host = PluginHost()
        try:
            host.load_entry_points()
        except Exception:  # noqa: BLE001 - without plugins the robots are not drawn; the rest is
            log.exception("viewer: plugins did not load")
        cfg = Config(data_dir=Path(opts["data_dir"]), robots=dict(opts.get("robots") or {}),
                     margin=opts.get("margin", 0.01))
        return RobotManager(host, cfg, None), host
    return Preparer(None, None, Path(opts["data_dir"]) / "viz", loader=load)


def displayable_urdf(urdf: Path, out: Path, name: str | None = None) -> Path:
    """A copy of ``urdf`` the viewer can show: ``.dae`` visuals replaced by the link's collision geometry.

    ``name`` renames the robot (the URDF's root name becomes the entity under ``robots/``).

    The viewer shows glTF/GLB, OBJ and STL but not COLLADA; the collision meshes are STL. Relative
    mesh paths are made absolute, so the copy can live elsewhere (``package://`` still resolves).
    """
    root = ET.parse(urdf).getroot()
    changed = name is not None and root.get("name") != name
    if name is not None:
        root.set("name", name)
    for link in root.iter("link"):
        collisions = link.findall("collision")
        for visual in link.findall("visual"):
            mesh = visual.find("geometry/mesh")
            if mesh is None or not mesh.get("filename", "").lower().endswith(".dae"):
                continue
            changed = True
            geometry = collisions[0].find("geometry") if collisions else None
            if geometry is None:
                link.remove(visual)
                continue
            visual.remove(visual.find("geometry"))
            visual.append(ET.fromstring(ET.tostring(geometry)))
            if collisions[0].find("origin") is not None:
                for o in visual.findall("origin"):
                    visual.remove(o)
                visual.insert(0, ET.fromstring(ET.tostring(collisions[0].find("origin"))))
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        if name and "://" not in name and not name.startswith("/"):
            mesh.set("filename", str((urdf.parent / name).resolve()))
            changed = True
    if not changed:
        return urdf
    out.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(root).write(out, encoding="utf-8", xml_declaration=True)
    return out

