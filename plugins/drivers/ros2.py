"""The ``ros2`` driver: a robot behind ros2_control, reached over rmw_zenoh (no bridge process, no DDS, no ROS
install). Configured so::

    [robots.panda]
    preset = "panda"
    driver = "ros2"
    [robots.panda.ros2]
    domain_id = 0                          # ROS_DOMAIN_ID
    joint_states = "/joint_states"         # sensor_msgs/msg/JointState in
    controller = "/panda_arm_controller"   # a JointTrajectoryController
    interface = "topic"                    # <controller>/joint_trajectory, or "action":
                                           # <controller>/follow_joint_trajectory (plugins/drivers/ros2_action.py)

and started with ``motiond run --config motiond.toml --connect tcp/<rmw_zenohd host>:7447``.

* The robot's JointState messages become ``robots/<robot>/joint_states`` (recording, the watch, retarget and the
  viewer work unchanged): joints matched by name, names the robot does not have ignored and reported once,
  malformed CDR counted (``info``-style stats in :meth:`Ros2Driver.stats`) and never fatal.
* Each command point of an execution goes to ``<controller>/joint_trajectory`` as a JointTrajectory stamped 0
  ("now"), with positions and velocities and ``time_from_start`` the time since the point before: the controller
  replaces its trajectory with a cubic spline from where it is to the point — what the interpolation contract's
  follower does, so the curve it follows is the Hermite curve the gate checked. Points come ahead of their time
  (``execution.lead`` and ``execution.lookahead``); one that comes while the controller has points it has not
  reached is sent after them (those points at their remaining times, then the new one).
  Points are streamed, not sent whole, so braking, retargets and cancel act on the next point.
  With ``interface = "action"`` each of those trajectories is a FollowJointTrajectory goal instead
  (:mod:`plugins.drivers.ros2_action`).
* ``{stop: true}`` (braking's end, cancel, SIGTERM) sends the empty trajectory (the action: cancels its goals):
  the controller holds position.
* ``execute`` is refused (``unsafe``, reason ``no_controller``) while no subscriber of the controller's topic
  (the action: no server of its ``send_goal``) is in the ROS graph (its liveliness token), naming the
  controller and the domain.
* The daemon is a ROS node (``motiond_<robot>``): its node, its JointState subscription and its JointTrajectory
  publisher are liveliness tokens, so ``ros2 node list`` and ``ros2 topic list -v`` show them.
"""

from __future__ import annotations

import re
import threading
import time

import numpy as np

from daemon.errors import ConfigError

from . import rmw_zenoh as rz

OPTIONS = {"domain_id", "joint_states", "controller", "interface", "node"}
FIRST_POINT_S = 0.02   # [s] an execution's first point, within start_tolerance of the robot, is reached in this
NAME = re.compile(r"^/?[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$")


def ros_name(value, field: str) -> str:
    if not isinstance(value, str) or not NAME.match(value) or len(value) > 256:
        raise ConfigError(f"{field}: {value!r} is not a ROS name (letters, digits, _ and /, starting with a letter)")
    return value


def undeclare_all(entities: list) -> None:
    """Undeclare a driver's tokens and subscriptions (the bus may be closing: what fails is gone already)."""
    for ent in entities:
        try:
            ent.undeclare()
        except Exception:  # noqa: BLE001 - the bus may be closing
            pass
    entities.clear()


