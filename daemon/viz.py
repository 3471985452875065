"""The viewer: everything the daemon sees and does, in one rerun recording of its own.

The logging itself runs in a child process (``python -m daemon.viz``), the only place
rerun is imported. The daemon side prepares plain data on a thread of its own: FK for
end-effector paths, joint columns for the robot's animation, a model's insides. It then
writes length-prefixed msgpack frames to the child's stdin. rerun's Python-side arrow
conversion therefore never holds the daemon's GIL, so logging does not slow the
services. If the child dies, logging stops and the daemon goes on.

Destinations (config ``[rerun] mode = ...``): ``save`` (default: one file per run,
``<data_dir>/recordings/motiond-<start time>.rrd``, the newest linked as ``<data_dir>/motiond.rrd``;
``keep`` = 10 runs),
``serve`` (gRPC server, ``port``), ``connect`` (``url = "rerun+http://127.0.0.1:9876/proxy"``),
``off``.

Entity tree::

    robots/<robot>/...           the URDF (static; .dae visuals replaced by the link's collision mesh)
    robots/<robot>/joints/<j>    joint transforms that animate it: on demo_time (each demo), plan_time
                                 (each plan: the robot replays the latest plan), wall_time (what each
                                 execution sent, logged when it ends)
    demos/<id>/joints/<joint>    joint curves on the ``demo_time`` timeline (raw/... before smoothing)
    demos/<id>/ee_path           end-effector path (line strip) when the robot is known; pose_path for poses
    plans/<id>/joints/<joint>    joint curves on the ``plan_time`` timeline (upper/lower: ProMP ± std)
    plans/<id>/ee_path, pose_path
    checks/<id>/collisions       points where the gate found collisions, labelled with both geometries
    checks/<id>/verdict          text: ok / the first failure; first_failure on plan_time
    checks/<id>/limits/<joint>   violating samples as points on the joint curve, with the reason (why)
    checks/<id>/links/<geom>     the colliding robot geometries at the first colliding configuration, in red
                                 (meshes, and primitives: the panda's finger boxes)
    scene/<robot>/<obstacle>     the scene's and the config's obstacles where they are, per robot (static,
                                 re-logged on every scene change; removed obstacles are cleared)
    executions/<id>/index        index reached, on wall-clock time
    models/<id>/...              a model's insides on ``model_time`` (learner-defined: phase, forcing term vs
                                 target, basis activations; eigenforces and spectrum; ProMP mean ± std)
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from . import codec
from .errors import ConfigError

log = logging.getLogger("motiond.viz")
FRAME = struct.Struct(">I")
MAX_FRAME = 1 << 30


def new_recording(data_dir: Path, keep: int = 10) -> Path:
    """A recording of its own for this run: ``<data_dir>/recordings/motiond-<start time>.rrd``, with
    ``<data_dir>/motiond.rrd`` a link to the newest. A restart never truncates the run before it (the one
    a user most wants after a crash); only the oldest beyond ``keep`` (config ``[rerun] keep``) are removed."""
    import time
    folder = data_dir / "recordings"
    folder.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime())
    path = folder / f"motiond-{stamp}.rrd"
    k = 1
    while path.exists():
        k += 1
        path = folder / f"motiond-{stamp}-{k}.rrd"
    old = sorted(folder.glob("motiond-*.rrd"), key=lambda p: p.stat().st_mtime)
    for p in old[: max(0, len(old) - max(keep, 1) + 1)]:
        p.unlink(missing_ok=True)
    link = data_dir / "motiond.rrd"
    if link.is_symlink() or link.exists():
        if link.is_symlink():
            link.unlink()
        else:                                   # a recording from before per-run files: keep it with the others
            link.rename(folder / f"motiond-before-{stamp}.rrd")
    try:
        link.symlink_to(path.relative_to(data_dir))
    except OSError:                             # no symlinks here: the per-run file is still there
        pass
    return path


#: a plan is drawn with at most this many points (plus those its check names): a 600,000-point plan grew the
#: recording by 30 MB; the stored plan keeps every point
MAX_VIEW_POINTS = 4000
#: collisions and limit violations drawn per check
MAX_VIEW_FINDINGS = 200


def thin_plan(view: dict) -> dict:
    """``view`` with evenly spaced points, always keeping the last one and every point its check's drawn
    findings name (their ``index`` renumbered into the thinned plan)."""
    t = np.asarray(view["t"], dtype=float)
    check = view.get("check")
    if check is not None:
        check = {**check, "collisions": list(check.get("collisions") or [])[:MAX_VIEW_FINDINGS],
                 "limit_violations": list(check.get("limit_violations") or [])[:MAX_VIEW_FINDINGS]}
    if len(t) <= MAX_VIEW_POINTS:
        return {**view, "check": check} if check is not None else view
    stride = -(-len(t) // MAX_VIEW_POINTS)
    named = [f["index"] for k in ("collisions", "limit_violations") for f in (check or {}).get(k, [])
             if isinstance(f.get("index"), int) and 0 <= f["index"] < len(t)]
    keep = np.unique(np.r_[np.arange(0, len(t), stride), len(t) - 1, np.asarray(named, dtype=int)])
    out = {**view, "t": t[keep], "positions": np.asarray(view["positions"])[keep]}
    if view.get("std") is not None and np.ndim(view["std"]) == 2:
        out["std"] = np.asarray(view["std"])[keep]
    if view.get("poses") is not None:
        out["poses"] = {"positions": np.asarray(view["poses"]["positions"])[keep]}
    if check is not None:
        def renumber(f):
            return {**f, "index": int(np.searchsorted(keep, f["index"]))} if isinstance(f.get("index"), int) else f
        check["collisions"] = [renumber(f) for f in check["collisions"]]
        check["limit_violations"] = [renumber(f) for f in check["limit_violations"]]
        out["check"] = check
    return out


class Viewer:
    """Daemon side: turns demos, plans, checks, models and executions into logging frames."""

    def __init__(self, cfg, robots):
        self.robots = robots
        self.cfg_obstacles = list(cfg.obstacles or [])
        opts = dict(cfg.rerun or {})
        self.mode = opts.get("mode", "save")
        # the mode and the other keys were checked with the config (Config.validate)
        if self.mode == "serve" and not opts.get("allow_remote", False):
            # rerun's gRPC server has no bind address: it listens on every interface
            raise ConfigError("rerun.mode = 'serve': rerun's gRPC server listens on every interface (it has no "
                              "loopback option); set [rerun] allow_remote = true to accept that, or use mode = "
                              "'connect' to a viewer on this machine (rerun --serve-web, or rerun)")
        self.path = new_recording(Path(cfg.data_dir), int(opts.get("keep", 10))) if self.mode == "save" else None
        self._proc = None
        self._acks: dict[int, threading.Event] = {}
        self._ack_lock = threading.Lock()
        self._n = 0
        if self.mode == "off":
            return
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        self._proc = subprocess.Popen([sys.executable, "-m", "daemon.viz"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, env=env, close_fds=True)
        self._q: queue.Queue = queue.Queue(maxsize=10_000)
        self._thread = threading.Thread(target=self._work, name="motiond-viz", daemon=True)
        self._thread.start()
        self._reader = threading.Thread(target=self._read_acks, name="motiond-viz-acks", daemon=True)
        self._reader.start()
        self._send(["open", {"mode": self.mode, "path": str(self.path) if self.path else None,
                             "name": cfg.name, "port": int(opts.get("port", 9876)),
                             "url": opts.get("url", "rerun+http://127.0.0.1:9876/proxy"),
                             "data_dir": str(cfg.data_dir), "robots": cfg.robots, "margin": cfg.margin}])

    # ---- plumbing ----
    @property
    def on(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def _send(self, frame) -> None:
        data = codec.pack({"k": frame[0], "m": frame[1] if len(frame) > 1 else None})
        try:
            self._proc.stdin.write(FRAME.pack(len(data)) + data)
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            log.warning("the rerun logging process is gone; logging stops")

    def _read_acks(self) -> None:
        for line in self._proc.stdout:
            try:
                n = int(line)
            except ValueError:
                continue
            with self._ack_lock:
                ev = self._acks.pop(n, None)
                others = bool(self._acks)
            if others:                   # the child went back to idle after this flush: the others still wait
                self._hurry()
            if ev is not None:
                ev.set()

    def _work(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            try:
                for frame in job():
                    self._send(frame)
            except Exception:  # noqa: BLE001 - a viewer problem never reaches a client
                log.exception("rerun logging failed")

    def _submit(self, fn, *args) -> None:
        if not self.on:
            return
        try:
            self._q.put_nowait(lambda: fn(*args))
        except queue.Full:
            log.warning("rerun queue full: dropping a log call")

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until everything submitted so far is logged and written (tests, the demo); False on timeout."""
        if not self.on:
            return True
        with self._ack_lock:
            self._n += 1
            n, ev = self._n, threading.Event()
            self._acks[n] = ev
        self._hurry()
        self._q.put(lambda: [["flush", n]])
        return ev.wait(timeout)

    def _hurry(self) -> None:
        """Someone waits for the recording: the child's threads leave SCHED_IDLE (:func:`priority`) until it has
        acknowledged the flushes asked for (set from here: the child need not be scheduled to hear it)."""
        if self._proc is not None:
            normal_policy(self._proc.pid)

    def close(self) -> None:
        if self._proc is None:
            return
        if self.on:
            # what is queued is logged if the child keeps up; on a stop under load the backlog is dropped
            # after half a second (counted in the log) so the recording still closes cleanly and at once:
            # SIGUSR1 tells the child to read past the frames it has not logged yet, up to the close
            if not self.flush(timeout=0.5):
                try:
                    self._proc.send_signal(signal.SIGUSR1)
                except (OSError, ValueError):
                    pass
            dropped = 0
            while True:
                try:
                    self._q.get_nowait()
                    dropped += 1
                except queue.Empty:
                    break
            if dropped:
                log.warning("rerun: %d queued log call(s) dropped at stop", dropped)
            self._q.put(None)
            self._thread.join(timeout=10)
            self._hurry()                # the close and the file's footer at the normal policy
            self._send(["close"])
            try:
                self._proc.stdin.close()
            except OSError:
                pass
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
        self._proc = None

    # ---- events (forwarded as they are; the child prepares and logs them) ----
    def _event(self, kind: str, payload: dict) -> None:
        self._submit(lambda: [[kind, payload]])

    def demo(self, demo_id: str, wire: dict) -> None:
        self._event("demo", {"id": demo_id, "wire": wire})

    def plan(self, plan_id: str, plan: dict) -> None:
        keep = ("t", "joint_names", "positions", "robot", "check", "std")
        view = {k: plan[k] for k in keep if plan.get(k) is not None}
        if plan.get("poses") is not None:
            view["poses"] = {"positions": plan["poses"]["positions"]}
        self._event("plan", {"id": plan_id, "plan": thin_plan(view)})

    def model(self, model_id: str, model, demo) -> None:
        """A model's insides, computed in the child from the model's plain data."""
        if not hasattr(model, "insides"):
            return
        data = model.insides_data() if hasattr(model, "insides_data") else model.to_data()
        self._event("model", {"id": model_id, "learner": model.learner, "data": data,
                              "demo": demo.to_wire() if demo is not None else None})

    def scene(self, scene: dict, robots: list[str]) -> None:
        """The scene's obstacles (and the config's), per robot, drawn where they are."""
        cfg_obs = [dict(o, name=o.get("name") or f"obstacle_{i}") for i, o in enumerate(self.cfg_obstacles)]
        self._event("scene", {"version": scene["version"], "obstacles": cfg_obs + scene["obstacles"],
                              "robots": list(robots)})

    def executed(self, execution: str, robot: str, names: list, times, X) -> None:
        """The points an execution sent (wall-clock times): the robot replays them on wall_time."""
        self._event("executed", {"execution": execution, "robot": robot, "names": list(names),
                                 "times": np.asarray(times, float), "X": np.asarray(X, float)})

    def retarget(self, execution: str, robot: str, names: list, t_old, X_old, t_new, X_new, k: int) -> None:
        """A goal switch during an execution: the remainder it had and the one it has from the switch point
        (end-effector paths under executions/<id>/retarget/<n>/old and /new)."""
        self._event("retarget", {"execution": execution, "robot": robot, "names": list(names), "k": int(k),
                                 "old": np.asarray(X_old[k:], float), "new": np.asarray(X_new[k:], float)})

    def refine(self, session: str, returns, targets=None) -> None:
        """The return of every episode of a refinement, under refine/<session>/return, and the 3-D points its
        reward asked for (via points, goals) under refine/<session>/targets."""
        self._event("refine", {"session": session, "returns": np.asarray(returns, float),
                               "targets": [[str(label), [float(x) for x in p]] for label, p in (targets or [])]})

    def recognition(self, model_id: str, labels: list, result: dict, fraction: float) -> None:
        """A recognition: the distance to every label (in the library's label order) as a bar chart and the
        verdict as text, under recognitions/<model> on the ``recognition`` timeline (one step per call)."""
        dist = {s["label"]: s["distance"] for s in result["scores"]}
        goal = result.get("goal")
        self._event("recognition", {
            "model": model_id, "labels": [str(x) for x in labels], "label": result["label"],
            "distances": np.array([dist.get(x, np.nan) for x in labels], float), "method": result["method"],
            "fraction": float(fraction), "goal": None if goal is None else np.asarray(goal, float),
            "goal_std": None if goal is None else np.asarray(result["goal_std"], float)})

    def execution(self, progress: dict) -> None:
        self._event("execution", {"execution": progress["execution"], "time": float(progress["time"]),
                                  "index": float(progress["index"]), "state": progress["state"]})


