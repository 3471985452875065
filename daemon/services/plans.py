"""Plans: plan a model's movement (checked), check a trajectory, and the stored plans (list, get, delete)."""

from __future__ import annotations

import logging
import math

import numpy as np

from ..codec import as_array
from ..errors import BadRequest, Internal, TooLarge
from ..ik import joint_path
from .. import timing
from ..learning import PlanRequest
from ..safety import time_gradient
from .base import ServiceBase

MAX_RETIME_POINTS = 100_000   # points of one retime request
SUMMARY_FINDINGS = 8          # collisions and limit violations a check reply lists without detail (counts exact)


class PlanServices(ServiceBase):
    STOP_REASONS = ("duration", "goal_reached", "max_duration")

    def plan(self, msg):
        model, summary = self.model(msg.get("model"))
        if isinstance(msg.get("observed"), str):        # a stored demo, as recognize takes it
            demo = self.demo(msg["observed"])
            names = list(model.joint_names)
            if sorted(demo.joint_names) != sorted(names):
                raise BadRequest(f"observed: demo {msg['observed']} has joints {demo.joint_names}; the model's are {names}")
            cols = [demo.joint_names.index(n) for n in names]
            msg = {**msg, "observed": {"t": demo.t, "positions": demo.positions[:, cols]}}
        for key in ("cycles", "amplitude"):
            if key in msg and not getattr(model, "rhythmic", False):
                raise BadRequest(f"{key}: only rhythmic models take it (this is a {summary['learner']} model)")
        if model.space == "joint" and model.robot is not None:
            self._in_range(model, msg)
        req = PlanRequest.from_wire(msg)
        if (msg.get("start") is None and msg.get("observed") is None and model.space == "joint"
                and model.robot is not None and getattr(model, "start_shifted", False)):
            req = PlanRequest.from_wire({**msg, "start": self._measured_start(model)})
        if msg.get("coupling") and model.space == "joint" and model.robot is not None:
            frame = msg["coupling"].get("frame") if isinstance(msg["coupling"], dict) else None
            req.kinematics = self.d.robots.get(model.robot).point_kinematics(list(model.joint_names), frame)
        with self.blame(summary["learner"], "plan"):
            result = model.plan(req)
        self.check_result(result, model, summary["learner"])
        timing = self._timed(model, result, msg)
        plan = {"model": summary["id"], "robot": model.robot, "joint_names": list(model.joint_names),
                "t": result.t, "positions": result.positions, "velocities": result.velocities,
                "accelerations": result.accelerations, "reached_goal": result.reached_goal,
                "stop_reason": result.stop_reason, "goal_error": result.goal_error, **result.extra}
        if timing is not None:
            plan["timing"] = timing.wire()
        unreachable = self._pose_plan(model, plan, result, msg) if "poses" in result.extra else []
        report = self.d.gate(plan, msg) if msg.get("check", True) else None
        if report is not None and unreachable:
            report["unreachable"] = unreachable
            report["ok"] = False
        if report is not None:
            plan["check"] = report
        elif not msg.get("check", True):
            plan["unchecked"] = "check: false was asked"
        else:
            matches = self.robots_with_joints(plan["joint_names"]) if model.space == "joint" else []
            plan["unchecked"] = (f"the model has no robot (its demos named none; joints {plan['joint_names'][:8]} "
                                 f"match {len(matches)} of the robots it is set up with{': ' + ', '.join(matches) if matches else ''}"
                                 "); plan with robot: NAME, or add the demos with robot, to check it")
        # the plan remembers what it was checked against; execute re-checks with it and refuses a failed check
        record = {**plan, "obstacles": list(msg.get("obstacles") or [])}
        if msg.get("name") is not None:
            record["name"] = msg["name"]
        retention = self.d.cfg.plans
        if msg.get("name") is not None:
            self._named_quota(retention)
        plan_id = self.store.add_plan(summary["id"], lambda pid: {**record, "id": pid}, name=msg.get("name"),
                                      ok=None if report is None else bool(report["ok"]),
                                      keep=int(retention.get("keep", 1000)),
                                      max_age=float(retention.get("max_age_days", 7)) * 86400.0)
        self.d.viz.plan(plan_id, plan, record["obstacles"])
        self.d.emit("planned", id=plan_id, model=summary["id"], ok=None if report is None else report["ok"])
        return {**plan, "id": plan_id}

    def _timed(self, model, result, msg: dict):
        """``timing`` (daemon/timing.py) applied to a joint-space plan of a robot's model, in place; what it did,
        or None (a model without a robot here, or a pose-space plan: its joints come from IK afterwards)."""
        # without the check, the plan as the model made it (timing to the robot is part of fitting it to the robot)
        mode = msg.get("timing", "demo" if msg.get("check", True) else "exact")
        if model.space != "joint" or model.robot is None or "poses" in result.extra:
            return None
        names = list(model.joint_names)
        try:
            joints = self.d.robots.get(model.robot).columns(names)
        except Exception:  # noqa: BLE001 - a model whose robot is not set up here: not timed, not checked
            return None
        t, X, V, A = result.t, result.positions, result.velocities, result.accelerations
        requested = float(t[-1] - t[0]) if len(t) else 0.0
        if len(t) < 2:
            return timing.Timing(mode, requested, requested, 1.0, None)
        s, limiting = timing.least_stretch(names, joints, t, X, V)
        if mode == "demo" and s > 1.0:
            if s > timing.MAX_STRETCH:
                raise BadRequest(f"timing: the plan would have to last {s:.4g}× its {requested:.3g} s to keep "
                                 f"{limiting}'s limit; plan a nearer goal or a longer duration")
            result.t, result.positions, result.velocities, result.accelerations = timing.stretched(t, X, V, A, s)
        elif mode == "fastest":
            dt = float(msg.get("dt") or (t[1] - t[0]))
            result.t, result.positions, result.velocities, result.accelerations = timing.fastest(names, joints, t, X, dt)
            _, limiting = timing.limit_ratio(names, joints, result.t, result.positions, result.velocities)
        duration = float(result.t[-1] - result.t[0])
        return timing.Timing(mode, requested, duration, duration / max(requested, 1e-12), limiting)

    def _in_range(self, model, msg: dict) -> None:
        """A joint-space model's goal and start (numbers, one per joint) inside its robot's joint ranges, or
        BadRequest naming the field, the joint, the value and the range — before any planning."""
        names = list(model.joint_names)
        try:
            robot = self.d.robots.get(model.robot)
            robot.columns(names)
        except Exception:  # noqa: BLE001 - a model whose robot is not set up here: the plan is not checked
            return
        for field in ("goal", "start"):
            value = msg.get(field)
            if value is None or isinstance(value, (dict, str)):
                continue
            arr = as_array(value, field, ndim=1)
            if arr.shape[0] == len(names):
                robot.in_range(names, arr, field)

    def _measured_start(self, model) -> list:
        """Where the model's robot is (its measured joints): the start of a start-shifted movement (a motion
        library's) when the request gives none — never all zeros (the panda's joint 4 is not allowed at 0)."""
        names = list(model.joint_names)
        q, age = self.d.executor.states.latest(model.robot, names)
        if q is None or not np.all(np.isfinite(q)) or age > 1.0:
            raise BadRequest(f"start: a {model.learner} movement is relative to where it starts and robot "
                             f"{model.robot!r} has no recent joint state; give start (its joints {names})")
        return q.tolist()

    def check_result(self, result, model, learner: str, client_data: bool = False) -> None:
        """The host checks every learner's PlanResult at the door, always, against the Plan schema's contract: a
        PlanResult; t, positions, velocities, accelerations of the right shapes (columns = joint names) and finite;
        reached_goal a bool, stop_reason one of STOP_REASONS, goal_error a finite number ≥ 0. What is wrong is the
        plugin's fault (``internal``, naming the learner and its plugin) — or, for a model a client imported
        (``client_data``), that data's (``bad_request``)."""
        from ..learning import PlanResult

        def fault(what: str):
            if client_data:
                return BadRequest(f"data: the imported {learner} model's default plan is wrong: {what}")
            logging.getLogger("motiond.services").error("learner %r (plugin %r) broke the plan contract: %s",
                                                        learner, self.plugin_of(learner), what)
            return Internal(f"learner {learner!r} (plugin {self.plugin_of(learner)!r}) broke the plan contract: "
                            f"{what}")
        if not isinstance(result, PlanResult):
            raise fault(f"plan() returned {type(result).__name__}, not a daemon.learning.PlanResult")
        t = np.asarray(result.t) if result.t is not None else None
        n = len(model.joint_names)
        if t is None or t.ndim != 1 or len(t) < 1:
            raise fault(f"t must be a 1-D array of times, got shape {getattr(t, 'shape', None)}")
        extra = result.extra if isinstance(result.extra, dict) else None
        if extra is None:
            raise fault(f"extra must be a dict, got {type(result.extra).__name__}")
        for name in ("positions", "velocities", "accelerations"):
            value = getattr(result, name)
            shape = getattr(value, "shape", None)
            if value is None or shape != (len(t), n if "poses" not in extra else shape[1] if shape else n):
                raise fault(f"{name} has shape {shape}; the contract is ({len(t)}, {n}) = (len(t), len(joint_names))")
        for name in ("t", "positions", "velocities", "accelerations"):
            value = getattr(result, name)
            if not np.issubdtype(np.asarray(value).dtype, np.number) or not np.all(np.isfinite(value)):
                raise fault(f"{name} are not finite numbers")
        if not isinstance(result.reached_goal, (bool, np.bool_)):
            raise fault(f"reached_goal must be a bool, got {result.reached_goal!r}")
        if result.stop_reason not in self.STOP_REASONS:
            raise fault(f"stop_reason must be one of {list(self.STOP_REASONS)}, got {result.stop_reason!r}")
        ge = result.goal_error
        if isinstance(ge, (bool, np.bool_)) or not isinstance(ge, (int, float, np.integer, np.floating)) \
                or not (math.isfinite(ge) and ge >= 0):
            raise fault(f"goal_error must be a finite number ≥ 0, got {ge!r}")
        result.reached_goal, result.goal_error = bool(result.reached_goal), float(ge)

    def _pose_plan(self, model, plan: dict, result, msg) -> list[int]:
        """A pose-space plan: joint path through warm-started IK when the model has a robot.

        Without a robot the top-level trajectory is the end-effector position (x, y, z).
        Returns the indices of poses IK could not reach.
        """
        poses = result.extra["poses"]
        robot = msg.get("robot") or model.robot
        if robot is None:
            plan["joint_names"] = ["x", "y", "z"]
            return []
        solver = self.d.robots.ik(robot, poses["frame"])
        seed = None
        if msg.get("seed") is not None:
            seed_x = as_array(msg["seed"], "seed", ndim=1, cols=len(solver.joint_names))
            seed = solver.robot.to_q(solver.joint_names, seed_x[None, :])[0]
        t = result.t
        X, V, ok = joint_path(solver, t, poses["positions"], poses["orientations"], seed, stop=self.d.stopping)
        poses["unreachable"] = np.nonzero(~ok)[0].tolist()      # also when the plan is not checked
        plan.update(robot=robot, joint_names=list(solver.joint_names), positions=X, velocities=V,
                    accelerations=np.gradient(V, t, axis=0) if len(t) > 2 else np.zeros_like(X))
        return poses["unreachable"]

    def check(self, msg):
        traj = msg["trajectory"]
        names = list(traj["joint_names"])
        t = as_array(traj["t"], "trajectory.t", ndim=1)
        if t.shape[0] < 1:
            raise BadRequest("trajectory.t: the trajectory is empty")
        if (np.diff(t) <= 0).any():
            i = int(np.argmax(np.diff(t) <= 0)) + 1
            raise BadRequest(f"trajectory.t: time must be strictly increasing (t[{i}] = {t[i]!r})")
        X = as_array(traj["positions"], "trajectory.positions", ndim=2, rows=t.shape[0], cols=len(names))
        V = A = None
        if traj.get("velocities") is not None:
            V = as_array(traj["velocities"], "trajectory.velocities", ndim=2, rows=t.shape[0], cols=len(names))
        if traj.get("accelerations") is not None:
            A = as_array(traj["accelerations"], "trajectory.accelerations", ndim=2, rows=t.shape[0], cols=len(names))
        self.d.robots.get(msg["robot"]).columns(names, "trajectory.joint_names")
        report = self.d.check_trajectory(msg["robot"], names, t, X, V, A, msg.get("obstacles"))
        if not msg.get("detail", False):      # the first few findings: a refusal fits a small client's 4 KB
            for key in ("collisions", "limit_violations"):
                report[key] = report[key][:SUMMARY_FINDINGS]
        return report

    def retime(self, msg):
        """``retime {robot, trajectory: {joint_names, t?, positions, velocities?}, timing?, dt?}``: the same path
        timed to the robot's limits (daemon/timing.py): ``fastest`` (TOPP-RA) or ``scale`` (the least uniform
        stretch). The same ends exactly; the reply says which limit it reaches."""
        traj, mode = msg["trajectory"], msg.get("timing", "fastest")
        names = list(traj["joint_names"])
        joints = self.d.robots.get(msg["robot"]).columns(names, "trajectory.joint_names")
        X = as_array(traj["positions"], "trajectory.positions", ndim=2, cols=len(names))
        if len(X) < 2:
            raise BadRequest("trajectory.positions: a path needs at least 2 points")
        if len(X) > MAX_RETIME_POINTS:
            raise BadRequest(f"trajectory.positions: {len(X)} points; retime takes at most {MAX_RETIME_POINTS}")
        if traj.get("t") is not None:
            t = as_array(traj["t"], "trajectory.t", ndim=1, cols=len(X))
            if (np.diff(t) <= 0).any():
                raise BadRequest("trajectory.t: time must be strictly increasing")
        elif mode == "scale":
            raise BadRequest("trajectory.t: timing 'scale' stretches the given times; send t, or timing 'fastest'")
        else:                         # a path without times: parameterised by its length (TOPP-RA needs only s)
            t = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(X, axis=0), axis=1))])
            if (np.diff(t) <= 0).any():
                raise BadRequest("trajectory.positions: two consecutive points are the same; send t, or drop one")
        if mode == "fastest":
            tt, XX, VV, AA = timing.fastest(names, joints, t, X, float(msg.get("dt", 0.01)))
        else:
            V = (as_array(traj["velocities"], "trajectory.velocities", ndim=2, rows=len(X), cols=len(names))
                 if traj.get("velocities") is not None else time_gradient(X, t))
            V = V.copy()
            V[0] = V[-1] = 0.0                        # from rest, to rest: the robot follows no other path
            ratio, _ = timing.limit_ratio(names, joints, t, X, V)
            s = max(ratio * timing.MARGIN, 1e-3)     # slower or faster: to the limits
            tt, XX, VV, AA = timing.stretched(t, X, V, time_gradient(V, t), s)
        _, limiting = timing.limit_ratio(names, joints, tt, XX, VV)
        return {"trajectory": {"joint_names": names, "t": tt - tt[0], "positions": XX, "velocities": VV,
                               "accelerations": AA},
                "duration": float(tt[-1] - tt[0]), "timing": mode, "limiting": limiting}

    def plans_list(self, msg):
        return {"plans": self.store.list_plans(model=msg.get("model"), limit=int(msg.get("limit", 100)))}

    def plans_get(self, msg):
        plan = self.store.get_plan(msg["id"])
        return {k: v for k, v in plan.items() if k != "obstacles"} | {"obstacles": plan.get("obstacles", [])}

    def plans_delete(self, msg):
        self._delete(msg["id"], "plan")
        return {"id": msg["id"]}

    def _named_quota(self, retention: dict) -> None:
        """Named plans are kept for good: refuse one more past ``[plans] named_max`` / ``named_max_mb``."""
        count, size = self.store.named_plans()
        most, most_mb = int(retention.get("named_max", 1000)), float(retention.get("named_max_mb", 512))
        if count >= most or size >= most_mb * 1e6:
            raise TooLarge(f"name: {count} named plans ({size / 1e6:.0f} MB) are kept, the quota is {most} "
                           f"({most_mb:.0f} MB; config [plans] named_max, named_max_mb): plans/delete some, or plan "
                           "without a name")
