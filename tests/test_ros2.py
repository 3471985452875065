"""A robot behind ros2_control, over rmw_zenoh (issue 42.1 and 42.2): the ``ros2`` driver against a stand-in.

The stand-in plays the ROS side with plain zenoh and rosbags' CDR, none of motiond's code: it is a node with a
JointTrajectoryController's subscription (its liveliness token), follows each JointTrajectory like the controller
(a cubic from where it is to the point, over its time_from_start; the empty trajectory holds), and publishes
sensor_msgs/JointState at 100 Hz on rmw_zenoh's data key with the 33-byte attachment."""

import json
import struct
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from daemon import codec
from daemon.client import Client, RemoteError
from tests.conftest import start_daemon
from tests.test_safe_execution import DEFAULT, PANDA, quintic

JS_KEY = "0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
JT_KEY = ("0/panda_arm_controller/joint_trajectory/trajectory_msgs::msg::dds_::JointTrajectory_/"
          "RIHS01_179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e")
NAMES = PANDA + ["panda_finger_joint1", "camera_tilt"]          # camera_tilt: not a panda joint


class StandIn:
    """A ros2_control robot as the ROS graph shows it (module docstring)."""

    def __init__(self, ep, controller=True):
        from rosbags.typesys import Stores, get_typestore
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "connect": {"endpoints": [ep]},
                                                    "scouting": {"multicast": {"enabled": False}}}))
        self.z = zenoh.open(conf)
        zid = str(self.z.info.zid())
        self.q = np.concatenate([DEFAULT, [0.02, 0.0]])
        self.v = np.zeros(len(NAMES))
        self.segment = None                      # (t0, q0, v0, q1, v1, T)
        self.received = []                       # (wall time, joint names, points)
        self.lock = threading.Lock()
        self.publishing = True
        self.tokens = [self.z.liveliness().declare_token(f"@ros2_lv/0/{zid}/0/0/NN/%/%/panda_controllers")]
        if controller:
            self.tokens.append(self.z.liveliness().declare_token(
                f"@ros2_lv/0/{zid}/0/3/MS/%/%/panda_controllers/%panda_arm_controller%joint_trajectory/"
                f"trajectory_msgs::msg::dds_::JointTrajectory_/{JT_KEY.rsplit('/', 1)[1]}/::,10:,:,:,,"))
        self.sub = self.z.declare_subscriber(JT_KEY, self._on_trajectory)
        self.pub = self.z.declare_publisher(JS_KEY)
        self.gid, self.seq = bytes(range(16)), 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _on_trajectory(self, sample):
        m = self.ts.deserialize_cdr(sample.payload.to_bytes(), "trajectory_msgs/msg/JointTrajectory")
        pts = [(p.time_from_start.sec + p.time_from_start.nanosec * 1e-9, np.array(p.positions),
                np.array(p.velocities)) for p in m.points]
        self.follow(list(m.joint_names), pts)

    def follow(self, names, pts):
        """Replace the trajectory as a JTC does: a spline from where the arm is through ``pts`` (the empty
        trajectory holds)."""
        now = time.monotonic()
        with self.lock:
            self._advance_locked(now)
            self.received.append((time.time(), names, pts))
            if not pts:
                self.segment = None              # the empty trajectory: hold where you are
                self.v[:] = 0
                return
            idx = [NAMES.index(n) for n in names]
            knots = [(0.0, self.q.copy(), self.v.copy())]     # a JTC splines from where it is through the points
            for T, q1, v1 in pts:
                Q1, V1 = self.q.copy(), np.zeros(len(NAMES))
                Q1[idx] = q1
                V1[idx] = v1 if len(v1) else 0.0
                knots.append((max(T, knots[-1][0] + 1e-6), Q1, V1))
            self.segment = (now, knots)

    def _advance(self, now):
        with self.lock:
            self._advance_locked(now)

    def _advance_locked(self, now):
        if self.segment is None:
            return
        t0, knots = self.segment
        e = now - t0
        k = 0
        while k + 2 < len(knots) and e >= knots[k + 1][0]:
            k += 1
        (ta, q0, v0), (tb, q1, v1) = knots[k], knots[k + 1]
        T = tb - ta
        s = min(1.0, max(0.0, (e - ta) / T))
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        self.q = h00 * q0 + h10 * T * v0 + h01 * q1 + h11 * T * v1
        d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
        self.v = (d00 * q0 + d10 * T * v0 + d01 * q1 + d11 * T * v1) / T
        if s >= 1.0 and k + 2 >= len(knots):
            self.segment = None
            self.v = v1.copy()

    def _run(self):
        JS = self.ts.types["sensor_msgs/msg/JointState"]
        Header, Time = self.ts.types["std_msgs/msg/Header"], self.ts.types["builtin_interfaces/msg/Time"]
        while not self.stop.wait(0.01):
            self._advance(time.monotonic())
            if not self.publishing:
                continue
            ns = time.time_ns()
            with self.lock:
                q, v = self.q.copy(), self.v.copy()
            msg = JS(header=Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=""), name=NAMES,
                     position=q, velocity=v, effort=np.zeros(0))
            self.seq += 1
            self.pub.put(bytes(self.ts.serialize_cdr(msg, "sensor_msgs/msg/JointState")),
                         attachment=struct.pack("<Qq", self.seq, ns) + b"\x10" + self.gid)

    def close(self):
        self.stop.set()
        self.thread.join()
        for tok in self.tokens:
            tok.undeclare()
        self.z.close()


