"""Models: learn one, list, get, delete, put (import), activate, update a library, recognize."""

from __future__ import annotations

import math

import numpy as np

from ..errors import BadRequest
from ..learning import Demo, PlanRequest
from .base import ACTIVE, ServiceBase, _non_finite

class ModelServices(ServiceBase):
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
        from ..codec import decode_arrays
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
