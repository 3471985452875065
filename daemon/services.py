"""The protocol-v1 services: one method per key, each ``request dict -> reply dict``.

The table ``Services.TABLE`` (and ``PATTERNS`` for wildcard keys) names each service's request and reply schema; the server
validates requests against the first before calling and (with ``check_replies``)
replies against the second before sending.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from contextlib import contextmanager


from . import PROTOCOL, __version__
import numpy as np

from .codec import as_array
from .errors import BadRequest, Conflict, Internal, MotiondError, NotFound, TooLarge
from .ik import joint_path
from .learning import Demo, PlanRequest
from .store import public

ACTIVE = "active_model"


MAX_IK_POSES = 2000         # poses of one ik request
IK_RESTART_BUDGET = 300     # random restarts of one ik request (a restart is one cold descent, ~5 ms)

def _non_finite(value, path: str) -> str | None:
    """The path of the first NaN or infinite number inside ``value`` (dicts, lists, arrays), or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "fc" and not np.all(np.isfinite(value)):
            return path
        if value.dtype == object:
            for i, v in enumerate(value.ravel()):
                found = _non_finite(v, f"{path}[{i}]")
                if found:
                    return found
        return None
    if isinstance(value, dict):
        for k, v in value.items():
            found = _non_finite(v, f"{path}.{k}")
            if found:
                return found
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            found = _non_finite(v, f"{path}[{i}]")
            if found:
                return found
    return None


