"""Demonstrations: add, list, get, delete, and recording them from a robot's joint states."""

from __future__ import annotations

from ..errors import BadRequest, NotFound
from ..learning import Demo
from .base import ServiceBase

class DemoServices(ServiceBase):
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

    def record_start(self, msg):
        return self.d.recorder.record_start(msg)

    def record_stop(self, msg):
        return self.d.recorder.record_stop(msg)

    def record_cancel(self, msg):
        return self.d.recorder.record_cancel(msg)
