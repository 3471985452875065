"""The viewer: the only module that imports rerun. Everything the daemon sees and does,
in one recording of its own (not rerun's global one).

Destinations (config ``[rerun] mode = ...``): ``save`` (default: ``<data_dir>/motiond.rrd``),
``serve`` (gRPC server, ``port``), ``connect`` (``url = "rerun+http://127.0.0.1:9876/proxy"``),
``off``. Logging runs on a worker thread, so it never blocks a service.

Entity tree::

    robots/<robot>/...           the URDF (static), animated by executions
    demos/<id>/joints/<joint>    joint curves on the ``demo_time`` timeline
    demos/<id>/ee_path           end-effector path (line strip) when the robot is known
    plans/<id>/joints/<joint>    joint curves on the ``plan_time`` timeline
    plans/<id>/ee_path
    checks/<id>/collisions       points where the gate found collisions, with labels
    checks/<id>/verdict          text: ok / the first failure
    executions/<id>/index        index reached, on wall-clock time
"""

from __future__ import annotations

import logging
import os
import queue
import threading

import numpy as np
import rerun as rr

log = logging.getLogger("motiond.viz")


class Viewer:
    def __init__(self, cfg, robots):
        self.robots = robots
        opts = dict(cfg.rerun or {})
        self.mode = opts.get("mode", "save")
        self.path = None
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
                self.rec.log_file_from_path(str(robot.urdf), entity_path_prefix=f"robots/{name}", static=True)
            except Exception:  # noqa: BLE001
                log.exception("could not log the URDF of %s", name)
        return robot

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
        self._submit(job)

    def plan(self, plan_id: str, plan: dict) -> None:
        def job():
            prefix = f"plans/{plan_id}"
            self._curves(prefix, "plan_time", plan["t"], plan["joint_names"], plan["positions"])
            if plan.get("robot"):
                self._ee_path(prefix, plan["robot"], plan["joint_names"], plan["positions"])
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
        for v in report["limit_violations"][:50]:
            self.rec.set_time("plan_time", duration=v["time"])
            self.rec.log(f"{prefix}/limits/{v['joint']}", rr.TextLog(f"{v['kind']} {v['value']:.3f} > {v['limit']:.3f}"))

    def execution(self, progress: dict) -> None:
        def job():
            self.rec.set_time("wall_time", timestamp=progress["time"])
            self.rec.log(f"executions/{progress['execution']}/index", rr.Scalars(float(progress["index"])))
            self.rec.log(f"executions/{progress['execution']}/state", rr.TextLog(progress["state"]))
        self._submit(job)