class Ros2Driver:
    """A ros2_control robot over rmw_zenoh (module docstring)."""

    def __init__(self, context, robot: str, options: dict):
        unknown = sorted(set(options) - OPTIONS)
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown option; known: {sorted(OPTIONS)}")
        domain = options.get("domain_id", 0)
        if not isinstance(domain, int) or isinstance(domain, bool) or not 0 <= domain <= 232:
            raise ConfigError(f"domain_id: {domain!r} is not a ROS domain id (an integer 0 … 232)")
        interface = options.get("interface", "topic")
        if interface not in ("topic", "action"):
            raise ConfigError(f"interface: {interface!r} is neither 'topic' (<controller>/joint_trajectory) nor "
                              "'action' (<controller>/follow_joint_trajectory)")
        if "controller" not in options:
            raise ConfigError("controller: missing: the JointTrajectoryController's name, e.g. /panda_arm_controller")
        self.ctx, self.robot, self.domain = context, robot, domain
        self.controller = rz.topic_name(ros_name(options["controller"], "controller"))
        self.state_topic = rz.topic_name(ros_name(options.get("joint_states", "/joint_states"), "joint_states"))
        self.node = ros_name(options.get("node", f"motiond_{robot}"), "node").strip("/")
        self.command_topic = f"{self.controller}/joint_trajectory"
        self.action = None
        if interface == "action":
            from .ros2_action import FollowJointTrajectory
            self.action = FollowJointTrajectory(self, f"{self.controller}/follow_joint_trajectory")
        # the controller's entity in the graph: its topic's subscription, or its action's send_goal server
        self._wanted = ("MS", self.command_topic) if self.action is None else ("SS", self.action.send_goal_name)
        self.joints = list(context.robot(robot).joint_names)
        self._pub = rz.Publication()
        self._subscribers: set[str] = set()        # the controller topic's subscription tokens in the graph
        self._lock = threading.Lock()
        self._last_t: tuple[str, float] | None = None   # (execution, t) of the last point sent
        self._queue: list = []                     # (when the controller reaches it [s, monotonic], positions,
                                                   #   velocities) of each point sent it has not reached yet
        self._seen: list[str] | None = None        # the robot's joints its JointState messages name
        self._reported = False
        self._entities: list = []
        self.counts = {"states": 0, "malformed": 0, "trajectories": 0, "stops": 0}

    # ---- lifecycle ----
    def start(self) -> None:
        ctx, zid, d = self.ctx, self.ctx.session_id(), self.domain
        self._entities.append(ctx.token(rz.node_token(d, zid, 0, self.node)))
        self._entities.append(ctx.token(rz.entity_token(d, zid, 0, 1, "MS", self.node, self.state_topic,
                                                        rz.JOINT_STATE, rz.SUBSCRIBER_QOS)))
        if self.action is None:
            self._entities.append(ctx.token(rz.entity_token(d, zid, 0, 2, "MP", self.node, self.command_topic,
                                                            rz.JOINT_TRAJECTORY)))
        else:
            self._entities.extend(ctx.token(k) for k in self.action.tokens(zid, 2))
        self._state_sub = ctx.subscribe_bytes(rz.data_key(d, self.state_topic, rz.JOINT_STATE), self._on_state)
        self._cmd_sub = ctx.subscribe(ctx.keys.command(self.robot), self._on_command)
        pattern = f"@ros2_lv/{d}/**"
        ctx.watch_alive(pattern, self._on_token)
        threading.Thread(target=self._look, args=(pattern,), name=f"ros2-graph-{self.robot}", daemon=True).start()
        ctx.log.info("ros2 driver of %s: %s in, %s out (domain %d)", self.robot, self.state_topic,
                     self.command_topic if self.action is None else self.action.action, d)

    def _look(self, pattern: str) -> None:
        for key in self.ctx.alive(pattern, timeout=2.0):
            self._on_token(key, True)

    def stop(self) -> None:
        undeclare_all(self._entities)

    def unavailable(self) -> str | None:
        with self._lock:
            if self._subscribers:
                return None
        what = (f"no subscriber of {self.command_topic}" if self.action is None
                else f"no server of the action {self.action.action}")
        return (f"robot {self.robot!r} is driven through ROS 2 and {what} is in the graph of domain "
                f"{self.domain}: is the controller {self.controller} loaded and active, and rmw_zenohd reachable?")

    def stats(self) -> dict:
        out = dict(self.counts)
        if self.action is not None:
            out["action"] = self.action.stats()
        return out

    # ---- the graph ----
    def _on_token(self, key: str, alive: bool) -> None:
        e = rz.parse_entity(key)
        if e is None or (e["kind"], e["topic"]) != self._wanted:
            return
        with self._lock:
            (self._subscribers.add if alive else self._subscribers.discard)(key)

    # ---- joint states in ----
    def _on_state(self, payload: bytes, key: str, attachment) -> None:
        try:
            m = rz.decode(rz.JOINT_STATE, payload)
            names, q = list(m.name), np.asarray(m.position, dtype=float)
            v = np.asarray(m.velocity, dtype=float)
        except Exception as e:  # noqa: BLE001 - malformed CDR: counted, never fatal
            self.counts["malformed"] += 1
            if self.counts["malformed"] == 1:
                self.ctx.log.warning("ros2 %s: a malformed JointState (%s: %s); counting the others",
                                     self.state_topic, type(e).__name__, e)
            return
        if len(q) != len(names) or (len(v) and len(v) != len(names)):
            self.counts["malformed"] += 1
            return
        known = [i for i, n in enumerate(names) if n in self.joints]
        if len(known) < len(names) and not self._reported:
            self._reported = True
            other = [n for n in names if n not in self.joints]
            self.ctx.log.warning("ros2 %s: joints %s are not joints of %s: ignored", self.state_topic, other,
                                 self.robot)
            self.ctx.emit("driver_unknown_joints", robot=self.robot, topic=self.state_topic, joints=other[:64])
        if not known:
            return
        self.counts["states"] += 1
        names_k = [names[i] for i in known]
        if self._seen is None or len(names_k) > len(self._seen):
            self._seen = names_k
        s = m.header.stamp
        stamp = s.sec + s.nanosec * 1e-9
        msg = {"t": stamp if stamp > 0 else time.time(), "names": names_k, "positions": q[known].tolist()}
        if len(v):
            msg["velocities"] = v[known].tolist()
        self.ctx.publish(self.ctx.keys.joint_states(self.robot), msg)

    # ---- command points out ----
    def _on_command(self, msg: dict, key: str) -> None:
        names = self._seen or self.joints
        if msg.get("stop"):
            self._last_t = None
            self._queue = []
            self.counts["stops"] += 1
            if self.action is not None:
                self.action.stop()
            else:
                self._send(rz.joint_trajectory(names, []))
            return
        sent = list(msg.get("names") or [])
        cols = [sent.index(n) for n in names if n in sent]
        names = [sent[c] for c in cols]
        q = np.asarray(msg["positions"], dtype=float)[cols]
        v = None if msg.get("velocities") is None else np.asarray(msg["velocities"], dtype=float)[cols]
        t, ex = float(msg.get("t", 0.0)), msg.get("execution")
        last = self._last_t
        now = time.monotonic()
        if last is not None and last[0] == ex and t > last[1]:
            dt = t - last[1]
            # the points sent that the controller has not reached yet: the ones that came ahead of their time
            # (execution.lead and execution.lookahead)
            self._queue = [p for p in self._queue if p[0] - now > 1e-3]
        else:            # an execution's first point: where the robot is (within execution.start_tolerance), at rest
            dt, v = FIRST_POINT_S, np.zeros(len(names))
            self._queue = []
        if self._queue and not msg.get("replace"):
            # the controller replaces its trajectory with a spline through the points it has not reached and
            # this one, each at its remaining time: the arm keeps the Hermite curve the gate checked instead of
            # cutting it short
            end = self._queue[-1][0]
            points = [(e - now, q0, v0) for e, q0, v0 in self._queue] + [(end - now + dt, q, v)]
            self._queue.append((end + dt, q, v))
        else:
            points = [(dt, q, v)]
            self._queue = [(now + dt, q, v)]
        self._last_t = (ex, t)
        self.counts["trajectories"] += 1
        if self.action is not None:
            self.action.send(rz.joint_trajectory(names, points), ex)
        else:
            self._send(rz.joint_trajectory(names, points))

    def _send(self, traj) -> None:
        stamp = time.time_ns()
        self.ctx.publish_bytes(rz.data_key(self.domain, self.command_topic, rz.JOINT_TRAJECTORY),
                               rz.encode(rz.JOINT_TRAJECTORY, traj), self._pub.attachment(stamp))