@pytest.fixture(scope="module")
def ros(tmp_path_factory):
    robots = {"panda": {"preset": "panda", "driver": "ros2",
                        "ros2": {"domain_id": 0, "joint_states": "/joint_states",
                                 "controller": "/panda_arm_controller", "interface": "topic"}}}
    d, ep = start_daemon(tmp_path_factory.mktemp("ros2") / "data", robots=robots)
    c = Client([ep], timeout=20)
    try:
        yield d, c, ep
    finally:
        c.close()
        d.stop()


class Progress:
    """Every execution's progress messages from the moment it is made."""

    def __init__(self, c):
        self.got = []
        self.c = c
        self.sub = c.bus.subscribe("motiond/executions/*", lambda p, k: self.got.append(msgpack.unpackb(p)))

    def final(self, eid, timeout=15):
        deadline = time.time() + timeout
        while time.time() < deadline:
            done = [m for m in self.got if m.get("execution") == eid and m["state"] in ("done", "aborted")]
            if done:
                self.c.bus.unsubscribe(self.sub)
                return done[-1]
            time.sleep(0.05)
        raise AssertionError(f"{eid} did not end")


def start_reach(c, robot, delta: float, duration: float = 2.0, n: int = 101):
    """An execution from where the stand-in is, ``delta`` on joint 1: (its id, its Progress)."""
    with robot.lock:
        start = robot.q[:7].copy()
    t, X, V = quintic(start, start + np.array([delta, 0, 0, 0, 0, 0, 0]), duration, n)
    progress = Progress(c)
    ex = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                            "target": "panda"})["execution"]
    return ex, progress


def refused_without_controller(c) -> str:
    """An execute the driver refuses because its controller is not in the graph: the refusal's message."""
    t, X, V = quintic(DEFAULT, DEFAULT + [0.3, 0, 0, 0, 0, 0, 0], 1.0, 51)
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                           "target": "panda"})
    assert e.value.code == "unsafe" and e.value.payload["reason"] == "no_controller"
    return e.value.message


def test_without_a_controller_in_the_graph_execute_is_refused_naming_it(ros):
    d, c, ep = ros
    events = []
    c.bus.subscribe("motiond/events", lambda p, k: events.append(msgpack.unpackb(p)))
    robot = StandIn(ep, controller=False)
    try:
        time.sleep(0.5)
        # the robot's joints came in, the stranger's joint was left out and said once
        assert [e for e in events if e.get("event") == "driver_unknown_joints" and e["joints"] == ["camera_tilt"]]
        message = refused_without_controller(c)
        assert "/panda_arm_controller/joint_trajectory" in message and "domain 0" in message
    finally:
        robot.close()