# ---------------------------------------------------------------- the logging process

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
        from .learning import Demo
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
        from .safety import base_frame_placement, obstacle_geometry
        out = [["clear", {"path": "scene"}]]
        for rname in m["robots"]:
            robot = None
            for i, ob in enumerate(m["obstacles"]):
                if ob.get("robot") not in (None, rname):
                    continue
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
                out.append(["shape", {"path": f"scene/{rname}/{ob['name']}", "color": [120, 160, 255, 160], **shape}])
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



class Logger:
    """Child side: one RecordingStream; each frame kind is one method."""

    def __init__(self, opts: dict):
        import rerun as rr
        self.rr = rr
        self.rec = rr.RecordingStream("motiond", recording_id=f"motiond-{opts['name']}")
        if opts["mode"] == "save":
            self.rec.save(opts["path"])
        elif opts["mode"] == "serve":
            self.rec.serve_grpc(grpc_port=opts["port"])
        elif opts["mode"] == "connect":
            self.rec.connect_grpc(opts["url"])
        self.trees: dict = {}
        self.shapes: set = set()          # entity paths of logged shapes (what a clear clears)
        self.recognitions: dict = {}      # recognitions logged per model: the step on the recognition timeline

    def robot(self, m):
        tree = self.rr.urdf.UrdfTree.from_file_path(m["urdf"], entity_path_prefix="robots",
                                                    frame_prefix=f"{m['name']}/")
        (tree.log_to_recording if hasattr(tree, "log_to_recording") else tree.log_urdf_to_recording)(self.rec)
        self.trees[m["name"]] = tree

    def animate(self, m):
        rr, tree = self.rr, self.trees.get(m["robot"])
        if tree is None:
            return
        t = np.asarray(m["t"], float)
        index = (rr.TimeColumn(m["timeline"], timestamp=t) if m["timeline"] == "wall_time"
                 else rr.TimeColumn(m["timeline"], duration=t))
        for joint in tree.joints():
            values = m["joints"].get(joint.name)
            if joint.joint_type == "fixed" or values is None:
                continue
            self.rec.send_columns(f"robots/{m['robot']}/joints/{joint.name}", indexes=[index],
                                  columns=joint.compute_transform_columns(np.asarray(values, float).tolist(), clamp=False))

    def curves(self, m):
        rr = self.rr
        X = np.asarray(m["X"], float)
        for j, n in enumerate(m["names"]):
            self.rec.send_columns(f"{m['prefix']}/joints/{n}", indexes=[rr.TimeColumn(m["timeline"], duration=m["t"])],
                                  columns=rr.Scalars.columns(scalars=X[:, j]))

    def strip(self, m):
        self.rec.log(m["path"], self.rr.LineStrips3D([np.asarray(m["points"], float)]), static=True)

    def points(self, m):
        self.rec.log(m["path"], self.rr.Points3D(np.asarray(m["points"], float), labels=m["labels"], radii=0.02,
                                                 colors=[255, 0, 0]), static=True)

    def mesh(self, m):
        rr = self.rr
        self.rec.log(m["path"], rr.Transform3D(translation=m["translation"], mat3x3=m["rotation"],
                                               scale=m["scale"]), static=True)
        self.rec.log(m["path"], rr.Asset3D(path=m["mesh"], albedo_factor=[255, 40, 40, 200]), static=True)

    def shape(self, m):
        """A box, sphere, cylinder, halfspace (a 4 m square below local z = 0) or convex mesh, posed."""
        rr, kind, size = self.rr, m["shape"], m["size"]
        self.rec.log(m["path"], rr.Transform3D(translation=m["translation"], mat3x3=m["rotation"]), static=True)
        color = m.get("color", [255, 40, 40, 200])
        if kind == "box":
            arch = rr.Boxes3D(sizes=[size], colors=[color], fill_mode="solid")
        elif kind == "sphere":
            arch = rr.Ellipsoids3D(radii=[size[0]], colors=[color], fill_mode="solid")
        elif kind == "cylinder":
            arch = rr.Cylinders3D(radii=[size[0]], lengths=[size[1]], colors=[color], fill_mode="solid")
        elif kind == "halfspace":
            arch = rr.Boxes3D(sizes=[[4.0, 4.0, 0.002]], centers=[[0, 0, -0.001]], colors=[color], fill_mode="solid")
        else:
            from scipy.spatial import ConvexHull
            V = np.asarray(m["vertices"], float)
            arch = rr.Mesh3D(vertex_positions=V, triangle_indices=ConvexHull(V).simplices, albedo_factor=color)
        self.rec.log(m["path"], arch, static=True)
        self.shapes.add(m["path"])

    def clear(self, m):
        """Clear every shape logged under ``path`` — each entity flat (rerun deprecated recursive clears)."""
        prefix = m["path"].rstrip("/") + "/"
        for path in sorted(p for p in self.shapes if p == m["path"] or p.startswith(prefix)):
            self.rec.log(path, self.rr.Clear(recursive=False), static=True)
            self.shapes.discard(path)

    def text(self, m):
        rr = self.rr
        if m.get("timeline"):
            self.rec.set_time(m["timeline"], duration=m["time"])
            self.rec.log(m["path"], rr.TextLog(m["text"], level=m.get("level", "INFO")))
        else:
            self.rec.log(m["path"], rr.TextLog(m["text"]), static=True)

    def limits(self, m):
        rr = self.rr
        self.rec.log(m["path"], rr.SeriesPoints(colors=[255, 0, 0], markers="cross", names=m["name"]), static=True)
        self.rec.send_columns(m["path"], indexes=[rr.TimeColumn("plan_time", duration=m["t"])],
                              columns=rr.Scalars.columns(scalars=np.asarray(m["values"], float)))
        for time, why in zip(m["t"], m["why"]):
            self.rec.set_time("plan_time", duration=float(time))
            self.rec.log(f"{m['path']}/why", rr.TextLog(why, level="WARN"))

    def model(self, m):
        rr, prefix = self.rr, m["prefix"]
        for path, values in m["series"].items():
            self.rec.send_columns(f"{prefix}/{path}", indexes=[rr.TimeColumn("model_time", duration=m["t"])],
                                  columns=rr.Scalars.columns(scalars=np.asarray(values, float)))
        for path, values in m["bars"].items():
            self.rec.log(f"{prefix}/{path}", rr.BarChart(np.asarray(values, float)), static=True)
        for path, text in m["text"].items():
            self.rec.log(f"{prefix}/{path}", rr.TextDocument(text), static=True)

    def refine(self, m):
        rr = self.rr
        R = np.asarray(m["returns"], float)
        self.rec.send_columns(f"refine/{m['session']}/return", indexes=[rr.TimeColumn("episode", sequence=np.arange(len(R)))],
                              columns=rr.Scalars.columns(scalars=R))

    def recognition(self, m):
        rr = self.rr
        step = self.recognitions.get(m["model"], 0)
        self.recognitions[m["model"]] = step + 1
        prefix = f"recognitions/{m['model']}"
        order = np.argsort(np.nan_to_num(m["distances"], nan=np.inf))
        text = (f"{m['label']} ({m['method']}, from {100 * m['fraction']:.0f} % of the movement); distances: "
                + ", ".join(f"{m['labels'][i]} {m['distances'][i]:.3g}" for i in order[:10]))
        if m.get("goal") is not None:
            text += "; goal " + ", ".join(f"{g:.3g} ± {s:.2g}" for g, s in zip(m["goal"], m["goal_std"]))
        self.rec.set_time("recognition", sequence=step)
        self.rec.log(f"{prefix}/distances", rr.BarChart(np.nan_to_num(np.asarray(m["distances"], float))))
        self.rec.log(f"{prefix}/verdict", rr.TextLog(text))
        self.rec.reset_time()             # the next frames set their own timelines

    def execution(self, m):
        rr = self.rr
        self.rec.set_time("wall_time", timestamp=m["time"])
        self.rec.log(f"executions/{m['execution']}/index", rr.Scalars(m["index"]))
        self.rec.log(f"executions/{m['execution']}/state", rr.TextLog(m["state"]))


