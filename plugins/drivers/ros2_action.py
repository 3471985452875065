"""The ``ros2`` driver's ``interface = "action"``: each trajectory goes to a JointTrajectoryController as a
``control_msgs/action/FollowJointTrajectory`` goal, over the action's services as rmw_zenoh maps them
(``<controller>/follow_joint_trajectory/_action/send_goal``, ``get_result``, ``cancel_goal``; types and RIHS01
hashes in :mod:`plugins.drivers.rmw_zenoh`).

* Every trajectory the topic interface would publish (one or two points, stamped 0) is a goal of its own, with
  a fresh goal id. The controller accepts a new goal by preempting the one it runs, and splines from where the
  arm is, so the arm follows the same Hermite curve as with the topic.
* A goal's reply is awaited in Zenoh's thread, never by the streaming loop. A refused goal is counted and said
  once per execution (event ``driver_goal_rejected``); so is a goal that ends *aborted*
  (``driver_goal_aborted``, with the controller's ``error_code`` and ``error_string``), from ``get_result``.
* ``stop`` cancels every goal of the controller (goal id and stamp zero: the action's "cancel all"); a JTC
  holds position on cancel. A goal sent before the stop and accepted after it is cancelled again by its id.
* The graph: the driver's three service clients are ``SC`` liveliness tokens; the controller is *there* while
  an ``SS`` token of its ``send_goal`` service is in the graph.
"""

from __future__ import annotations

import os
import threading
import time

from . import rmw_zenoh as rz

GOAL_REPLY_S = 2.0        # [s] a send_goal or cancel_goal without a reply by then is counted as unanswered
RESULT_WAIT_S = 120.0     # [s] how long a goal's get_result may wait for its end
SAID_MAX = 1024           # (event, execution) pairs remembered as said once
STATUS = {0: "unknown", 1: "accepted", 2: "executing", 3: "canceling", 4: "succeeded", 5: "canceled",
          6: "aborted"}


def uuid_msg(goal_id: bytes):
    import numpy as np
    return rz.typestore().types["unique_identifier_msgs/msg/UUID"](uuid=np.frombuffer(goal_id, dtype=np.uint8))