class Ros2StatePublisher:
    """The ``ros2_publish`` driver: a robot's joint states (a simulated one's, or any robot's) published on a ROS 2
    graph as ``sensor_msgs/msg/JointState`` over rmw_zenoh, for RViz (robot_state_publisher) and ROS tools. It
    commands nothing — a *mirror*, so the robot may be simulated at the same time::

        [robots.panda]
        preset = "panda"
        driver = "ros2_publish"
        [robots.panda.ros2_publish]
        domain_id = 0
        joint_states = "/joint_states"

    The node ``motiond_<robot>_states`` and its publisher are liveliness tokens (``ros2 topic list -v``)."""

    mirror = True
    OPTIONS = {"domain_id", "joint_states", "node"}

    def __init__(self, context, robot: str, options: dict):
        unknown = sorted(set(options) - self.OPTIONS)
        if unknown:
            raise ConfigError(f"{unknown[0]}: unknown option; known: {sorted(self.OPTIONS)}")
        domain = options.get("domain_id", 0)
        if not isinstance(domain, int) or isinstance(domain, bool) or not 0 <= domain <= 232:
            raise ConfigError(f"domain_id: {domain!r} is not a ROS domain id (an integer 0 … 232)")
        self.ctx, self.robot, self.domain = context, robot, domain
        self.topic = rz.topic_name(ros_name(options.get("joint_states", "/joint_states"), "joint_states"))
        self.node = ros_name(options.get("node", f"motiond_{robot}_states"), "node").strip("/")
        self.key = rz.data_key(domain, self.topic, rz.JOINT_STATE)
        self._pub = rz.Publication()
        self._entities: list = []
        self.counts = {"published": 0}

    def start(self) -> None:
        ctx, zid, d = self.ctx, self.ctx.session_id(), self.domain
        self._entities.append(ctx.token(rz.node_token(d, zid, 0, self.node)))
        self._entities.append(ctx.token(rz.entity_token(d, zid, 0, 1, "MP", self.node, self.topic, rz.JOINT_STATE)))
        self._entities.append(ctx.subscribe(ctx.keys.joint_states(self.robot), self._on_state))
        ctx.log.info("ros2_publish of %s: its joint states on %s (domain %d)", self.robot, self.topic, d)

    def _on_state(self, msg: dict, key: str) -> None:
        names, q = msg.get("names"), msg.get("positions")
        if not isinstance(names, list) or not isinstance(q, list) or len(names) != len(q):
            return
        t = msg.get("t") if isinstance(msg.get("t"), (int, float)) else time.time()
        ns = int(t * 1e9)
        v = msg.get("velocities") if isinstance(msg.get("velocities"), list) and len(msg["velocities"]) == len(q) else ()
        self.counts["published"] += 1
        self.ctx.publish_bytes(self.key, rz.encode(rz.JOINT_STATE, rz.joint_state(ns, names, q, v)),
                               self._pub.attachment(time.time_ns()))

    def stop(self) -> None:
        undeclare_all(self._entities)

    def unavailable(self) -> str | None:
        return None

    def stats(self) -> dict:
        return dict(self.counts)