def test_a_plan_runs_on_the_ros_robot_and_the_graph_shows_motiond(ros):
    d, c, ep = ros
    states = []
    c.bus.subscribe("motiond/robots/panda/joint_states", lambda p, k: states.append(msgpack.unpackb(p)))
    robot = StandIn(ep)
    try:
        time.sleep(0.6)
        # the JointState messages became motiond's joint states (the stranger's joint left out)
        assert states and states[-1]["names"] == PANDA + ["panda_finger_joint1"]
        # the ROS graph: motiond's node, its subscription and its publisher
        tokens = [str(r.ok.key_expr) for r in robot.z.liveliness().get("@ros2_lv/0/**", timeout=2) if r.ok]
        mine = [k for k in tokens if "/motiond_panda" in k]
        assert any("/NN/" in k for k in mine)
        assert any("/MS/" in k and "%joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a3" in k for k in mine)
        assert any("/MP/" in k and "%panda_arm_controller%joint_trajectory/trajectory_msgs" in k for k in mine)
        goal = DEFAULT + np.array([0.4, -0.2, 0, 0.2, 0, 0, 0])
        t, X, V = quintic(DEFAULT, goal, 1.5, 76)
        progress = Progress(c)
        ex = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                                "target": "panda"})
        assert progress.final(ex["execution"])["state"] == "done"
        with robot.lock:
            assert np.abs(robot.q[:7] - goal).max() < 0.01
            got = list(robot.received)
        # one JointTrajectory per point, positions and velocities, its time_from_start the time since the one
        # before; a point that came execution.lead early while the controller was still on the segment before
        # it follows that segment's end point at its remaining time (the spline keeps the checked curve)
        pts = [p for _, names, p in got if p]
        assert len(pts) == len(t) and all(names[:7] == PANDA for _, names, p in got)
        left = []
        for p, dt_i, x_i, v_i, x_prev in zip(pts[1:], np.diff(t), X[1:], V[1:], X[:-1]):
            last = p[-1]
            assert np.allclose(last[1][:7], x_i, atol=1e-9) and np.allclose(last[2][:7], v_i, atol=1e-9)
            assert abs(last[0] - (p[-2][0] if len(p) > 1 else 0.0) - dt_i) < 1e-6, p
            if len(p) >= 2:
                assert np.allclose(p[-2][1][:7], x_prev, atol=1e-9) and p[0][0] > 0
                left.append(p[-2][0])
        assert sum(len(p) >= 2 for p in pts[1:]) > 0.5 * len(pts), [len(p) for p in pts]
        # the points the controller had not reached yet, at their remaining times: the point before about the
        # driver's first 20 ms (execution.lead keeps the schedule; execution.lookahead, when set, adds its own),
        # more by what the points before were late (a late point shifts the controller's timeline for good);
        # never a runaway
        assert 0.005 < np.median(left) < 0.09 and max(left) < 0.15, left
    finally:
        robot.close()


def test_a_cancel_brakes_then_sends_the_empty_trajectory_and_silence_stops_the_motion(ros):
    d, c, ep = ros
    robot = StandIn(ep)
    try:
        time.sleep(0.5)
        ex, progress = start_reach(c, robot, 0.8)
        time.sleep(0.8)
        c.call(f"executions/{ex}/cancel", {})
        assert progress.final(ex)["state"] == "aborted"
        time.sleep(0.2)
        with robot.lock:
            last = robot.received[-1]
            moving = np.abs(robot.v).max()
        assert last[2] == [] and moving < 1e-9            # the empty trajectory: the controller holds
        # a robot that goes silent: stale, stopped
        ex, progress = start_reach(c, robot, -0.8)
        time.sleep(0.5)
        robot.publishing = False
        end = progress.final(ex)
        assert end["state"] == "aborted" and "stale" in end["reason"]
        with robot.lock:
            assert robot.received[-1][2] == []
    finally:
        robot.close()


POSE_KEY = ("0/spacemouse/pose/geometry_msgs::msg::dds_::PoseStamped_/"
            "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8")