class FollowJointTrajectory:
    """A client of one controller's FollowJointTrajectory action (module docstring)."""

    def __init__(self, driver, action: str):
        self.d = driver
        self.action = action
        self.services = {role: (name, rz.data_key(driver.domain, name, t), t)
                         for role, (name, t) in rz.action_keys(driver.domain, action).items()}
        self.send_goal_name = self.services["send_goal"][0]
        self._pub = rz.Publication()
        self._lock = threading.Lock()
        self._seq = 0                 # goals sent
        self._stopped_at = 0          # the goal count when the last stop was sent
        self._pending: dict[int, float] = {}     # goal number → when it was sent, until its reply
        self._said: set[tuple] = set()
        self.counts = {"goals": 0, "accepted": 0, "rejected": 0, "unanswered": 0, "succeeded": 0, "canceled": 0,
                       "aborted": 0, "cancels": 0}

    def tokens(self, zid: str, first_id: int) -> list[str]:
        return [rz.entity_token(self.d.domain, zid, 0, first_id + i, "SC", self.d.node, name, t,
                                rz.SUBSCRIBER_QOS)
                for i, (name, _key, t) in enumerate(self.services.values())]

    # ---- requests ----
    def _call(self, role: str, msg, on_reply, timeout: float) -> None:
        name, key, t = self.services[role]
        payload = rz.encode(f"{t}_Request", msg)
        self.d.ctx.query_bytes(key, payload, self._pub.attachment(time.time_ns()), on_reply, timeout)

    def send(self, traj, execution) -> None:
        """One goal: ``traj`` (a JointTrajectory) with the controller's default tolerances."""
        ts = rz.typestore()
        Goal = ts.types[f"{rz.FOLLOW_JOINT_TRAJECTORY}_Goal"]
        Request = ts.types[f"{rz.FOLLOW_JOINT_TRAJECTORY}_SendGoal_Request"]
        MDOF = ts.types["trajectory_msgs/msg/MultiDOFJointTrajectory"]
        Duration = ts.types["builtin_interfaces/msg/Duration"]
        goal = Goal(trajectory=traj, multi_dof_trajectory=MDOF(header=traj.header, joint_names=[], points=[]),
                    path_tolerance=[], component_path_tolerance=[], goal_tolerance=[],
                    component_goal_tolerance=[], goal_time_tolerance=Duration(sec=0, nanosec=0))
        goal_id = os.urandom(16)
        now = time.monotonic()
        with self._lock:
            self._seq += 1
            seq = self._seq
            self.counts["goals"] += 1
            self._pending[seq] = now
            self._sweep(now)

        def on_reply(ok: bool, payload: bytes, attachment) -> None:
            self._on_goal_reply(goal_id, seq, execution, ok, payload)
        self._call("send_goal", Request(goal_id=uuid_msg(goal_id), goal=goal), on_reply, GOAL_REPLY_S)

    def _sweep(self, now: float) -> None:
        """Goals without a reply after GOAL_REPLY_S: unanswered (under the lock)."""
        late = [s for s, t in self._pending.items() if now - t > GOAL_REPLY_S]
        for s in late:
            del self._pending[s]
        self.counts["unanswered"] += len(late)

    def _on_goal_reply(self, goal_id: bytes, seq: int, execution, ok: bool, payload: bytes) -> None:
        with self._lock:
            if self._pending.pop(seq, None) is None:
                return                   # counted unanswered already (or a second reply)
        try:
            reply = rz.decode(f"{rz.FOLLOW_JOINT_TRAJECTORY}_SendGoal_Response", payload) if ok else None
        except Exception:  # noqa: BLE001 - malformed CDR: counted, never fatal
            reply = None
            self.d.counts["malformed"] += 1
        if reply is None or not reply.accepted:
            with self._lock:
                self.counts["rejected"] += 1
            self._say("driver_goal_rejected", execution, controller=self.d.controller,
                      message=f"the controller {self.d.controller} refused a FollowJointTrajectory goal")
            return
        with self._lock:
            self.counts["accepted"] += 1
            stopped_since = self._stopped_at >= seq
        if stopped_since:             # sent before a stop, accepted after it: cancel it by its id
            self._cancel(goal_id)
        Request = rz.typestore().types[f"{rz.FOLLOW_JOINT_TRAJECTORY}_GetResult_Request"]
        self._call("get_result", Request(goal_id=uuid_msg(goal_id)),
                   lambda ok, p, a: self._on_result(execution, ok, p), RESULT_WAIT_S)

    def _on_result(self, execution, ok: bool, payload: bytes) -> None:
        try:
            r = rz.decode(f"{rz.FOLLOW_JOINT_TRAJECTORY}_GetResult_Response", payload) if ok else None
        except Exception:  # noqa: BLE001
            self.d.counts["malformed"] += 1
            return
        if r is None:
            return
        status = STATUS.get(int(r.status), "unknown")
        with self._lock:
            if status in self.counts:
                self.counts[status] += 1
        if status == "aborted":
            self._say("driver_goal_aborted", execution, controller=self.d.controller,
                      error_code=int(r.result.error_code), error_string=str(r.result.error_string)[:512])

    def _say(self, event: str, execution, **fields) -> None:
        with self._lock:
            if (event, execution) in self._said:
                return
            if len(self._said) >= SAID_MAX:          # the executions of long ago
                self._said.clear()
            self._said.add((event, execution))
        self.d.ctx.log.warning("ros2 %s: %s %s", self.action, event, fields)
        self.d.ctx.emit(event, robot=self.d.robot, execution=execution, **fields)

    def stop(self) -> None:
        """Cancel every goal of the controller: it holds position."""
        with self._lock:
            self._stopped_at = self._seq
        self._cancel(bytes(16))

    def _cancel(self, goal_id: bytes) -> None:
        ts = rz.typestore()
        Info, Time = ts.types["action_msgs/msg/GoalInfo"], ts.types["builtin_interfaces/msg/Time"]
        Request = ts.types[f"{rz.CANCEL_GOAL}_Request"]
        with self._lock:
            self.counts["cancels"] += 1
        self._call("cancel_goal", Request(goal_info=Info(goal_id=uuid_msg(goal_id), stamp=Time(sec=0, nanosec=0))),
                   lambda ok, p, a: None, GOAL_REPLY_S)

    def stats(self) -> dict:
        with self._lock:
            self._sweep(time.monotonic())
            return dict(self.counts)
