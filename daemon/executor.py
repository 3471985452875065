"""Execution: a plan that passed the gate is streamed point by point, in real time, on
``<ns>/robots/<robot>/command`` (what a simulator or a robot bridge follows). Progress
goes out on ``<ns>/executions/<id>``: ``running`` (with the index reached), then
``done`` or ``aborted``. Cancelling, or stopping the daemon, sends ``{stop: true}``
first so the robot holds where it is."""

from __future__ import annotations

import threading
import time

import numpy as np

from . import codec
from .codec import as_array
from .errors import BadRequest, Conflict, NotFound, Unsafe
from .store import new_id

PROGRESS_S = 0.1


class Execution:
    def __init__(self, eid, robot, names, t, X, V):
        self.id, self.robot, self.names, self.t, self.X, self.V = eid, robot, names, t, X, V
        self.cancel = threading.Event()
        self.state = "running"
        self.index = 0
        self.thread = None


class Executor:
    def __init__(self, daemon):
        self.d = daemon
        self.executions: dict[str, Execution] = {}
        self._lock = threading.Lock()

    def execute(self, msg: dict) -> dict:
        plan = msg["plan"]
        if isinstance(plan, str):
            plan = self.d.store.get_plan(plan)
        elif not isinstance(plan, dict):
            raise BadRequest("plan: expected a plan id or an inline plan {joint_names, t, positions}")
        target = msg["target"]
        robot = self.d.robots.get(target, "target")
        names = list(plan.get("joint_names") or [])
        robot.columns(names, "plan.joint_names")
        t = as_array(plan.get("t"), "plan.t", ndim=1)
        if t.shape[0] < 1 or (np.diff(t) <= 0).any():
            raise BadRequest("plan.t: expected strictly increasing times")
        X = as_array(plan.get("positions"), "plan.positions", ndim=2, rows=len(t), cols=len(names))
        V = as_array(plan["velocities"], "plan.velocities", ndim=2, rows=len(t), cols=len(names)) \
            if plan.get("velocities") is not None else None
        A = as_array(plan["accelerations"], "plan.accelerations", ndim=2, rows=len(t), cols=len(names)) \
            if plan.get("accelerations") is not None else None
        report = self.d.robots.gate(target).check(names, t, X, V, A, obstacles=msg.get("obstacles"))
        if not report["ok"]:
            raise Unsafe(f"plan: refused by the safety gate ({report['first_failure']['kind']} at index "
                         f"{report['first_failure']['index']}, t = {report['first_failure']['time']:.3f} s)",
                         report=report)
        with self._lock:
            for e in self.executions.values():
                if e.robot == target and e.state == "running":
                    raise Conflict(f"target: robot {target!r} is executing {e.id}; cancel it first")
            ex = Execution(new_id("e"), target, names, t - t[0], X, V)
            self.executions[ex.id] = ex
        ex.thread = threading.Thread(target=self._run, args=(ex,), name=f"exec-{ex.id}", daemon=True)
        ex.thread.start()
        return {"execution": ex.id, "state": "running", "points": int(len(t)), "duration": float(t[-1] - t[0]),
                "check": report}

    def _progress(self, ex: Execution) -> None:
        msg = {"execution": ex.id, "robot": ex.robot, "state": ex.state, "index": ex.index,
               "points": int(len(ex.t)), "time": time.time()}
        self.d.bus.publish(self.d.keys.execution(ex.id), codec.pack(msg))
        self.d.viz.execution(msg)

    def _run(self, ex: Execution) -> None:
        key = self.d.keys.command(ex.robot)
        wall_start = time.time()
        start = time.monotonic()
        last_progress = 0.0
        self._progress(ex)
        for i in range(len(ex.t)):
            delay = start + ex.t[i] - time.monotonic()
            if delay > 0 and ex.cancel.wait(delay):
                break
            if ex.cancel.is_set():
                break
            point = {"execution": ex.id, "index": i, "t": float(ex.t[i]), "names": ex.names,
                     "positions": ex.X[i].tolist()}
            if ex.V is not None:
                point["velocities"] = ex.V[i].tolist()
            self.d.bus.publish(key, codec.pack(point))
            ex.index = i
            if time.monotonic() - last_progress > PROGRESS_S:
                last_progress = time.monotonic()
                self._progress(ex)
        if ex.cancel.is_set():
            self.d.bus.publish(key, codec.pack({"execution": ex.id, "stop": True}))
            ex.state = "aborted"
        else:
            ex.state = "done"
        self._progress(ex)
        # the robot replays what was actually sent, on wall_time
        self.d.viz.executed(ex.id, ex.robot, ex.names, wall_start + ex.t[:ex.index + 1], ex.X[:ex.index + 1])
        self.d.emit("execution_" + ex.state, execution=ex.id, robot=ex.robot, index=ex.index)

    def cancel(self, msg: dict, key: str) -> dict:
        eid = self.d.keys.chunk(key, 1)
        ex = self.executions.get(eid)
        if ex is None:
            raise NotFound(f"execution {eid!r} does not exist")
        ex.cancel.set()
        if ex.thread is not None:
            ex.thread.join(timeout=2)
        return {"execution": ex.id, "state": ex.state, "index": ex.index}

    def stop_all(self) -> None:
        """Stop every robot first (SIGTERM during an execution)."""
        for ex in list(self.executions.values()):
            if ex.state == "running":
                ex.cancel.set()
        for ex in list(self.executions.values()):
            if ex.thread is not None:
                ex.thread.join(timeout=2)
