"""Record → learn → plan → execute over Zenoh, with the kinematic simulator."""

import os
import re
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest

from daemon import codec, schemas
from daemon.client import Client, RemoteError
from daemon.codec import as_array
from tests.conftest import client_when_up, endpoint, start_daemon

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])


@pytest.fixture
def sim(tmp_path):
    d, ep = start_daemon(tmp_path / "data", simulate=["panda"], sim_rate=100.0)
    try:
        with Client([ep], timeout=30) as c:
            yield d, c
    finally:
        d.stop()


def arr(v):
    return as_array(v, "x", finite=False)


def wait_for(pred, timeout=10.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_record_from_the_simulators_joint_states(sim):
    d, c = sim
    s = c.call("record/start", {"robot": "panda", "input": "joint", "label": "nudge"})
    assert schemas.errors("RecordStartReply", s) == []
    time.sleep(0.2)
    target = (DEFAULT + 0.3).tolist()
    # someone moves the arm (a bus command no longer reaches a simulated robot: the executor's points come
    # in-process, tests/test_hostile.py), here through the simulator itself
    d.simulators["panda"]._on_command({"names": PANDA, "positions": target}, "hand")
    time.sleep(1.0)
    r = c.call("record/stop", {"session": s["session"], "smoothing": "none"})
    assert schemas.errors("RecordStopReply", r) == []
    assert r["demo"]["samples"] >= 80 and r["demo"]["rejected"] == 0
    demo = c.call("demos/get", {"id": r["demo"]["id"]})
    q = arr(demo["positions"])
    i = demo["joint_names"].index("panda_joint1")
    assert q[0, i] == pytest.approx(0, abs=1e-6) and q[-1, i] == pytest.approx(0.3, abs=1e-6)
    with pytest.raises(RemoteError) as e:
        c.call("record/stop", {"session": s["session"]})
    assert e.value.code == "not_found"


def test_record_from_a_pose_stream_through_ik(sim):
    d, c = sim
    robot = d.robots.get("panda")
    lam = np.linspace(0, 1, 100)[:, None]
    X = DEFAULT + 0.3 * np.sin(np.pi * lam) * np.array([1, 0.5, 0, 0.4, 0, -0.3, 0])
    P, R = robot.fk(robot.to_q(PANDA, X), "panda_hand_tcp")
    from daemon.ik import matrix_to_quat_xyzw
    O = matrix_to_quat_xyzw(R)
    s = c.call("record/start", {"robot": "panda", "input": "pose", "source": "vr"})
    time.sleep(0.2)
    t0 = time.time()
    for i in range(len(P)):
        c.bus.publish("motiond/inputs/vr/pose", codec.pack({"t": t0 + 0.02 * i, "position": P[i].tolist(),
                                                            "orientation": O[i].tolist()}))
        if i == 50:  # one pose far out of reach
            c.bus.publish("motiond/inputs/vr/pose", codec.pack({"t": t0 + 0.02 * i + 0.01, "position": [3.0, 0, 0],
                                                                "orientation": [1, 0, 0, 0]}))
        time.sleep(0.004)
    time.sleep(0.2)
    r = c.call("record/stop", {"session": s["session"], "smoothing": "none"})
    assert r["demo"]["unreachable"] == 1 and r["demo"]["samples"] == len(P)
    demo = c.call("demos/get", {"id": r["demo"]["id"]})
    unreachable = demo["meta"]["unreachable"]
    assert len(unreachable) == 1 and unreachable[0]["position_error"] > 1.0
    names, q = demo["joint_names"], arr(demo["positions"])
    P2, R2 = robot.fk(robot.to_q(names, q), "panda_hand_tcp")
    assert np.abs(P2 - P).max() < 1e-3
    ang = np.arccos(np.clip((np.trace(np.einsum("tij,tkj->tik", R2, R), axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert np.degrees(ang).max() < 0.5
    assert arr(demo["meta"]["pose_path"]["positions"]).shape == (len(P) + 1, 3)


def test_two_recordings_on_different_robots_and_cancel(sim):
    d, c = sim
    a = c.call("record/start", {"robot": "panda", "input": "joint"})
    b = c.call("record/start", {"robot": "ur5", "input": "joint"})
    with pytest.raises(RemoteError) as e:
        c.call("record/start", {"robot": "panda", "input": "joint"})
    assert e.value.code == "conflict"
    assert c.call("record/cancel", {"session": b["session"]})["cancelled"]
    time.sleep(0.3)
    assert c.call("record/stop", {"session": a["session"]})["demo"]["samples"] >= 2
    with pytest.raises(RemoteError) as e:
        c.call("record/start", {"robot": "panda", "input": "telepathy"})
    assert e.value.code == "bad_request" and "unknown input" in e.value.message


def test_smoothing_methods(sim):
    from daemon.smoothing import options, smooth
    t = np.linspace(0, 2, 101)
    y = np.stack([np.sin(t), np.cos(t)], 1)
    noisy = y + np.random.default_rng(0).normal(0, 0.01, y.shape)
    for method in ("resample", "spline", "lowpass"):
        tt, yy, rep = smooth(t, noisy, options({"method": method, "trim": False}))
        ref = np.stack([np.sin(tt), np.cos(tt)], 1)
        assert np.sqrt(((yy - ref) ** 2).mean()) < (0.012 if method == "resample" else 0.0095), method  # noise 0.01
    still = np.r_[np.zeros((20, 2)), y, np.tile(y[-1], (20, 1))]
    ts = np.linspace(0, 2.8, len(still))
    tt, _, rep = smooth(ts, still, options({"method": "none", "trim": True}))
    assert rep["trimmed"][0] >= 18 and rep["trimmed"][1] >= 18
    with pytest.raises(Exception, match="smoothing.method"):
        options({"method": "magic"})


def test_execute_follows_the_plan_and_unsafe_is_refused(sim):
    d, c = sim
    t = np.linspace(0, 1.0, 51)
    x = t / t[-1]
    q = DEFAULT + np.outer(10 * x**3 - 15 * x**4 + 6 * x**5, [0.4, 0.2, 0, 0.2, 0, 0, 0])
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": q})["id"]
    c.call("learn", {"learner": "dmp", "demos": [demo]})
    start = (DEFAULT + 0.05).tolist()
    plan = c.call("plan", {"start": start, "goal": (q[-1] - 0.1).tolist(), "goal_tolerance": 1e-3})
    assert plan["check"]["ok"]
    events = []
    done = threading.Event()

    def on(payload, key):
        m = msgpack.unpackb(payload)
        events.append(m)
        if m["state"] in ("done", "aborted"):
            done.set()
    c.bus.subscribe("motiond/executions/*", on)
    time.sleep(0.2)
    # the simulator starts at its default configuration; put it where the plan starts
    d.simulators["panda"].set_state(PANDA, start)
    time.sleep(0.1)                       # the executor starts from the measured joint states
    ex = c.call("execute", {"plan": plan["id"], "target": "panda"})
    assert schemas.errors("ExecuteReply", ex) == []
    assert done.wait(15) and events[-1]["state"] == "done"
    assert all(schemas.errors("ExecutionProgress", e) == [] for e in events)
    end = arr(plan["positions"])[-1]
    assert wait_for(lambda: np.abs(d.simulators["panda"].state()["positions"][:7] - end).max() < 0.01)

    here = d.simulators["panda"].state()["positions"][:7]
    bad = {"joint_names": PANDA, "t": [0.0, 0.5], "positions": [here.tolist(), (here + [4, 0, 0, 0, 0, 0, 0]).tolist()]}
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": bad, "target": "panda"})
    assert e.value.code == "unsafe" and not e.value.payload["report"]["ok"]
    assert schemas.errors("Error", e.value.payload) == []


def test_cancel_and_stop_during_execution_stop_the_robot(tmp_path):
    d, ep = start_daemon(tmp_path / "data", simulate=["panda"], sim_rate=100.0)
    commands = []
    try:
        with Client([ep], timeout=30) as c:
            c.bus.subscribe("motiond/robots/panda/command", lambda p, k: commands.append(msgpack.unpackb(p)))
            time.sleep(0.2)
            t = np.linspace(0, 5, 251)
            slow = {"joint_names": PANDA, "t": t, "positions": DEFAULT + np.outer(t / 5, [0.5, 0, 0, 0, 0, 0, 0])}
            ex = c.call("execute", {"plan": slow, "target": "panda"})["execution"]
            time.sleep(0.3)
            r = c.call(f"executions/{ex}/cancel")
            assert r["state"] == "aborted" and 0 < r["index"] < 250
            assert wait_for(lambda: any(m.get("stop") for m in commands))
            commands.clear()
            # the robot stopped part-way: the same plan again needs an approach back to its start
            ex = c.call("execute", {"plan": slow, "target": "panda", "approach": True})
            assert ex["check"]["start"]["approach"] > 0
            time.sleep(0.3)
            d.stop()   # what SIGTERM does
            assert any(m.get("stop") for m in commands)
    finally:
        d.stop()


def test_kill_9_mid_recording_loses_at_most_100_ms(tmp_path):
    ep = endpoint()
    data = tmp_path / "data"
    cmd = [sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir", str(data), "--rerun", "off"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with client_when_up(ep) as c:
            c.call("record/start", {"robot": "ur5", "input": "joint"})
            names = ["shoulder_pan_joint"]
            stop = threading.Event()

            def publish():
                while not stop.is_set():
                    c.bus.publish("motiond/robots/ur5/joint_states",
                                  codec.pack({"t": time.time(), "names": names, "positions": [time.time() % 1]}))
                    time.sleep(0.005)
            th = threading.Thread(target=publish)
            th.start()
            time.sleep(1.0)
            killed_at = time.time()
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
            stop.set()
            th.join()
    finally:
        if proc.poll() is None:
            proc.kill()
    d, ep2 = start_daemon(data)
    try:
        with Client([ep2]) as c:
            demos = c.call("demos/list")["demos"]
            assert len(demos) == 1 and demos[0]["incomplete"]
            demo = c.call("demos/get", {"id": demos[0]["id"]})
            last = arr(demo["meta"]["raw"]["t"])[-1]
            assert killed_at - last <= 0.1, killed_at - last
    finally:
        d.stop()



def test_record_a_joint_group_and_plan_it(sim):
    """A recorded panda demo carried the finger joint into every model and goal. record/start takes ``joints``:
    a group of the robot's SRDF (robots/<r>/describe lists them) or a list of names; the demo holds exactly
    those, and its model plans and executes the arm with the finger where it is."""
    d, c = sim
    groups = c.call("robots/panda/describe")["groups"]
    assert groups["arm"] == PANDA and groups["hand"] == ["panda_finger_joint1"]
    for bad, field in (("legs", "joints: 'legs' is not a group"), (["panda_joint1", "elbow"], "joints: ['elbow']")):
        with pytest.raises(RemoteError, match=r"^bad_request: " + re.escape(field)):
            c.call("record/start", {"robot": "panda", "input": "joint", "joints": bad})
    with pytest.raises(RemoteError, match=r"^bad_request: joints: the pose input"):
        c.call("record/start", {"robot": "panda", "input": "pose", "joints": "arm"})
    s = c.call("record/start", {"robot": "panda", "input": "joint", "joints": "arm"})
    time.sleep(0.2)
    target = (DEFAULT + 0.2).tolist()
    d.simulators["panda"]._on_command({"names": PANDA, "positions": target}, "hand")
    time.sleep(1.0)
    r = c.call("record/stop", {"session": s["session"], "smoothing": "none"})
    demo = c.call("demos/get", {"id": r["demo"]["id"]})
    assert demo["joint_names"] == PANDA                       # not the finger
    model = c.call("learn", {"learner": "dmp", "demos": [demo["id"]]})["model"]
    assert model["joint_names"] == PANDA
    plan = c.call("plan", {"model": model["id"], "start": target, "goal": DEFAULT.tolist(), "duration": 6.0})
    assert plan["check"]["ok"] and plan["joint_names"] == PANDA


def test_a_late_simulator_step_moves_the_arm_by_the_time_that_passed(sim):
    """The kinematic robot moves in real time and stamps each state when it holds: a loop held up by the
    machine (here: the simulator's lock taken from outside, 7 ms every 30 ms and 25 ms every 300 ms) neither
    publishes a state that moved a full period in the few milliseconds since the last stamp (the realtime
    retarget test once saw the arm "jump" at 2× its velocity limit that way) nor falls behind the clock."""
    d, c = sim
    sim_ = d.simulators["panda"]
    sim_.set_state(PANDA, list(DEFAULT))
    rows, stop = [], threading.Event()

    def state(payload, key):
        m = msgpack.unpackb(payload)
        rows.append((m["t"], m["positions"][0]))

    def hold_up():
        k = 0
        while not stop.is_set():
            with sim_.lock:
                time.sleep(0.025 if k % 10 == 9 else 0.007)
            k += 1
            time.sleep(0.023)

    sub = c.bus.subscribe("motiond/robots/panda/joint_states", state)
    noise = threading.Thread(target=hold_up, daemon=True)
    noise.start()
    try:
        time.sleep(0.2)
        sim_._on_command({"names": PANDA[:1], "positions": [2.0]}, "hand")     # joint 1 at its 2.175 rad/s, 0.92 s
        assert wait_for(lambda: rows and rows[-1][1] == 2.0, timeout=5)
        time.sleep(0.1)
    finally:
        stop.set()
        noise.join()
        c.bus.unsubscribe(sub)
    t, q = np.array(rows).T
    vmax = d.robots.get("panda").joints[0].velocity
    h = np.diff(t)
    assert (np.abs(np.diff(q)) <= vmax * h * 1.02 + 1e-6).all(), (np.abs(np.diff(q)) / h).max()
    moving = np.flatnonzero(np.diff(q) > 0)
    took = t[moving[-1] + 1] - t[moving[0]]
    assert took == pytest.approx(2.0 / vmax, rel=0.05, abs=0.02)      # kept to the clock, not slowed by the stalls


def test_the_follower_counts_the_points_that_came_after_it_had_run_out():
    """``starved``: a point of an execution that came once the segment before it had ended (the reference held
    still in between: a late command stream). A point queued while its predecessor's segment runs, the first
    point, and a brake that replaces the queue do not count."""
    from daemon.simulator import Follower
    names = ["a"]
    f = Follower(names, np.zeros(1), np.array([10.0]))
    point = lambda t, q, **k: {"execution": "e", "t": t, "names": names, "positions": [q], **k}  # noqa: E731
    f.command(point(0.0, 0.0))
    f.command(point(0.01, 0.01))
    f.command(point(0.02, 0.02))           # queued behind the segment being followed: on time
    assert f.starved == 0
    for _ in range(5):
        f.advance(0.01)                    # both segments end; nothing is pending: the reference holds
    assert f.segment is None
    f.command(point(0.03, 0.03))           # late
    assert f.starved == 1
    for _ in range(3):
        f.advance(0.01)
    f.command(point(0.04, 0.035, replace=True))
    assert f.starved == 1


def test_the_followers_steps_at_once_are_its_steps_one_by_one_bit_for_bit():
    """A MuJoCo rollout takes a segment's reference in one call (``advance_many``): it must be what the steps
    taken one at a time give, to the bit, whether the segment is a Hermite one within the limits, a straight
    line, one slowed down to the velocity limits, or one that ends within the batch."""
    import copy
    from daemon.simulator import Follower
    names = ["a", "b", "c"]
    cases = [({"execution": "e", "t": 0.01, "names": names, "positions": [0.01, -0.02, 0.005],
               "velocities": [1.0, -2.0, 0.5]}, 10),                       # Hermite, within the limits
             ({"names": names, "positions": [0.3, 0.1, -0.2]}, 40),         # no predecessor: a line at vmax
             ({"execution": "e", "t": 0.01, "names": names, "positions": [0.5, 0.0, 0.0],
               "velocities": [0.0, 0.0, 0.0]}, 30),                         # too fast: slowed down
             ({"execution": "e", "t": 0.005, "names": names, "positions": [0.002, 0.001, 0.0],
               "velocities": [0.1, 0.1, 0.0]}, 12)]                         # ends after 5 of the 12 steps
    for msg, n in cases:
        f = Follower(names, np.zeros(3), np.array([2.0, 2.5, 1.0]))
        f.command({"execution": "e", "t": 0.0, "names": names, "positions": [0.0, 0.0, 0.0]})
        f.advance(1e-3)
        f.command(msg)
        g = copy.deepcopy(f)
        one = [tuple(x.copy() for x in f.advance(1e-3)) for _ in range(n)]
        Q, V = g.advance_many(1e-3, n)
        assert np.array_equal(Q, [q for q, _ in one]) and np.array_equal(V, [v for _, v in one]), msg
        assert np.array_equal(g.q, f.q) and np.array_equal(g.v, f.v) and (g.segment is None) == (f.segment is None)
    Q, V = Follower(names, np.ones(3), np.ones(3)).advance_many(1e-3, 4)         # no segment: it holds
    assert np.array_equal(Q, np.ones((4, 3))) and not V.any()


def test_a_rollout_in_chunks_equals_one_in_a_single_piece(monkeypatch):
    """A MuJoCo rollout takes a segment's reference CHUNK steps at a time (bounded memory for long segments):
    the states it reaches are those of taking each segment whole, to the bit."""
    pytest.importorskip("mujoco")
    from plugins.robots import preset_factory
    from plugins.simulators import mujoco_world as mujoco_sim
    panda = preset_factory("panda")("panda", {})
    world = mujoco_sim.World(panda, [], mujoco_sim.options({}))
    q0 = panda.default_values()
    arm = np.r_[np.ones(7), np.zeros(len(q0) - 7)]                    # the fingers stay
    t, X = np.array([0.0, 0.3, 0.45]), np.stack([q0, q0 + 0.2 * arm, q0 - 0.3 * arm])    # the second: too fast
    monkeypatch.setattr(mujoco_sim.World, "CHUNK", 7)            # 300 and 150 steps: many chunks, a ragged last one
    chunked = world.rollout(t, X, settle=0.05)
    monkeypatch.setattr(mujoco_sim.World, "CHUNK", 10 ** 6)
    whole = world.rollout(t, X, settle=0.05)
    for k in ("t", "positions", "velocities", "efforts"):
        assert np.array_equal(chunked[k], whole[k]), k
    assert np.abs(whole["positions"][1, :7] - X[1, :7]).max() < 0.05       # the arm followed the first segment


def test_the_live_mujoco_tick_steps_as_its_steps_one_by_one():
    """The running MuJoCo simulator takes a tick's physics steps (10 at 100 Hz) in one ``World.follow``: the
    states it reaches are those of the steps taken one by one, commands arriving between ticks."""
    pytest.importorskip("mujoco")
    from daemon.simulator import Follower
    from plugins.robots import preset_factory
    from plugins.simulators import mujoco_world as mujoco_sim
    panda = preset_factory("panda")("panda", {})
    world = mujoco_sim.World(panda, [], mujoco_sim.options({}))
    q0, h = panda.default_values(), world.model.opt.timestep
    arm = np.r_[np.ones(7), np.zeros(len(q0) - 7)]

    def run(per_tick: int):
        d = world.new_data(q0)
        f = Follower(world.names, q0, np.array([j.velocity for j in panda.joints]))
        ref, states = (f.q.copy(), np.zeros(len(q0))), []
        for tick in range(40):
            if tick % 5 == 0:
                f.command({"execution": "e", "t": tick * 0.01, "names": world.names,
                           "positions": q0 + 0.1 * np.sin(tick / 7.0) * arm})
            for _ in range(10 // per_tick):
                ref = world.follow(d, f, *ref, h, per_tick)
            states.append(np.r_[d.qpos, d.qvel])
        return np.array(states)
    whole, single = run(10), run(1)
    assert np.array_equal(whole, single) and np.abs(whole[-1] - whole[0]).max() > 0.05


def test_an_executions_first_point_goes_out_before_its_first_progress(sim):
    """The robot's first command point is not kept waiting for the execution's first progress message (its
    publisher is declared then: 0.4–0.5 ms, which a ROS 2 controller waited for before its first trajectory)."""
    d, c = sim
    sent = []
    real = d.bus.publish

    def publish(key, payload, *a, **k):
        sent.append(key)
        return real(key, payload, *a, **k)
    d.bus.publish = publish
    here = d.simulators["panda"].state()["positions"][:7]
    t = np.linspace(0, 0.5, 26)
    X = here + np.outer(np.sin(np.pi * t / 1.0) ** 2, [0.05, 0, 0, 0, 0, 0, 0])
    ex = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X}, "target": "panda"})
    assert wait_for(lambda: sum(k.endswith("/" + ex["execution"]) for k in sent) >= 2)
    mine = [k for k in sent if k.endswith("/command") or k.endswith("/" + ex["execution"])]
    assert mine[0].endswith("/command") and mine[1].endswith("/" + ex["execution"]), mine[:3]
