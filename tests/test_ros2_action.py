"""Issue 42.1: the ``ros2`` driver with ``interface = "action"``: control_msgs/action/FollowJointTrajectory as
rmw_zenoh maps actions (send_goal / get_result / cancel_goal services over Zenoh queries).

The keys' RIHS01 hashes are checked against numbers motiond did not compute: example_interfaces' Fibonacci
action and action_msgs' CancelGoal as published for Jazzy's rmw_zenoh, and control_msgs' FollowJointTrajectory
hashes as rosidl generated them into control_msgs' C headers. The stand-in action server below uses those
literal keys (plain zenoh; the CDR types from rosbags) and behaves as a JointTrajectoryController's: a new goal
preempts the running one (its result: canceled), a cancel holds position, a goal that ends reports succeeded."""

import threading
import time

import numpy as np
import pytest

from daemon.client import Client
from plugins.drivers import rmw_zenoh as rz
from tests.conftest import start_daemon
from tests.test_ros2 import Progress, StandIn, refused_without_controller, start_reach
from tests.test_safe_execution import DEFAULT, PANDA, quintic

ACTION = "0/panda_arm_controller/follow_joint_trajectory/_action"
SEND_GOAL = (f"{ACTION}/send_goal/control_msgs::action::dds_::FollowJointTrajectory_SendGoal_/"
             "RIHS01_b13789dddc325a7a962825c45e28c77d37237ec129dd0c34dc5994562938c57f")
GET_RESULT = (f"{ACTION}/get_result/control_msgs::action::dds_::FollowJointTrajectory_GetResult_/"
              "RIHS01_e3ceb38e3e1867c8dc0f46014df26e90eb93422f27e9e97f936e07f94be4bc8b")
CANCEL_GOAL = (f"{ACTION}/cancel_goal/action_msgs::srv::dds_::CancelGoal_/"
               "RIHS01_573d8b0a534451d7bc2ac8c5ffde8ac14b8593b7001175d0cd6516dcbeb8689a")
FJT = "control_msgs/action/FollowJointTrajectory"


def test_service_and_action_hashes_are_the_ones_ros_2_nodes_use():
    """Published Jazzy keys of example_interfaces/action/Fibonacci's services (an action of another package,
    so the derivation is checked, not one answer), action_msgs' CancelGoal, and control_msgs' own generated
    FollowJointTrajectory hashes. rosbags' ServiceEventInfo (client_gid as char[16]) gives none of them."""
    ts = rz.typestore()
    rz.register(ts, rz.action_types("example_interfaces/action/Fibonacci", "int32 order\n", "int32[] sequence\n",
                                    "int32[] sequence\n"))
    keys = {role: rz.data_key(0, name, t) for role, (name, t) in
            rz.action_keys(0, "/fibonacci", "example_interfaces/action/Fibonacci").items()}
    assert keys["send_goal"] == ("0/fibonacci/_action/send_goal/example_interfaces::action::dds_::Fibonacci_SendGoal_/"
                                 "RIHS01_d1a57fb2a4afe8c21e34fb10db206f16ce6729b28531141472df92277c55b557")
    assert keys["get_result"].endswith("Fibonacci_GetResult_/RIHS01_1b0de0d5d29dc955d92f546706568428632771db13ec84c15ec1c1a59f424a57")
    assert keys["cancel_goal"] == ("0/fibonacci/_action/cancel_goal/action_msgs::srv::dds_::CancelGoal_/"
                                   "RIHS01_573d8b0a534451d7bc2ac8c5ffde8ac14b8593b7001175d0cd6516dcbeb8689a")
    assert rz.type_hash("example_interfaces/action/Fibonacci_FeedbackMessage") == \
        "RIHS01_c1de71afd52e49a89c53d8262366884185bc0a02f78ce051c4e46b0a7fe59bb2"
    assert rz.type_hash("service_msgs/msg/ServiceEventInfo") == \
        "RIHS01_41bcbbe07a75c9b52bc96bfd5c24d7f0fc0a08c0cb7921b3373c5732345a6f45"
    mine = {role: rz.data_key(0, name, t) for role, (name, t) in
            rz.action_keys(0, "/panda_arm_controller/follow_joint_trajectory").items()}
    assert mine == {"send_goal": SEND_GOAL, "get_result": GET_RESULT, "cancel_goal": CANCEL_GOAL}
    assert rz.type_hash(f"{FJT}_SendGoal_Request").startswith("RIHS01_179c93691f1f6d1d11")
    assert rz.type_hash(f"{FJT}_GetResult_Response").startswith("RIHS01_08eefbaa146ce02ba4")
    assert rz.type_hash(f"{FJT}_FeedbackMessage").startswith("RIHS01_80398fcb9674a79081")


