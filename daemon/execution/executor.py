"""The executor: the execution service's door. It admits a plan (:mod:`.admission`), registers it for scene
changes, certifies its tube and starts its thread (:mod:`.streaming`); cancel, retarget (:mod:`.retargeting`),
the scene's re-check (:mod:`.watching`) and shutdown come through here."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict

import numpy as np

from .. import timing
from ..errors import BadRequest, Conflict, NotFound, Unsafe
from ..store import new_id
from . import admission
from .braking import MAX_BRAKE_S
from .joint_states import JointStates
from .options import KEEP_FINISHED, execution_options
from .outbox import command
from .retargeting import Retargeter
from .state import Execution
from .streaming import run
from .watching import Watch, scene_changed

log = logging.getLogger("motiond.executor")
STOP_MARGIN_S = 0.5   # [s] past the longest brake, for a stop at shutdown
REST_WAIT_S = 1.0     # [s] at most, after the brakes, for the measured states to show every robot at rest


class Executor:
    def __init__(self, daemon):
        self.d = daemon
        self.opts = execution_options(daemon.cfg.execution)
        self.executions: OrderedDict[str, Execution] = OrderedDict()
        self._lock = threading.Lock()
        self.states = JointStates(daemon.bus, daemon.keys, daemon.robots.names(), daemon.cfg.max_payload,
                                  limits_of=self._limits)
        self.watch = Watch(self.states, self.opts)
        self.retargeter = Retargeter(self)

    def _limits(self, name: str) -> dict:
        """joint -> (velocity limit, continuous) of robot ``name``'s joints with a finite velocity limit."""
        try:
            robot = self.d.robots.get(name)
        except Exception:  # noqa: BLE001 - a robot that cannot load is refused where it is used
            return {}
        return {j.name: (j.velocity, j.kind == "continuous") for j in robot.joints if math.isfinite(j.velocity)}

    # ---- the request ----
    def execute(self, msg: dict) -> dict:
        """``execute {plan, target, approach?, obstacles?}``: admitted, registered, certified, started."""
        plan, plan_obstacles = admission.plan_of(self.d, msg)
        target = msg["target"]
        robot = self.d.robots.get(target, "target")
        names, t, X, V, A = admission.arrays_of(robot, plan)
        if msg.get("retime"):
            if isinstance(msg["plan"], str):
                raise BadRequest("retime: a stored plan is timed when it is planned (plan {timing}); retime takes "
                                 "an inline trajectory")
            t, X, V, A = timing.fastest(names, robot.columns(names), t, X, 0.01)
            A = None
        m = admission.motion_of(self, target, robot, names, t, X, V, A, msg.get("approach", False))
        obstacles = plan_obstacles + list(msg.get("obstacles") or [])
        report = admission.checked(self.d, target, m, obstacles)
        continuous = np.array([j.kind == "continuous" for j in robot.joints])
        amax = np.array([j.acceleration for j in robot.joints])
        ex = Execution(new_id("e"), target, m.names, m.t, m.X, m.V, continuous, obstacles, amax=amax)
        ex.source = admission.retarget_source(msg, plan, names, [m.names.index(n) for n in names], t, X,
                                              m.n_approach)
        self._register(ex)
        try:
            # one scene version per execution: a change that landed while it was being checked (and so before
            # it was registered for scene changes) is checked now; later ones reach on_scene_change
            while report["scene_version"] != self.d.scene.version:
                report = admission.checked(self.d, target, m, obstacles, again=report["scene_version"])
            around = self.d.gate_obstacles(target, obstacles)[1]
            ex.tube = self.d.robots.gate(target).tube(m.names, m.t, m.X, m.V, around)
            ex.probe = self.d.robots.gate(target).probe(around)
            if ex.cancel.is_set():
                raise Unsafe(f"plan: {ex.reason}", report=report)
        except Exception:
            with self._lock:
                self.executions.pop(ex.id, None)
            raise
        if isinstance(msg["plan"], str):
            self.d.store.keep_plan(msg["plan"])          # executed plans outlive the retention policy
        ex.thread = threading.Thread(target=run, args=(self, ex), name=f"exec-{ex.id}", daemon=True)
        ex.thread.start()
        if ex.source is not None:
            self.retargeter.follow_goals(ex)
        return {"execution": ex.id, "state": "running", "points": int(len(m.t)), "duration": float(m.t[-1]),
                "check": report}

    def _register(self, ex: Execution) -> None:
        """One running execution per robot; registered before its check is final: from here on every scene
        change re-checks it."""
        with self._lock:
            for e in self.executions.values():
                if e.robot == ex.robot and e.state == "running":
                    raise Conflict(f"target: robot {ex.robot!r} is executing {e.id}; cancel it first")
            self.executions[ex.id] = ex
            self._release_finished()

    def retarget(self, msg: dict, key: str) -> dict:
        """``executions/<id>/retarget``: :meth:`.retargeting.Retargeter.retarget`."""
        return self.retargeter.retarget(msg, key)

    # ---- the scene changed ----
    def on_scene_change(self, version: int, changed: list[str]) -> None:
        """Re-check the remaining points of every running execution (:func:`.watching.scene_changed`)."""
        scene_changed(self.d, list(self.executions.values()), version)

    # ---- cancel, status, shutdown ----
    def _release_finished(self) -> None:
        """Keep the last KEEP_FINISHED finished executions (caller holds the lock)."""
        done = [k for k, e in self.executions.items() if e.state != "running"]
        for k in done[: max(0, len(done) - KEEP_FINISHED)]:
            del self.executions[k]

    def cancel(self, msg: dict, key: str) -> dict:
        eid = self.d.keys.chunk(key, 1)
        ex = self.executions.get(eid)
        if ex is None:
            raise NotFound(f"execution {eid!r} does not exist (or finished long ago)")
        if ex.state == "running":
            ex.abort("cancelled")
        if ex.thread is not None:
            ex.thread.join(timeout=2)
        return {"execution": ex.id, "state": ex.state, "index": max(ex.index, 0)}

    def stop_all(self) -> None:
        """Stop every robot first (SIGTERM during an execution): each brakes to rest along its path within its
        limits (:func:`.braking.brake`) and is sent ``{stop: true}``. This waits for that — the brake's time at the
        limits (at most MAX_BRAKE_S) plus STOP_MARGIN_S — and then until the measured states are at rest (below
        ``execution.start_velocity``, at most REST_WAIT_S more); a robot whose execution thread did not end in
        time is sent ``{stop: true}`` from here."""
        self.retargeter.stop()
        stopped = []
        for ex in list(self.executions.values()):
            if ex.state == "running":
                ex.abort("the daemon is stopping")
                stopped.append(ex)
        deadline = time.monotonic() + MAX_BRAKE_S + STOP_MARGIN_S
        for ex in list(self.executions.values()):
            if ex.thread is not None:
                ex.thread.join(timeout=max(0.0, deadline - time.monotonic()))
                if ex.thread.is_alive():
                    log.error("execution %s did not stop in time: {stop: true} sent to %s", ex.id, ex.robot)
                    command(self.d, ex.robot, {"execution": ex.id, "stop": True})
        rest = time.monotonic() + REST_WAIT_S
        for ex in stopped:
            while time.monotonic() < rest:
                _, qd, _ = self.states.measured(ex.robot, ex.names)
                if qd is None or float(np.nanmax(np.abs(qd), initial=0.0)) <= self.opts["start_velocity"]:
                    break
                time.sleep(0.01)
