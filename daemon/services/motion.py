"""Motion: execute a plan on a robot, cancel or retarget an execution (the work is daemon/execution/)."""

from __future__ import annotations

from .base import ServiceBase

class MotionServices(ServiceBase):
    def execute(self, msg):
        return self.d.executor.execute(msg)

    def cancel_execution(self, msg, key):
        return self.d.executor.cancel(msg, key)

    def retarget_execution(self, msg, key):
        return self.d.executor.retarget(msg, key)

    def list_executions(self, msg):
        """The running executions and the last finished ones (the executor keeps 64), newest last."""
        out = []
        for ex in list(self.d.executor.executions.values()):
            item = {"execution": ex.id, "robot": ex.robot, "state": ex.state, "index": max(ex.index, 0),
                    "points": int(len(ex.t)), "duration": float(ex.t[-1]), "retargets": int(ex.retargets)}
            if ex.reason:
                item["reason"] = ex.reason
            out.append(item)
        return {"executions": out}

