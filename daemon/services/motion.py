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