class ActionStandIn(StandIn):
    """A JointTrajectoryController's FollowJointTrajectory server as the ROS graph shows it (module docstring)."""

    def __init__(self, ep, accept=True):
        super().__init__(ep, controller=False)
        self.accept = accept
        self.goals = []                       # (goal id, names, points) in the order accepted
        self.active = None                    # the running goal's id
        self.status = {}                      # goal id → 4 succeeded, 5 canceled, 6 aborted
        self.waiting = {}                     # goal id → get_result queries waiting for its end
        self.cancels = []
        zid = str(self.z.info.zid())
        for i, (key, kind) in enumerate([(SEND_GOAL, "SendGoal_"), (GET_RESULT, "GetResult_")]):
            name = key.split("/", 1)[1].rsplit("/", 2)[0]
            self.tokens.append(self.z.liveliness().declare_token(
                f"@ros2_lv/0/{zid}/0/{10 + i}/SS/%/%/panda_controllers/%{name.replace('/', '%')}/"
                f"control_msgs::action::dds_::FollowJointTrajectory_{kind}/{key.rsplit('/', 1)[1]}/::,10:,:,:,,"))
        self.queryables = [self.z.declare_queryable(SEND_GOAL, self._on_send_goal, complete=True),
                           self.z.declare_queryable(GET_RESULT, self._on_get_result, complete=True),
                           self.z.declare_queryable(CANCEL_GOAL, self._on_cancel, complete=True)]
        self.watch = threading.Thread(target=self._watch_end, daemon=True)
        self.watch.start()

    def _reply(self, query, msgtype, msg):
        query.reply(query.key_expr, bytes(rz.typestore().serialize_cdr(msg, msgtype)))

    def _finish(self, goal_id, status):
        self.status[goal_id] = status
        for q in self.waiting.pop(goal_id, []):
            self._result(q, goal_id)

    def _result(self, query, goal_id):
        ts = rz.typestore()
        Result = ts.types[f"{FJT}_Result"]
        self._reply(query, f"{FJT}_GetResult_Response", ts.types[f"{FJT}_GetResult_Response"](
            status=self.status[goal_id], result=Result(error_code=0, error_string="")))

    def _on_send_goal(self, query):
        ts = rz.typestore()
        req = ts.deserialize_cdr(query.payload.to_bytes(), f"{FJT}_SendGoal_Request")
        gid = bytes(req.goal_id.uuid)
        Time = ts.types["builtin_interfaces/msg/Time"]
        Response = ts.types[f"{FJT}_SendGoal_Response"]
        if not self.accept:
            self._reply(query, f"{FJT}_SendGoal_Response", Response(accepted=False, stamp=Time(sec=0, nanosec=0)))
            return
        traj = req.goal.trajectory
        pts = [(p.time_from_start.sec + p.time_from_start.nanosec * 1e-9, np.array(p.positions),
                np.array(p.velocities)) for p in traj.points]
        with self.lock:
            if self.active is not None:
                self._finish(self.active, 5)            # preempted by the new goal
            self.active = gid
            self.goals.append((gid, list(traj.joint_names), pts))
        self.follow(list(traj.joint_names), pts)
        ns = time.time_ns()
        self._reply(query, f"{FJT}_SendGoal_Response",
                    Response(accepted=True, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9)))

    def _on_get_result(self, query):
        gid = bytes(rz.typestore().deserialize_cdr(query.payload.to_bytes(), f"{FJT}_GetResult_Request").goal_id.uuid)
        with self.lock:
            if gid in self.status:
                self._result(query, gid)
            else:
                self.waiting.setdefault(gid, []).append(query)

    def _on_cancel(self, query):
        ts = rz.typestore()
        req = ts.deserialize_cdr(query.payload.to_bytes(), f"{rz.CANCEL_GOAL}_Request")
        gid = bytes(req.goal_info.goal_id.uuid)
        with self.lock:
            self.cancels.append(gid)
            hit = self.active is not None and gid in (bytes(16), self.active)
            if hit:
                self._finish(self.active, 5)
                self.active = None
                self.segment = None                     # a JTC holds position on cancel
                self.v[:] = 0
        Response = ts.types[f"{rz.CANCEL_GOAL}_Response"]
        self._reply(query, f"{rz.CANCEL_GOAL}_Response", Response(return_code=0 if hit else 2, goals_canceling=[]))

    def _watch_end(self):
        while not self.stop.wait(0.01):
            with self.lock:
                if self.active is not None and self.segment is None:
                    self._finish(self.active, 4)
                    self.active = None

    def close(self):
        for q in self.queryables:
            q.undeclare()
        super().close()