class Services:
    #: service key (relative to the namespace) -> (request schema, reply schema, method name)
    TABLE = {
        "info": ("Empty", "Info", "info"),
        "demos/add": ("Demo", "IdReply", "demos_add"),
        "demos/list": ("DemoListRequest", "DemoList", "demos_list"),
        "demos/get": ("IdRequest", "Demo", "demos_get"),
        "demos/delete": ("IdRequest", "IdReply", "demos_delete"),
        "learn": ("LearnRequest", "LearnReply", "learn"),
        "models/list": ("Empty", "ModelList", "models_list"),
        "models/get": ("IdRequest", "ModelGet", "models_get"),
        "models/delete": ("IdRequest", "IdReply", "models_delete"),
        "models/activate": ("IdRequest", "ModelReply", "models_activate"),
        "models/update": ("ModelUpdate", "ModelReply", "models_update"),
        "models/put": ("ModelPut", "ModelReply", "models_put"),
        "recognize": ("RecognizeRequest", "RecognizeReply", "recognize"),
        "plan": ("PlanRequest", "Plan", "plan"),
        "check": ("CheckRequest", "CheckReport", "check"),
        "ik": ("IkRequest", "IkReply", "ik"),
        "record/start": ("RecordStart", "RecordStartReply", "record_start"),
        "record/stop": ("RecordStop", "RecordStopReply", "record_stop"),
        "record/cancel": ("RecordCancel", "RecordCancelReply", "record_cancel"),
        "execute": ("ExecuteRequest", "ExecuteReply", "execute"),
        "plans/list": ("PlanListRequest", "PlanList", "plans_list"),
        "plans/get": ("IdRequest", "Plan", "plans_get"),
        "plans/delete": ("IdRequest", "IdReply", "plans_delete"),
        "scene/get": ("Empty", "Scene", "scene_get"),
        "scene/set": ("SceneSet", "SceneReply", "scene_set"),
        "scene/add": ("SceneAdd", "SceneReply", "scene_add"),
        "scene/remove": ("SceneRemove", "SceneReply", "scene_remove"),
        "refine": ("RefineRequest", "RefineReply", "refine"),
        "refine/start": ("RefineRequest", "RefineCandidates", "refine_start"),
        "refine/tell": ("RefineTell", "RefineCandidates", "refine_tell"),
        "refine/stop": ("RefineStop", "RefineReply", "refine_stop"),
    }
    #: wildcard services: key pattern (relative) -> (request schema, reply schema, method); the method gets the key
    PATTERNS = {
        "robots/*/describe": ("Empty", "RobotDescription", "describe"),
        "executions/*/cancel": ("Empty", "CancelReply", "cancel_execution"),
        "executions/*/retarget": ("RetargetRequest", "RetargetReply", "retarget_execution"),
    }

    #: cheap services, served by threads of their own so heavy requests never queue them
    LIGHT = {"info", "demos/list", "demos/get", "models/list", "models/get", "scene/get", "record/cancel",
             "plans/list", "plans/get",
             "robots/*/describe", "executions/*/cancel"}

    #: long services: a pool of their own with a bounded queue (a full queue answers conflict "busy")
    LONG = {"refine", "refine/start", "refine/tell", "refine/stop", "learn", "ik", "recognize", "record/stop",
            "models/update"}

    def __init__(self, daemon):
        self.d = daemon
        self.store = daemon.store
        self.host = daemon.host
        self._learners: dict[str, object] = {}
        self._models: OrderedDict[str, object] = OrderedDict()
        self._lock = threading.Lock()
        self._update_lock = threading.Lock()
        self._refining: OrderedDict[str, object] = OrderedDict()     # ask/tell sessions
        self._rollout_sims: dict = {}

    # ---- helpers ----
    @contextmanager
    def blame(self, learner: str, what: str):
        """An unexpected exception inside a learner plugin is an ``internal`` error naming the learner, its
        plugin and the method (our own errors — bad_request and the like — pass through unchanged)."""
        try:
            yield
        except MotiondError:
            raise
        except Exception as e:  # noqa: BLE001 - anything else is the plugin's bug
            plugin = self.plugin_of(learner)
            logging.getLogger("motiond.services").exception("learner %r (plugin %r) failed in %s", learner, plugin, what)
            raise Internal(f"learner {learner!r} (plugin {plugin!r}) failed in {what}: {type(e).__name__}: {e}") from e

    def learner(self, name: str):
        with self._lock:
            if name not in self._learners:
                cls = self.host.get("learners", name)
                if cls is None:
                    raise BadRequest(f"learner: unknown learner {name!r}; registered: {self.host.names('learners')}")
                self._learners[name] = cls()
            return self._learners[name]

    def demo(self, demo_id: str) -> Demo:
        return Demo.from_wire(self.store.get_demo(demo_id), demo_id=demo_id)

    def model(self, model_id: str | None):
        """The loaded model ``model_id`` (or the active one), cached; with its summary."""
        if model_id is None:
            model_id = self.store.get_setting(ACTIVE)
            if model_id is None:
                raise BadRequest("model: no model given and no model is active (learn one, or models/activate)")
        summary = self.store.get_model_summary(model_id)       # it exists (and was not deleted meanwhile)
        with self._lock:
            model = self._models.get(model_id)
            if model is not None:
                self._models.move_to_end(model_id)
        if model is None:
            summary, data = self.store.get_model(model_id)
            with self.blame(summary["learner"], "load"):
                model = self.learner(summary["learner"]).load(data)
            with self._lock:
                self._models[model_id] = model
                while len(self._models) > 32:
                    self._models.popitem(last=False)
        return model, summary

    def _summary(self, summary: dict) -> dict:
        return {**summary, "active": summary["id"] == self.store.get_setting(ACTIVE)}

    # ---- services ----
    def info(self, msg):
        return {"name": self.d.cfg.name, "version": __version__, "protocol": PROTOCOL,
                "namespace": self.d.cfg.namespace,
                "robots": self.d.robots.names(),
                **{k: self.host.names(k) for k in ("inputs", "learners", "simulators", "rewards")},
                "failed": [f"{f['name']}: {f['error']}" for f in self.host.failed]
                + [f"simulator {getattr(sim, 'name', '?')} of {robot}: {sim.failed}"
                   for robot, sim in self.d.simulators.items() if getattr(sim, "failed", None)],
                "joint_state_sources": self.d.executor.states.sources()}

    def robots_with_joints(self, names) -> list[str]:
        """The robots this daemon is set up with (``[robots.*]`` in its config, or simulated) that have every one
        of these joints. (Presets nobody configured are not loaded for this: loading one costs seconds.)"""
        mine = sorted(set(self.d.cfg.robots) | {s.split(":", 1)[0] for s in self.d.cfg.simulate}
                      | set(self.d.simulators))
        return [r for r in mine if set(names) <= set(self.d.robots.get(r).joint_names)]

    def demos_add(self, msg):
        demo = Demo.from_wire(msg)
        if demo.robot is None and demo.space == "joint":
            matches = self.robots_with_joints(demo.joint_names)
            if len(matches) == 1:        # its joints are one robot's: it is that robot's demo (and gets gated)
                demo.robot = matches[0]
        self.d.validate_demo(demo)
        demo_id = self.store.add_demo(demo.summary(), demo.to_wire())
        self.d.viz.demo(demo_id, demo.to_wire())
        self.d.emit("demo_added", id=demo_id, label=demo.label, robot=demo.robot)
        return {"id": demo_id, **({"robot": demo.robot} if demo.robot is not None and msg.get("robot") is None else {})}

    def demos_list(self, msg):
        return {"demos": self.store.list_demos(robot=msg.get("robot"), label=msg.get("label"))}

    def demos_get(self, msg):
        return {**self.store.get_demo(msg["id"]), "id": msg["id"]}

    def _delete(self, rid: str, kind: str) -> None:
        """Delete a demo, model or plan by id (its prefix must match ``kind``) and announce it."""
        if not rid.startswith(kind[0] + "-"):
            raise NotFound(f"{rid!r} is not a {kind} id")
        self.store.delete(rid)
        self.d.emit(f"{kind}_deleted", id=rid)

    def demos_delete(self, msg):
        self._delete(msg["id"], "demo")
        return {"id": msg["id"]}

    def _demo_of_plan(self, plan_id: str) -> str:
        """A stored plan as a demo (its times, positions, joints and robot; meta.from_plan names it): a motion
        library's movement — recognised, completed or planned for a new goal — becomes a DMP to execute and
        refine like any other (seed 000 §3.2, with the DMP's own number of bases)."""
        if not isinstance(plan_id, str) or not plan_id.startswith("p-"):
            raise BadRequest(f"plan: {plan_id!r} is not a plan id")
        plan = self.store.get_plan(plan_id)            # NotFound names it
        wire = {"robot": plan.get("robot"), "joint_names": plan["joint_names"], "t": plan["t"],
                "positions": plan["positions"], "label": plan.get("name") or f"from plan {plan_id}",
                "meta": {"from_plan": plan_id, "model": plan.get("model")}}
        return self.demos_add(wire)["id"]

    def learn(self, msg):
        learner = self.learner(msg["learner"])
        if msg.get("plan") is not None:
            if msg.get("demos"):
                raise BadRequest("plan: give demos or a plan, not both")
            msg = {**msg, "demos": [self._demo_of_plan(msg["plan"])]}
        if msg.get("demos") is None:
            raise BadRequest("demos: missing required field (the demos to learn from, or a plan)")
        ids = msg["demos"]
        if len(ids) < learner.min_demos or (learner.max_demos is not None and len(ids) > learner.max_demos):
            want = (f"exactly {learner.min_demos}" if learner.min_demos == learner.max_demos
                    else f"at least {learner.min_demos}")
            raise BadRequest(f"demos: learner {msg['learner']!r} needs {want} demo(s), got {len(ids)}")
        demos = [self.demo(i) for i in ids]
        with self.blame(msg["learner"], "fit"):
            out = learner.fit(demos, dict(msg.get("params") or {}))
            if not (isinstance(out, tuple) and len(out) == 2):
                raise TypeError(f"fit must return (model, fit report), got {type(out).__name__}")
            model, fit = out
            summary = {"learner": msg["learner"], "version": model.version, "robot": model.robot,
                       "space": model.space, "joint_names": list(model.joint_names), "demos": list(ids),
                       "params": getattr(model, "params", {}), "duration": float(model.duration), "fit": fit}
            data = model.to_data()
        if msg.get("label") is not None:
            summary["label"] = msg["label"]
        model_id = self._store_model(msg["learner"], model, summary, data)
        if msg.get("activate", True):
            self.store.set_setting(ACTIVE, model_id)
        self.d.viz.model(model_id, model, demos[0])
        self.d.emit("model_learned", id=model_id, learner=msg["learner"])
        full, _ = self.store.get_model(model_id)
        return {"model": self._summary(full), "fit": fit}

    def models_list(self, msg):
        return {"models": [self._summary(s) for s in self.store.list_models()],
                "active": self.store.get_setting(ACTIVE)}

    def models_get(self, msg):
        summary, data = self.store.get_model(msg["id"])
        return {"model": self._summary(summary), "data": data}

    def models_delete(self, msg):
        self._delete(msg["id"], "model")
        with self._lock:
            self._models.pop(msg["id"], None)
        if self.store.get_setting(ACTIVE) == msg["id"]:
            self.store.set_setting(ACTIVE, None)
        return {"id": msg["id"]}

    def models_put(self, msg):
        """Import an exported model: its learner reads the data (or the request is refused naming why), the
        joints must match, the robot must be known here; the summary keeps where it came from."""
        from .codec import decode_arrays
        src = msg["model"]
        learner = self.learner(src["learner"])
        robot = src.get("robot")
        if robot is not None and robot not in self.d.robots.names():
            raise BadRequest(f"model.robot: this daemon has no robot {robot!r}; its robots: {self.d.robots.names()}")
        try:
            model = learner.load(decode_arrays(msg["data"]))
        except BadRequest as e:
            raise BadRequest(f"data: {e.message}") from None
        except Exception as e:  # noqa: BLE001 - data from elsewhere that the learner cannot read is a bad request
            raise BadRequest(f"data: the {src['learner']} learner cannot read this model "
                             f"({type(e).__name__}: {str(e)[:200]})") from None
        if list(model.joint_names) != list(src["joint_names"]):
            raise BadRequest(f"model.joint_names: {src['joint_names']} do not match the data's {model.joint_names}")
        self._imported_model_plans(model, src["learner"])
        if (model.robot or None) != robot:
            raise BadRequest(f"model.robot: {robot!r} does not match the data's {model.robot!r}")
        summary = {"learner": src["learner"], "version": model.version, "robot": model.robot, "space": model.space,
                   "joint_names": list(model.joint_names), "demos": list(src.get("demos") or []),
                   "params": getattr(model, "params", {}), "duration": float(model.duration),
                   "parent": src.get("parent"),
                   "imported": {"id": src.get("id"), "namespace": (msg.get("source") or {}).get("namespace")}}
        if src.get("label") is not None:
            summary["label"] = src["label"]
        model_id = self.store.add_model(src["learner"], model.robot, summary, model.to_data())
        if msg.get("activate", False):
            self.store.set_setting(ACTIVE, model_id)
        self.d.emit("model_imported", id=model_id, source=summary["imported"])
        full, _ = self.store.get_model(model_id)
        return {"model": self._summary(full)}

    def _imported_model_plans(self, model, learner: str) -> None:
        """An imported model is held to what a learned one is: distinct joints, finite numbers everywhere in its
        data, a finite positive duration, and a default plan (and, if refinable, its parameters) that come out
        right. Crafted data otherwise failed later, as ``internal`` replies of plan and refine/start."""
        names = list(model.joint_names)
        if not names or len(set(names)) != len(names) or not all(isinstance(n, str) for n in names):
            raise BadRequest(f"data.joint_names: expected distinct joint names, got {names}")
        bad = _non_finite(model.to_data(), "data")
        if bad:
            raise BadRequest(f"{bad}: not a finite number")
        try:
            duration = float(model.duration)
            if not (math.isfinite(duration) and duration > 0):
                raise BadRequest(f"data: the model's duration is {duration}")
            result = model.plan(PlanRequest.from_wire({}))
            self.check_result(result, model, learner, client_data=True)
            if hasattr(model, "parameters"):
                theta, scale = model.parameters({})
                if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(scale))):
                    raise BadRequest("data: the model's parameters are not finite")
        except BadRequest as e:
            if e.message.startswith(("label", "goal", "start", "observed")):
                return          # the model needs a request field to plan: not a defect of the data
            raise BadRequest(f"data: the imported {learner} model does not plan: {e.message}") from None
        except Exception as e:  # noqa: BLE001 - crafted data the learner's code trips over: refused, not internal
            raise BadRequest(f"data: the imported {learner} model does not plan "
                             f"({type(e).__name__}: {str(e)[:200]})") from None

    def models_activate(self, msg):
        summary, _ = self.store.get_model(msg["id"])
        self.store.set_setting(ACTIVE, msg["id"])
        self.d.emit("model_activated", id=msg["id"])
        return {"model": self._summary(summary)}

    def models_update(self, msg):
        with self._update_lock:        # two updates of one model at once must not lose either's demos
            return self._models_update(msg)

    def _models_update(self, msg):
        summary, data = self.store.get_model(msg["id"])
        learner = self.learner(summary["learner"])
        if not hasattr(learner, "update"):
            raise BadRequest(f"id: model {msg['id']} ({summary['learner']}) cannot be updated recursively; "
                             "learn a new model from the demos (motion_library models can be updated)")
        demos = [self.demo(i) for i in msg["demos"]]
        with self.blame(summary["learner"], "update"):
            model = learner.load(data)          # a fresh copy: plans running on the cached one are not disturbed
            fit = learner.update(model, demos)
        summary = {k: v for k, v in summary.items() if k not in ("id", "created")}
        summary.update(demos=list(summary.get("demos", [])) + list(msg["demos"]), fit=fit,
                       duration=float(model.duration))
        self.store.update_model(msg["id"], summary, model.to_data())
        with self._lock:
            self._models[msg["id"]] = model
        self.d.emit("model_updated", id=msg["id"], demos=len(msg["demos"]))
        self.d.viz.model(msg["id"], model, None)
        full, _ = self.store.get_model(msg["id"])
        return {"model": self._summary(full)}

    def recognize(self, msg):
        model, summary = self.model(msg.get("model"))
        if not hasattr(model, "recognize"):
            raise BadRequest(f"model: {summary['id']} is a {summary['learner']} model; recognition needs a "
                             "motion_library model")
        demo = msg["demo"]
        demo = self.demo(demo) if isinstance(demo, str) else Demo.from_wire(demo)
        fraction = float(msg.get("fraction", 1.0))
        d = msg.get("d")
        if msg.get("architecture") is not None or msg.get("groups") is not None:
            model = model.view(msg.get("architecture") or "groups", msg.get("groups"))
        result = model.recognize(demo, fraction, d, msg.get("method"))
        self.d.viz.recognition(summary["id"], model.labels, result, fraction)
        out = {"model": summary["id"], "label": result["label"], "scores": result["scores"],
               "weights": result["weights"], "fraction": fraction, "method": result["method"]}
        if result.get("goal") is not None:
            out.update(goal=result["goal"], goal_std=result["goal_std"])
        return out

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
        plan = {"model": summary["id"], "robot": model.robot, "joint_names": list(model.joint_names),
                "t": result.t, "positions": result.positions, "velocities": result.velocities,
                "accelerations": result.accelerations, "reached_goal": result.reached_goal,
                "stop_reason": result.stop_reason, "goal_error": result.goal_error, **result.extra}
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
        self.d.viz.plan(plan_id, plan)
        self.d.emit("planned", id=plan_id, model=summary["id"], ok=None if report is None else report["ok"])
        return {**plan, "id": plan_id}

    def _measured_start(self, model) -> list:
        """Where the model's robot is (its measured joints): the start of a start-shifted movement (a motion
        library's) when the request gives none — never all zeros (the panda's joint 4 is not allowed at 0)."""
        names = list(model.joint_names)
        q, age = self.d.executor.states.latest(model.robot, names)
        if q is None or not np.all(np.isfinite(q)) or age > 1.0:
            raise BadRequest(f"start: a {model.learner} movement is relative to where it starts and robot "
                             f"{model.robot!r} has no recent joint state; give start (its joints {names})")
        return q.tolist()

    def _store_model(self, learner: str, model, summary: dict, data: dict) -> str:
        """Store a learner's model; what msgpack cannot encode (its fit report or ``to_data``) is the plugin's
        fault and is named so."""
        try:
            return self.store.add_model(learner, model.robot, summary, data)
        except (TypeError, ValueError, OverflowError) as e:
            logging.getLogger("motiond.services").exception("learner %r (plugin %r): its model cannot be stored",
                                                            learner, self.plugin_of(learner))
            raise Internal(f"learner {learner!r} (plugin {self.plugin_of(learner)!r}): its fit report or to_data() "
                           f"holds what msgpack cannot encode: {type(e).__name__}: {e}") from e

    def plugin_of(self, learner: str) -> str:
        entry = self.host.registry["learners"].get(learner)
        return entry.plugin if entry is not None else "?"

    STOP_REASONS = ("duration", "goal_reached", "max_duration")

    def check_result(self, result, model, learner: str, client_data: bool = False) -> None:
        """The host checks every learner's PlanResult at the door, always, against the Plan schema's contract: a
        PlanResult; t, positions, velocities, accelerations of the right shapes (columns = joint names) and finite;
        reached_goal a bool, stop_reason one of STOP_REASONS, goal_error a finite number ≥ 0. What is wrong is the
        plugin's fault (``internal``, naming the learner and its plugin) — or, for a model a client imported
        (``client_data``), that data's (``bad_request``)."""
        from .learning import PlanResult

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

    def describe(self, msg, key):
        return self.d.robots.get(self.d.keys.chunk(key, 1)).describe()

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
        return self.d.check_trajectory(msg["robot"], names, t, X, V, A, msg.get("obstacles"))

    def ik(self, msg):
        poses = msg["poses"]
        if isinstance(poses, list):
            if not poses:
                raise BadRequest("poses: no poses given")
            for i, p in enumerate(poses):
                if not isinstance(p, dict) or "position" not in p or "orientation" not in p:
                    raise BadRequest(f"poses[{i}]: expected {{position: [x,y,z], orientation: [x,y,z,w]}}")
            P = as_array([p["position"] for p in poses], "poses[].position", ndim=2, cols=3)
            O = as_array([p["orientation"] for p in poses], "poses[].orientation", ndim=2, cols=4)
        else:
            P = as_array(poses.get("positions"), "poses.positions", ndim=2, cols=3)
            O = as_array(poses.get("orientations"), "poses.orientations", ndim=2, rows=P.shape[0], cols=4)
        if P.shape[0] > MAX_IK_POSES:
            raise BadRequest(f"poses: {P.shape[0]} poses; one ik request solves at most {MAX_IK_POSES} (send them in parts)")
        with np.errstate(over="ignore"):      # 1e308 components: an inf norm, refused below (no warning)
            n = np.linalg.norm(O, axis=1)
        if (np.abs(n - 1) > 1e-3).any():
            i = int(np.argmax(np.abs(n - 1) > 1e-3))
            raise BadRequest(f"poses: orientation {i} has norm {n[i]:.6g}; expected unit quaternions [x, y, z, w]")
        solver = self.d.robots.ik(msg["robot"], msg.get("frame"))
        seed = None
        if msg.get("seed") is not None:
            seed_x = as_array(msg["seed"], "seed", ndim=1, cols=len(solver.joint_names))
            seed = solver.robot.to_q(solver.joint_names, seed_x[None, :])[0]
        # the random restarts of one request are bounded: unreachable poses cannot buy hours of a worker
        X, ok, pos_err, rot_err = solver.solve(P, O, seed, restart_budget=IK_RESTART_BUDGET, stop=self.d.stopping)
        return {"robot": msg["robot"], "frame": solver.frame, "joint_names": solver.joint_names, "positions": X,
                "success": ok.tolist(), "position_error": pos_err, "orientation_error": rot_err,
                "solved": int(ok.sum())}

    def record_start(self, msg):
        return self.d.recorder.record_start(msg)

    def record_stop(self, msg):
        return self.d.recorder.record_stop(msg)

    def record_cancel(self, msg):
        return self.d.recorder.record_cancel(msg)

    def execute(self, msg):
        return self.d.executor.execute(msg)

    def plans_list(self, msg):
        return {"plans": self.store.list_plans(model=msg.get("model"), limit=int(msg.get("limit", 100)))}

    def plans_get(self, msg):
        plan = self.store.get_plan(msg["id"])
        return {k: v for k, v in plan.items() if k != "obstacles"} | {"obstacles": plan.get("obstacles", [])}

    def plans_delete(self, msg):
        self._delete(msg["id"], "plan")
        return {"id": msg["id"]}

    def scene_get(self, msg):
        return self.d.scene.get()

    def scene_set(self, msg):
        return self.d.scene.set(msg["obstacles"])

    def scene_add(self, msg):
        return self.d.scene.add(msg["obstacles"], replace=bool(msg.get("replace", False)))

    def scene_remove(self, msg):
        return self.d.scene.remove(msg["names"])

    def cancel_execution(self, msg, key):
        return self.d.executor.cancel(msg, key)

    def retarget_execution(self, msg, key):
        return self.d.executor.retarget(msg, key)

    # ---- refinement (daemon/refine.py) ----
    def rollout_simulator(self, kind: str, robot: str):
        """A simulator instance for rollouts only (never started: no topics), cached per (kind, robot)."""
        key = (kind, robot)
        with self._lock:
            sim = self._rollout_sims.get(key)
        if sim is None:
            cls = self.host.get("simulators", kind)
            if cls is None:
                raise BadRequest(f"simulator: unknown simulator {kind!r}; registered: {self.host.names('simulators')}")
            sim = cls(self.d.context(self.host.plugin_of("simulators", kind)), robot, rate=self.d.cfg.sim_rate)
            if not hasattr(sim, "rollout"):
                raise BadRequest(f"simulator: {kind!r} offers no rollout (a faster-than-real-time run for learning)")
            with self._lock:
                sim = self._rollout_sims.setdefault(key, sim)
        return sim

    def refine(self, msg):
        from .refine import Session
        session = Session(self, msg)
        episodes = int(msg.get("episodes", 100))
        deadline = time.monotonic() + float(msg.get("max_seconds", 300.0))
        initial, _, initial_log = session.evaluate(session.first)
        stopped = "episodes"
        while session.episodes < episodes:
            if time.monotonic() > deadline:
                stopped = "max_seconds"
                break
            if self.d.stopping():          # SIGTERM: answer with what was learned, never hold the stop up
                stopped = "daemon_stopping"
                break
            cands = session.ask()
            session.run(cands)
            self.d.emit("refine_progress", model=session.parent["id"], episodes=session.episodes,
                        best_return=session.power.best()[1], iteration_returns=session.power.returns[-len(cands):])
        return self._refined(session, msg, (initial, initial_log), stopped)

    def _named_quota(self, retention: dict) -> None:
        """Named plans are kept for good: refuse one more past ``[plans] named_max`` / ``named_max_mb``."""
        count, size = self.store.named_plans()
        most, most_mb = int(retention.get("named_max", 1000)), float(retention.get("named_max_mb", 512))
        if count >= most or size >= most_mb * 1e6:
            raise TooLarge(f"name: {count} named plans ({size / 1e6:.0f} MB) are kept, the quota is {most} "
                           f"({most_mb:.0f} MB; config [plans] named_max, named_max_mb): plans/delete some, or plan "
                           "without a name")

    def _expire_sessions(self) -> None:
        """Close the ask/tell sessions nobody used for ``refine.SESSION_IDLE_S`` (caller holds the lock)."""
        from . import refine
        now = time.monotonic()
        for sid in [k for k, v in self._refining.items() if now - v.used > refine.SESSION_IDLE_S]:
            del self._refining[sid]

    def refine_start(self, msg):
        from .refine import Session
        from .store import new_secret
        with self._lock:
            self._expire_sessions()
            self._room_for_a_session()
        session = Session(self, msg)            # built outside the lock (it plans); the room checked again
        session.id = new_secret("r")          # the opener's capability: events carry only public(id)
        with self._lock:
            self._room_for_a_session()
            self._refining[session.id] = session
        return self._candidates(session)

    def _room_for_a_session(self) -> None:
        """Refuse a new refinement session when the table is full: never evict another client's (caller holds
        the lock)."""
        from .refine import MAX_SESSIONS, SESSION_IDLE_S
        if len(self._refining) >= MAX_SESSIONS:
            idle = time.monotonic() - min(v.used for v in self._refining.values())
            raise Conflict(f"session: {len(self._refining)} refinement sessions are open, the most this daemon "
                           f"keeps; refine/stop one, or wait (the longest idle, {idle:.0f} s, closes at "
                           f"{SESSION_IDLE_S:.0f} s)")

    def _session(self, sid: str):
        from . import refine
        with self._lock:
            self._expire_sessions()
            session = self._refining.get(sid)
            if session is not None:
                session.used = time.monotonic()
        if session is None:
            raise NotFound(f"session: no refinement session {public(sid)!r}… (finished, or idle for more than "
                           f"{refine.SESSION_IDLE_S:.0f} s)")
        return session

    def refine_tell(self, msg):
        session = self._session(msg["session"])
        with session.lock:
            session.tell(msg["returns"])
            self.d.emit("refine_progress", session=public(session.id), episodes=session.episodes,
                        best_return=session.power.best()[1])
            return self._candidates(session)

    def refine_stop(self, msg):
        session = self._session(msg["session"])
        with session.lock:
            with self._lock:
                self._refining.pop(session.id, None)
            return self._refined(session, msg, (None, None), "stop")

    def _candidates(self, session) -> dict:
        candidates = session.ask()
        best = session.power.best()[1]
        return {"session": session.id, "iteration": session.episodes // session.power.rollouts,
                "episodes": session.episodes, "best_return": None if best != best else best,
                "candidates": [{"index": i, "safe": c["safe"], "why": c["why"], "plan": c["plan"],
                                "check": c["check"]} for i, c in enumerate(candidates)]}

    def _refined(self, session, msg, initial: tuple, stopped: str) -> dict:
        """The refined model from the best episode; ``initial`` = (return, log return) of the movement refined
        (None, None in ask/tell, where the client evaluated)."""
        initial, initial_log = initial
        theta, best = session.power.best()
        if best != best:
            raise BadRequest("session: no episode was evaluated; tell returns first")
        best_log = max(session.power.log_returns)
        if initial is not None and initial_log >= best_log:      # nothing explored did better: the movement stays
            theta, best, best_log = session.theta0, initial, initial_log
        final = session.candidate(theta)
        model = final.get("model") or session.model.with_parameters(theta)
        parent = session.parent
        _, parts, _ = session.evaluate(final) if initial is not None else (None, {}, None)
        T = session.temperature
        costs = {"initial_cost": None if initial_log is None else -T * initial_log,
                 "best_cost": -T * best_log if initial is not None and math.isfinite(best_log) else None}
        summary = {"learner": parent["learner"], "version": model.version, "robot": model.robot,
                   "space": model.space, "joint_names": list(model.joint_names), "demos": list(parent.get("demos", [])),
                   "params": getattr(model, "params", {}), "duration": float(model.duration),
                   "parent": parent["id"], "fit": {"refined": {"episodes": session.episodes, "best_return": best,
                                                                "rewards": session.terms}}}
        model_id = self.store.add_model(parent["learner"], model.robot, summary, model.to_data())
        if msg.get("activate", False):
            self.store.set_setting(ACTIVE, model_id)
        self.d.emit("model_refined", id=model_id, parent=parent["id"], best_return=best)
        targets = [(f"{t['term']} {i}", t["point"]) for i, t in enumerate(session.terms)
                   if t["term"] in ("via", "goal") and isinstance(t.get("point"), list) and len(t["point"]) == 3]
        self.d.viz.refine(public(session.id) if session.id else model_id, np.array(session.power.returns), targets)
        if final["plan"] is not None:        # the refined movement, drawn beside the plans (and the demo)
            self.d.viz.plan(f"{model_id}-refined", {**final["plan"], "robot": model.robot})
        full, _ = self.store.get_model(model_id)
        return {"model": self._summary(full), "parent": parent["id"], "returns": list(session.power.returns),
                "best_return": float(best), "initial_return": initial, "episodes": session.episodes,
                "unsafe": session.unsafe, "backed_off": session.backed_off, "costs": parts, "stopped": stopped,
                **costs}