def test_a_pose_device_on_the_ros_graph_is_recorded_as_a_pose_demo(ros):
    """Issue 42: a 6-D pose device publishing geometry_msgs/PoseStamped on a ROS 2 graph (rmw_zenoh) is recorded
    by the ros2_pose input: the poses along a reachable arc become the panda's joints by IK, the header stamps
    are the demo's times, malformed CDR is counted, and the joints reproduce the poses (FK, judged here)."""
    from rosbags.typesys import Stores, get_typestore
    d, c, ep = ros
    ts = get_typestore(Stores.ROS2_JAZZY)
    assert ts.hash_rihs01("geometry_msgs/msg/PoseStamped") == POSE_KEY.rsplit("/", 1)[1]
    PS, Header, Time = (ts.types[n] for n in ("geometry_msgs/msg/PoseStamped", "std_msgs/msg/Header",
                                              "builtin_interfaces/msg/Time"))
    Pose, Point, Quat = (ts.types[n] for n in ("geometry_msgs/msg/Pose", "geometry_msgs/msg/Point",
                                               "geometry_msgs/msg/Quaternion"))
    conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "connect": {"endpoints": [ep]},
                                                "scouting": {"multicast": {"enabled": False}}}))
    z = zenoh.open(conf)
    try:
        started = c.call("record/start", {"robot": "panda", "input": "ros2_pose", "topic": "/spacemouse/pose",
                                          "label": "arc"})
        assert started["topic"] == POSE_KEY
        time.sleep(0.5)
        pub = z.declare_publisher(POSE_KEY)
        t0 = 1_700_000_000 * 10**9
        points = []
        for k in range(40):
            p = [0.45, -0.1 + 0.005 * k, 0.45]
            points.append(p)
            ns = t0 + k * 20_000_000
            msg = PS(header=Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="panda_link0"),
                     pose=Pose(position=Point(x=p[0], y=p[1], z=p[2]), orientation=Quat(x=1.0, y=0.0, z=0.0, w=0.0)))
            pub.put(bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped")))
            if k == 20:
                pub.put(b"\x00\x01junk")
            time.sleep(0.01)
        time.sleep(0.5)
        stopped = c.call("record/stop", {"session": started["session"]}, timeout=60)
    finally:
        z.close()
    demo = c.call("demos/get", {"id": stopped["demo"]["id"]})
    t = np.asarray(codec.decode_arrays(demo)["t"])
    assert len(t) == 40 and np.allclose(np.diff(t), 0.02, atol=1e-6), t[:5]
    assert demo["meta"]["ros2_frame_id"] == "panda_link0", demo["meta"]
    assert stopped["demo"]["received"] == 40 and stopped["demo"]["rejected"] == 1, stopped   # the junk, counted
    X = np.asarray(codec.decode_arrays(demo)["positions"])
    robot = d.robots.get("panda")
    P, _ = robot.fk(robot.to_q(demo["joint_names"], X))
    assert np.abs(P - np.array(points)).max() < 0.01               # the demo is smoothed as it is stored
    path = codec.decode_arrays(demo["meta"]["pose_path"])
    np.testing.assert_allclose(np.asarray(path["positions"]), points, atol=1e-12)   # the poses as published


def test_malformed_cdr_is_counted_never_fatal(ros):
    d, c, ep = ros
    robot = StandIn(ep)
    try:
        drv = d.drivers["panda"]
        before = drv.stats()["malformed"]
        for junk in (b"", b"\x00\x01\x00\x00garbage", b"\xff" * 64):
            robot.z.put(JS_KEY, junk)
        time.sleep(0.4)
        assert drv.stats()["malformed"] >= before + 3
        assert drv.stats()["states"] > 0 and c.call("info")["protocol"] == 1
    finally:
        robot.close()


def test_a_bad_driver_table_is_refused_at_start_naming_the_key(tmp_path):
    from daemon.errors import StartError
    for table, words in [({"controller": "/c", "interface": "actions"}, "interface: 'actions' is neither"),
                         ({"controler": "/c"}, "controler: unknown option"),
                         ({"controller": "/c", "domain_id": 999}, "domain_id: 999"),
                         ({}, "controller: missing")]:
        with pytest.raises(StartError) as e:
            start_daemon(tmp_path / "d", robots={"panda": {"preset": "panda", "driver": "ros2", "ros2": table}})
        assert words in str(e.value) and "robots.panda.ros2" in str(e.value), str(e.value)
    with pytest.raises(StartError) as e:
        start_daemon(tmp_path / "d", robots={"panda": {"preset": "panda", "driver": "ros3"}})
    assert "unknown driver 'ros3'" in str(e.value)


def test_a_simulated_robots_joint_states_are_published_on_the_ros_graph_for_rviz(tmp_path):
    """Issue 42: RViz could not show a simulated robot. The ros2_publish driver (a mirror: it commands nothing,
    so the robot may be simulated) publishes its joint states as sensor_msgs/JointState CDR on rmw_zenoh's key,
    with its node and publisher in the graph; read here with plain zenoh and rosbags."""
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    robots = {"panda": {"preset": "panda", "driver": "ros2_publish", "ros2_publish": {"domain_id": 0}}}
    d, ep = start_daemon(tmp_path / "data", robots=robots, simulate=["panda"], sim_rate=100.0)
    got, tokens = [], []
    conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "connect": {"endpoints": [ep]},
                                                "scouting": {"multicast": {"enabled": False}}}))
    z = zenoh.open(conf)
    try:
        sub = z.declare_subscriber(JS_KEY, lambda s: got.append((ts.deserialize_cdr(s.payload.to_bytes(),
                                                                                     "sensor_msgs/msg/JointState"),
                                                                  s.attachment)))
        time.sleep(1.0)
        for reply in z.liveliness().get("@ros2_lv/0/**", timeout=2.0):
            tokens.append(str(reply.ok.key_expr))
        sub.undeclare()
    finally:
        z.close()
        state = d.simulators["panda"].state()
        d.stop()
    assert len(got) > 30, len(got)                                     # ~100 Hz for a second
    msg, att = got[-1]
    assert list(msg.name)[:7] == PANDA and np.allclose(msg.position[:7], state["positions"][:7], atol=1e-6)
    assert att is not None and len(att.to_bytes()) == 33               # rmw_zenoh's attachment
    assert any("/MP/" in k and "%joint_states" in k and "motiond_panda_states" in k for k in tokens), tokens
    assert any("/NN/" in k and k.endswith("motiond_panda_states") for k in tokens), tokens