@pytest.fixture(scope="module")
def ros_action(tmp_path_factory):
    robots = {"panda": {"preset": "panda", "driver": "ros2",
                        "ros2": {"domain_id": 0, "controller": "/panda_arm_controller", "interface": "action"}}}
    d, ep = start_daemon(tmp_path_factory.mktemp("ros2a") / "data", robots=robots)
    c = Client([ep], timeout=20)
    try:
        yield d, c, ep
    finally:
        c.close()
        d.stop()


def test_without_the_action_server_execute_is_refused_naming_it(ros_action):
    d, c, ep = ros_action
    robot = StandIn(ep, controller=True)           # the topic's subscriber is there, the action's server is not
    try:
        time.sleep(0.5)
        message = refused_without_controller(c)
        assert "/panda_arm_controller/follow_joint_trajectory" in message, message
    finally:
        robot.close()


def test_a_plan_runs_as_goals_and_a_cancel_cancels_them_and_the_arm_holds(ros_action):
    d, c, ep = ros_action
    robot = ActionStandIn(ep)
    try:
        time.sleep(0.6)
        tokens = [str(r.ok.key_expr) for r in robot.z.liveliness().get("@ros2_lv/0/**", timeout=2) if r.ok]
        clients = [k for k in tokens if "/motiond_panda/" in k and "/SC/" in k]
        assert len(clients) == 3 and any(SEND_GOAL.rsplit("/", 1)[1] in k for k in clients), clients
        goal = DEFAULT + np.array([0.4, -0.2, 0, 0.2, 0, 0, 0])
        t, X, V = quintic(DEFAULT, goal, 1.5, 76)
        progress = Progress(c)
        ex = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                                "target": "panda"})
        assert progress.final(ex["execution"])["state"] == "done"
        time.sleep(0.3)
        with robot.lock:
            assert np.abs(robot.q[:7] - goal).max() < 0.01
            goals = list(robot.goals)
            status = dict(robot.status)
        # one goal per point, each the point's positions and velocities (after the current segment's end when it
        # came early), the goals before the last preempted (5) — or, once in a while under a loaded suite, reached
        # (4) just before the next came (a clean-clone run had one of 75) — none aborted, the last succeeded
        assert len(goals) == len(t)
        for (gid, names, p), x_i, v_i in zip(goals[1:], X[1:], V[1:]):
            assert names[:7] == PANDA
            assert np.allclose(p[-1][1][:7], x_i, atol=1e-9) and np.allclose(p[-1][2][:7], v_i, atol=1e-9)
        before = [status[g[0]] for g in goals[:-1]]
        assert set(before) <= {4, 5} and before.count(5) >= 0.9 * len(before), before
        assert status[goals[-1][0]] == 4
        stats = d.drivers["panda"].stats()["action"]
        assert stats["accepted"] >= len(t) and stats["rejected"] == 0 and stats["succeeded"] >= 1, stats
        # a cancel: the brake's goals, then every goal cancelled; the arm holds
        ex, progress = start_reach(c, robot, 0.8)
        time.sleep(0.8)
        c.call(f"executions/{ex}/cancel", {})
        assert progress.final(ex)["state"] == "aborted"
        time.sleep(0.3)
        with robot.lock:
            assert robot.cancels and robot.cancels[0] == bytes(16)        # cancel all: goal id and stamp zero
            assert robot.active is None and np.abs(robot.v).max() < 1e-9
            held = robot.q[:7].copy()
        time.sleep(0.2)
        with robot.lock:
            assert np.abs(robot.q[:7] - held).max() < 1e-12
    finally:
        robot.close()


def test_a_refused_goal_is_counted_and_said_once_and_the_watch_stops_the_motion(ros_action):
    import msgpack
    d, c, ep = ros_action
    events = []
    c.bus.subscribe("motiond/events", lambda p, k: events.append(msgpack.unpackb(p)))
    robot = ActionStandIn(ep, accept=False)
    try:
        time.sleep(0.6)
        ex, progress = start_reach(c, robot, 0.8)
        end = progress.final(ex)
        assert end["state"] == "aborted", end             # the arm never followed: the watch stopped it
        said = [e for e in events if e.get("event") == "driver_goal_rejected" and e.get("execution") == ex]
        assert len(said) == 1 and "/panda_arm_controller" in said[0]["message"], said
        assert d.drivers["panda"].stats()["action"]["rejected"] >= 2
    finally:
        robot.close()

