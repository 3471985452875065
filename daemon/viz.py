"""The viewer: the only module that imports rerun. Everything the daemon sees and does,
in one recording of its own (not rerun's global one).

Destinations (config ``[rerun] mode = ...``): ``save`` (default: ``<data_dir>/motiond.rrd``),
``serve`` (gRPC server, ``port``), ``connect`` (``url = "rerun+http://127.0.0.1:9876/proxy"``),
``off``. Logging runs on a worker thread, so it never blocks a service.

Entity tree::

    robots/<robot>/...           the URDF (static; .dae visuals replaced by the link's collision mesh)
    robots/<robot>/joints/<j>    joint transforms that animate it: on demo_time (each demo), plan_time
                                 (each plan: the robot replays the latest plan) and wall_time (executions)
    demos/<id>/joints/<joint>    joint curves on the ``demo_time`` timeline
    demos/<id>/ee_path           end-effector path (line strip) when the robot is known
    plans/<id>/joints/<joint>    joint curves on the ``plan_time`` timeline
    plans/<id>/ee_path
    checks/<id>/collisions       points where the gate found collisions, with labels
    checks/<id>/verdict          text: ok / the first failure
    executions/<id>/index        index reached, on wall-clock time
    models/<id>/...              a model's insides on ``model_time`` (learner-defined: phase, forcing term vs
                                 target, basis activations; eigenforces and spectrum; ProMP mean ± std)
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import rerun as rr

log = logging.getLogger("motiond.viz")


class Viewer:
    def __init__(self, cfg, robots):
        self.robots = robots
        opts = dict(cfg.rerun or {})
        self.mode = opts.get("mode", "save")
        self.path = None
        self.viz_dir = Path(cfg.data_dir) / "viz"
        self._trees: dict = {}
        self.rec = None
        self._logged_robots: set = set()
        if self.mode == "off":
            return
        self.rec = rr.RecordingStream("motiond", recording_id=f"motiond-{cfg.name}")
        if self.mode == "save":
            self.path = cfg.data_dir / "motiond.rrd"
            self.rec.save(str(self.path))
        elif self.mode == "serve":
            self.url = self.rec.serve_grpc(grpc_port=int(opts.get("port", 9876)))
        elif self.mode == "connect":
            self.rec.connect_grpc(opts.get("url", "rerun+http://127.0.0.1:9876/proxy"))
        else:
            raise ValueError(f"rerun.mode: {self.mode!r} is not one of save, serve, connect, off")
        self._q: queue.Queue = queue.Queue(maxsize=10_000)
        self._thread = threading.Thread(target=self._work, name="motiond-viz", daemon=True)
        self._thread.start()

    # ---- plumbing ----
    def _work(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            try:
                job()
            except Exception:  # noqa: BLE001 - a viewer problem never reaches a client
                log.exception("rerun logging failed")

    def _submit(self, fn, *args) -> None:
        if self.rec is None:
            return
        try:
            self._q.put_nowait(lambda: fn(*args))
        except queue.Full:
            log.warning("rerun queue full: dropping a log call")

    def close(self) -> None:
        if self.rec is None:
            return
        self._q.put(None)
        self._thread.join(timeout=10)
        self.rec.flush()
        self.rec.disconnect()

    def flush(self, timeout: float = 10.0) -> None:
        """Wait until everything submitted so far is logged (tests, the demo)."""
        if self.rec is None:
            return
        done = threading.Event()
        self._q.put(done.set)
        done.wait(timeout)
        self.rec.flush()

    # ---- what is logged ----
    def _robot(self, name: str):
        try:
            robot = self.robots.get(name)
        except Exception:  # noqa: BLE001 - abstract DoFs or an unknown robot
            return None
        if name not in self._logged_robots:
            self._logged_robots.add(name)
            from plugins.robots.urdf import erd_share
            os.environ.setdefault("ROS_PACKAGE_PATH", str(erd_share()))
            try:
                # the copy is named after the configured robot: its entities are robots/<name>/..., and
                # its frames are prefixed with <name>/ so two robots of one model do not share frames
                path = displayable_urdf(Path(robot.urdf), self.viz_dir / f"{name}.urdf", name=name)
                tree = rr.urdf.UrdfTree.from_file_path(str(path), entity_path_prefix="robots",
                                                       frame_prefix=f"{name}/")
                tree.log_urdf_to_recording(self.rec)
                self._trees[name] = tree
                self._animate(name, "plan_time", np.zeros(1), [], np.zeros((1, 0)))   # the default pose
            except Exception:  # noqa: BLE001
                log.exception("could not log the URDF of %s", name)
        return robot

    def _animate(self, name: str, timeline: str, t, names, X) -> None:
        """Joint transforms of robot ``name`` along a trajectory; joints not in ``names`` hold their default."""
        tree = self._trees.get(name)
        if tree is None:
            return
        robot = self.robots.get(name)
        t = np.asarray(t, dtype=float)
        X = np.asarray(X, dtype=float)
        col = {n: j for j, n in enumerate(names)}
        for joint in tree.joints():
            if joint.joint_type == "fixed" or joint.name not in robot.by_name:
                continue
            if joint.name in col:
                values = X[:, col[joint.name]]
            else:
                values = np.full(len(t), robot.default_values([joint.name])[0])
            self.rec.send_columns(f"robots/{name}/joints/{joint.name}",
                                  indexes=[rr.TimeColumn(timeline, duration=t)],
                                  columns=joint.compute_transform_columns(values.tolist(), clamp=False))

    def _curves(self, prefix: str, timeline: str, t, names, X) -> None:
        t = np.asarray(t, dtype=float)
        for j, n in enumerate(names):
            self.rec.send_columns(f"{prefix}/joints/{n}", indexes=[rr.TimeColumn(timeline, duration=t)],
                                  columns=rr.Scalars.columns(scalars=np.asarray(X)[:, j]))

    def _ee_path(self, prefix: str, robot_name, names, X) -> None:
        robot = self._robot(robot_name) if robot_name else None
        if robot is None:
            return
        P, _ = robot.fk(robot.to_q(names, np.asarray(X)))
        self.rec.log(f"{prefix}/ee_path", rr.LineStrips3D([P]), static=True)

    def demo(self, demo_id: str, wire: dict) -> None:
        def job():
            prefix = f"demos/{demo_id}"
            self._curves(prefix, "demo_time", wire["t"], wire["joint_names"], wire["positions"])
            raw = (wire.get("meta") or {}).get("raw")
            if raw is not None:
                self._curves(f"{prefix}/raw", "demo_time", np.asarray(raw["t"]) - raw["t"][0],
                             wire["joint_names"], raw["positions"])
            if wire.get("space", "joint") == "joint" and wire.get("robot"):
                self._ee_path(prefix, wire["robot"], wire["joint_names"], wire["positions"])
                self._animate(wire["robot"], "demo_time", wire["t"], wire["joint_names"], wire["positions"])
            elif wire.get("space") == "pose":
                self.rec.log(f"{prefix}/pose_path", rr.LineStrips3D([np.asarray(wire["positions"])]), static=True)
        self._submit(job)

    def plan(self, plan_id: str, plan: dict) -> None:
        def job():
            prefix = f"plans/{plan_id}"
            self._curves(prefix, "plan_time", plan["t"], plan["joint_names"], plan["positions"])
            if plan.get("robot"):
                self._ee_path(prefix, plan["robot"], plan["joint_names"], plan["positions"])
                self._animate(plan["robot"], "plan_time", plan["t"], plan["joint_names"], plan["positions"])
            if plan.get("poses") is not None:
                self.rec.log(f"{prefix}/pose_path", rr.LineStrips3D([np.asarray(plan["poses"]["positions"])]),
                             static=True)
            if plan.get("std") is not None:
                std = np.asarray(plan["std"])
                X = np.asarray(plan["positions"])
                self._curves(f"{prefix}/upper", "plan_time", plan["t"], plan["joint_names"], X + std)
                self._curves(f"{prefix}/lower", "plan_time", plan["t"], plan["joint_names"], X - std)
            report = plan.get("check")
            if report is not None:
                self._check(f"checks/{plan_id}", plan, report)
        self._submit(job)

    def _check(self, prefix: str, plan: dict, report: dict) -> None:
        verdict = "ok" if report["ok"] else f"UNSAFE: {report['first_failure']}"
        self.rec.log(f"{prefix}/verdict", rr.TextLog(verdict), static=True)
        robot = self._robot(plan["robot"])
        if report["collisions"] and robot is not None:
            idx = [c["index"] for c in report["collisions"]]
            P, _ = robot.fk(robot.to_q(plan["joint_names"], np.asarray(plan["positions"])[idx]))
            labels = [f"{c['a']} × {c['b']} at {c['time']:.2f} s" for c in report["collisions"]]
            self.rec.log(f"{prefix}/collisions", rr.Points3D(P, labels=labels, radii=0.02,
                                                            colors=[255, 0, 0]), static=True)
        by_joint: dict = {}
        for v in report["limit_violations"]:
            by_joint.setdefault(v["joint"], []).append(v)
        cols = {n: j for j, n in enumerate(plan["joint_names"])}
        X = np.asarray(plan["positions"])
        for joint, vs in by_joint.items():
            # the violating samples as points on the joint's curve (plans/<id>/joints/<joint> is the curve)
            idx = np.array([v["index"] for v in vs])
            times = np.asarray(plan["t"], dtype=float)[idx]
            self.rec.log(f"{prefix}/limits/{joint}", rr.SeriesPoints(colors=[255, 0, 0], markers="cross",
                                                                     names=f"{joint} limit"), static=True)
            self.rec.send_columns(f"{prefix}/limits/{joint}", indexes=[rr.TimeColumn("plan_time", duration=times)],
                                  columns=rr.Scalars.columns(scalars=X[idx, cols[joint]] if joint in cols
                                                             else np.array([v["value"] for v in vs])))
            for v in vs[:20]:
                self.rec.set_time("plan_time", duration=v["time"])
                self.rec.log(f"{prefix}/limits/{joint}/why",
                             rr.TextLog(f"{v['kind']} {v['value']:.3f} beyond {v['limit']:.3f}", level="WARN"))
        if report.get("first_failure"):
            ff = report["first_failure"]
            self.rec.set_time("plan_time", duration=ff["time"])
            self.rec.log(f"{prefix}/first_failure", rr.TextLog(f"{ff['kind']} at index {ff['index']}", level="ERROR"))

    def model(self, model_id: str, model, demo) -> None:
        """A model's insides (``model.insides(demo)``: plain arrays the learner chooses) under models/<id>/."""
        if not hasattr(model, "insides"):
            return

        def job():
            inside = model.insides(demo)
            prefix = f"models/{model_id}"
            t = np.asarray(inside.get("t", []), dtype=float)
            for path, values in inside.get("series", {}).items():
                self.rec.send_columns(f"{prefix}/{path}", indexes=[rr.TimeColumn("model_time", duration=t)],
                                      columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))
            for path, values in inside.get("bars", {}).items():
                self.rec.log(f"{prefix}/{path}", rr.BarChart(np.asarray(values, dtype=float)), static=True)
            for path, text in inside.get("text", {}).items():
                self.rec.log(f"{prefix}/{path}", rr.TextDocument(text), static=True)
        self._submit(job)

    def execution(self, progress: dict) -> None:
        def job():
            self.rec.set_time("wall_time", timestamp=progress["time"])
            self.rec.log(f"executions/{progress['execution']}/index", rr.Scalars(float(progress["index"])))
            self.rec.log(f"executions/{progress['execution']}/state", rr.TextLog(progress["state"]))
        self._submit(job)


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