EVENTS = ("demo", "plan", "model", "execution", "executed", "retarget", "scene", "refine", "recognition")


def make_preparer(opts: dict) -> Preparer:
    """The child's own plugin host and robots (FK only: no store, no self-collision matrix), loaded when a frame
    first needs them: a daemon stopped right after it started does not wait for the plugins to load here."""
    def load():
        from .config import Config
        from .plugins import PluginHost
        from .robots import RobotManager
        host = PluginHost()
        try:
            host.load_entry_points()
        except Exception:  # noqa: BLE001 - without plugins the robots are not drawn; the rest is
            log.exception("viewer: plugins did not load")
        cfg = Config(data_dir=Path(opts["data_dir"]), robots=dict(opts.get("robots") or {}),
                     margin=opts.get("margin", 0.01))
        return RobotManager(host, cfg, None), host
    return Preparer(None, None, Path(opts["data_dir"]) / "viz", loader=load)


def worker(stdin=None, stdout=None, idle: bool = False) -> None:
    """``python -m daemon.viz``: read frames from stdin until ``close`` or end of input.

    SIGINT and SIGTERM are ignored: a terminal's Ctrl-C and systemd's stop reach the whole process group,
    and the daemon closes this process itself after flushing (else frames are lost and the file has no footer)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    hurry = []                   # SIGUSR1: the daemon is stopping and will not wait for the backlog
    signal.signal(signal.SIGUSR1, lambda *a: hurry.append(True))
    stdin = stdin or sys.stdin.buffer
    stdout = stdout or sys.stdout
    logger = preparer = None
    skipped = 0
    while True:
        head = stdin.read(FRAME.size)
        if len(head) < FRAME.size:
            break
        frame = codec.decode_arrays(codec.unpack(stdin.read(FRAME.unpack(head)[0]), MAX_FRAME, check=False))
        kind, payload = frame["k"], frame["m"]
        if kind == "close":
            break
        try:
            if kind == "open":
                logger = Logger(payload)
                preparer = make_preparer(payload)
            elif kind == "flush":
                if logger is not None:
                    logger.rec.flush()
                if idle and not hurry:   # before the ack: the daemon's next hurry comes after it (priority)
                    idle_policy()
                stdout.write(f"{payload}\n")
                stdout.flush()
            elif hurry and kind in EVENTS:
                skipped += 1
            elif logger is not None and kind in EVENTS:
                for sub, m in getattr(preparer, kind)(payload):
                    getattr(logger, sub)(m)
        except Exception:  # noqa: BLE001 - one bad frame never ends the recording
            log.exception("rerun logging failed on a %s frame", kind)
    if skipped:
        log.warning("rerun: %d frame(s) not logged: the daemon stopped before they were", skipped)
    if logger is not None:
        logger.rec.flush()
        logger.rec.disconnect()          # the file sink is dropped: its footer is written
    stdout.flush()
    os._exit(0)                          # rerun's interpreter teardown took ~2 s; everything is on disk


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


def priority() -> bool:
    """This process's priority: on a busy machine the daemon's services go first and logging catches up when idle.

    nice 10 always; and SCHED_IDLE (run only on a core nothing else wants) where the daemon may take it out of it
    again (root, or an RLIMIT_NICE allowing nice 10): nice 10 alone still took its share of a core — a plan's round
    trip with rerun saving was 0.9–1.4 ms longer than without on 2 cores, under SCHED_IDLE 0.2–0.6 ms. A flush
    (a test, the demo, the stop) puts every thread back to the normal policy (the daemon does, :meth:`Viewer.flush`)
    and this process returns to idle once it has acknowledged it. Returns whether SCHED_IDLE was taken."""
    try:
        os.nice(10)
    except OSError:
        return False
    try:
        import resource
        reversible = os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_NICE)[0] >= 20 - os.nice(0)
    except (ImportError, OSError):
        return False
    return reversible and idle_policy()


def idle_policy(pid: int | None = None) -> bool:
    """Every thread of process ``pid`` (this one by default) under SCHED_IDLE; whether it could be set."""
    return _policy(pid, "SCHED_IDLE")


def normal_policy(pid: int | None = None) -> bool:
    """Every thread of process ``pid`` (this one by default: rerun's encoder and writer too) under SCHED_OTHER,
    its nice value kept."""
    return _policy(pid, "SCHED_OTHER")


def _policy(pid, name: str) -> bool:
    policy = getattr(os, name, None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        return False
    where = f"/proc/{pid if pid is not None else 'self'}/task"
    try:
        tids = [int(t) for t in os.listdir(where)]
    except OSError:
        return False
    ok = True
    for tid in tids:
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(0))
        except OSError:
            ok = False
    return ok


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    worker(idle=priority())
