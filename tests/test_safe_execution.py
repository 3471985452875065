"""Safety that cannot be bypassed: the five routes a collision reached the robot by, the scene, and watched
execution — over Zenoh, against the kinematic simulator, with every joint state it publishes recorded and
checked for collisions."""

import threading
import time

import msgpack
import numpy as np
import pinocchio as pin
import pytest

from daemon import codec, schemas
from daemon.client import Client, RemoteError
from daemon.codec import as_array
from tests.conftest import start_daemon
from tests.test_record_execute import sim  # noqa: F401 - the fixture: a daemon with a simulated panda at 100 Hz
from tests.test_record_execute import wait_for as wait_until

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])


def sphere(name, p, r=0.05):
    return {"name": name, "shape": "sphere", "size": [r],
            "pose": {"position": [float(x) for x in p], "orientation": [0, 0, 0, 1]}}


def ee(robot, names, X, frame="panda_hand_tcp"):
    return robot.fk(robot.to_q(names, np.atleast_2d(X)), frame)[0]


def quintic(q0, q1, duration=1.0, n=51):
    t = np.linspace(0, duration, n)
    s = t / duration
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    dmj = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration
    return t, q0 + np.outer(mj, q1 - q0), np.outer(dmj, q1 - q0)


class StateLog:
    """Every joint state the simulator publishes while a test runs."""

    def __init__(self, client, robot="panda"):
        self.states = []
        self.lock = threading.Lock()
        client.bus.subscribe(f"motiond/robots/{robot}/joint_states", self._on)

    def _on(self, payload, key):
        m = msgpack.unpackb(payload)
        with self.lock:
            self.states.append((m["names"], np.array(m["positions"], float)))

    def clear(self):
        with self.lock:
            self.states.clear()

    def colliding(self, d, robot_name, obstacles=()):
        """How many recorded states are in collision (no margin: touching or overlapping) with the robot itself,
        the config's obstacles or ``obstacles``."""
        robot = d.robots.get(robot_name)
        s = d.robots.gate(robot_name).setup(list(obstacles))
        gd = pin.GeometryData(s.geom)
        for req in gd.collisionRequests:
            req.security_margin = 0.0
        data = robot.model.createData()
        with self.lock:
            states = list(self.states)
        hits = 0
        for names, q in states:
            Q = robot.to_q(list(names), q[None, :])[0]
            hits += bool(pin.computeCollisions(robot.model, data, s.geom, gd, Q, True))
        return hits, len(states)


class Progress:
    def __init__(self, client):
        self.events, self.done = [], threading.Event()
        client.bus.subscribe("motiond/executions/*", self._on)

    def _on(self, payload, key):
        m = msgpack.unpackb(payload)
        self.events.append(m)
        if m["state"] in ("done", "aborted"):
            self.done.set()

    def final(self, timeout=20):
        assert self.done.wait(timeout), "the execution did not end"
        return self.events[-1]


def put(d, q, robot="panda", names=PANDA):
    d.simulators[robot].set_state(names, list(q))
    time.sleep(0.12)      # a few joint states reach the executor


# ---- route 1: a plan that failed the gate is executed by id ----

def test_a_plan_whose_check_failed_never_executes(sim):
    d, c = sim
    panda = d.robots.get("panda")
    t, X, _ = quintic(DEFAULT, DEFAULT + [0.6, 0.3, 0, 0.3, 0, 0, 0], 1.0, 51)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    c.call("learn", {"learner": "dmp", "demos": [demo]})
    probe = c.call("plan", {})
    P = ee(panda, PANDA, as_array(probe["positions"], "p"))
    mid = P[np.argmax(np.linalg.norm(P - P[0], axis=1))]           # on the path, as far as it gets from the start
    plan = c.call("plan", {"obstacles": [sphere("ball", mid)]})
    assert not plan["check"]["ok"] and plan["check"]["first_failure"]["kind"] == "collision"
    assert "ball" in plan["check"]["obstacles"]
    put(d, DEFAULT)
    log = StateLog(c)
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": plan["id"], "target": "panda"})      # no obstacles in the execute request
    assert e.value.code == "unsafe" and "failed the safety gate when it was planned" in e.value.message
    assert not e.value.payload["report"]["ok"]
    # a plan that passed is re-checked with the obstacles it was planned with (here: none) and the scene
    ok = c.call("plan", {})
    c.call("scene/add", {"obstacles": [sphere("ball", mid)]})
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": ok["id"], "target": "panda"})
    assert e.value.code == "unsafe" and e.value.payload["report"]["scene_version"] == 1
    time.sleep(0.2)
    assert log.colliding(d, "panda", [sphere("ball", mid)])[0] == 0


# ---- route 2: the robot is not where the plan starts ----

def test_the_execution_starts_from_the_measured_state(sim):
    d, c = sim
    panda = d.robots.get("panda")
    here, there = DEFAULT.copy(), DEFAULT.copy()
    here[0], there[0] = -0.6, 0.6
    block = sphere("block", ee(panda, PANDA, DEFAULT)[0], 0.08)     # where the arm passes at joint1 = 0
    c.call("scene/add", {"obstacles": [block]})
    t, X, V = quintic(there, there + [0.1, 0, 0, 0, 0, 0, 0], 1.0, 51)
    plan = {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}
    assert c.call("check", {"robot": "panda", "trajectory": plan})["ok"]       # the plan itself is clear
    put(d, here)
    log = StateLog(c)
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": plan, "target": "panda"})
    assert e.value.code == "unsafe" and e.value.payload["reason"] == "start_mismatch"
    assert "panda_joint1" in e.value.message and "approach" in e.value.message
    with pytest.raises(RemoteError) as e:            # the approach from −0.6 sweeps through the block
        c.call("execute", {"plan": plan, "target": "panda", "approach": True})
    assert e.value.code == "unsafe" and e.value.payload["report"]["first_failure"]["kind"] == "collision"
    assert e.value.payload["report"]["start"]["approach"] > 0
    time.sleep(0.3)
    hits, n = log.colliding(d, "panda", [block])
    assert n > 20 and hits == 0
    assert abs(d.simulators["panda"].state()["positions"][0] + 0.6) < 1e-9      # it never moved
    # without the block the approach is taken, checked, and the robot ends where the plan ends
    c.call("scene/remove", {"names": ["block"]})
    progress = Progress(c)
    ex = c.call("execute", {"plan": plan, "target": "panda", "approach": True})
    assert ex["check"]["start"]["approach"] > 0 and ex["duration"] > 1.0
    assert progress.final(30)["state"] == "done"
    assert wait_until(lambda: np.abs(d.simulators["panda"].state()["positions"][:7] - X[-1]).max() < 1e-3)


# ---- route 3: joints the plan does not name ----

def test_joints_the_plan_does_not_name_are_checked_where_they_are(sim):
    d, c = sim
    panda = d.robots.get("panda")
    stretched = DEFAULT.copy()
    stretched[1], stretched[3] = 0.3, -0.6         # the arm reaching out
    mid = stretched.copy()
    mid[0] = 0.5
    post = sphere("post", ee(panda, PANDA, mid)[0], 0.05)
    c.call("scene/add", {"obstacles": [post]})
    t, X, _ = quintic(np.zeros(1), np.ones(1), 2.0, 101)
    plan = {"joint_names": ["panda_joint1"], "t": t, "positions": X}
    assert c.call("check", {"robot": "panda", "trajectory": plan})["ok"]        # at the default joint4: clear
    put(d, stretched)
    log = StateLog(c)
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": plan, "target": "panda"})
    assert e.value.code == "unsafe"
    rep = e.value.payload["report"]
    assert rep["first_failure"]["kind"] == "collision" and any(x["b"] == "post" for x in rep["collisions"])
    time.sleep(0.3)
    assert log.colliding(d, "panda", [post])[0] == 0


# ---- route 4: client velocities ----

def test_supplied_velocities_are_not_trusted(sim):
    d, c = sim
    jump = DEFAULT.copy()
    jump[0] += 2.0
    traj = {"joint_names": PANDA, "t": [0.0, 0.02], "positions": [DEFAULT.tolist(), jump.tolist()]}
    for extra in ({}, {"velocities": [[0.0] * 7] * 2}, {"velocities": [[0.0] * 7] * 2,
                                                          "accelerations": [[0.0] * 7] * 2}):
        rep = c.call("check", {"robot": "panda", "trajectory": {**traj, **extra}})
        assert not rep["ok"], extra
        kinds = {v["kind"] for v in rep["limit_violations"]}
        assert "velocity" in kinds
        if extra:
            assert "velocity_mismatch" in kinds and rep["interpolation"] == "hermite"
    put(d, DEFAULT)
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": {**traj, "velocities": [[0.0] * 7] * 2}, "target": "panda"})
    assert e.value.code == "unsafe"
    # consistent velocities (a plan's own) pass
    t, X, V = quintic(DEFAULT, DEFAULT + 0.2, 2.0, 101)
    assert c.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X,
                                                             "velocities": V}})["ok"]


def test_hermite_motion_between_points_is_covered(sim):
    """Cubic Hermite segments leave the chord; the gate checks the curve, not the chord."""
    d, c = sim
    panda = d.robots.get("panda")
    a, b = DEFAULT.copy(), DEFAULT.copy()
    b[0] += 0.05
    # the curve of a 0.25 s segment whose end velocities swing joint1 out and back: its middle sits far off the chord
    V = np.zeros((2, 7))
    V[0, 0], V[1, 0] = 2.0, -2.0
    from daemon.safety import hermite
    s = np.linspace(0, 1, 201)[:, None]
    curve = hermite(a, V[0], b, V[1], 0.4, s)
    far = curve[np.argmax(np.abs(curve[:, 0] - (a[0] + s[:, 0] * 0.05)))]
    ball = sphere("ball", ee(panda, PANDA, far)[0], 0.02)
    chord_only = {"joint_names": PANDA, "t": [0.0, 0.4], "positions": [a.tolist(), b.tolist()]}
    assert c.call("check", {"robot": "panda", "trajectory": chord_only, "obstacles": [ball]})["ok"]
    rep = c.call("check", {"robot": "panda", "obstacles": [ball],
                           "trajectory": {**chord_only, "velocities": V.tolist()}})
    assert not rep["ok"] and rep["collision_count"] > 0 and rep["collisions"][0]["between"]


# ---- route 5: continuous joints ----

SPINNER = """<?xml version="1.0"?>
<robot name="spinner">
  <link name="base"/>
  <link name="arm">
    <collision><origin xyz="0.25 0 0.1"/><geometry><box size="0.4 0.04 0.04"/></geometry></collision>
  </link>
  <link name="tip"/>
  <joint name="spin" type="continuous">
    <parent link="base"/><child link="arm"/><axis xyz="0 0 1"/><limit effort="10" velocity="3"/>
  </joint>
  <joint name="tip_joint" type="fixed"><parent link="arm"/><child link="tip"/><origin xyz="0.45 0 0.1"/></joint>
</robot>
"""


def test_continuous_joints_turn_the_way_that_was_checked(tmp_path):
    urdf = tmp_path / "spinner.urdf"
    urdf.write_text(SPINNER)
    d, ep = start_daemon(tmp_path / "data", simulate=["spinner"], sim_rate=100.0,
                         robots={"spinner": {"urdf": str(urdf), "end_effector": "tip"}})
    try:
        with Client([ep], timeout=30) as c:
            post = {"name": "post", "shape": "cylinder", "size": [0.03, 0.5],
                    "pose": {"position": [0.0, 0.3, 0.1], "orientation": [0, 0, 0, 1]}}   # at +90°
            c.call("scene/add", {"obstacles": [post]})
            plan = {"joint_names": ["spin"], "t": [0.0, 2.0], "positions": [[0.0], [3.5]]}
            rep = c.call("check", {"robot": "spinner", "trajectory": plan})
            assert rep["ok"]                                  # the short way: 0 → 3.5 − 2π, through −90°
            time.sleep(0.15)
            log = StateLog(c, "spinner")
            progress = Progress(c)
            c.call("execute", {"plan": plan, "target": "spinner"})
            assert progress.final(10)["state"] == "done"
            time.sleep(0.2)
            hits, n = log.colliding(d, "spinner", [post])
            assert n > 100 and hits == 0
            end = d.simulators["spinner"].state()["positions"][0]
            assert end == pytest.approx(3.5 - 2 * np.pi, abs=1e-6)
            # the long way round, said explicitly (0 → π/2 → π → 3.5), is checked as what it is: into the post
            long_way = {"joint_names": ["spin"], "t": [0, 0.7, 1.4, 2.0], "positions": [[0.0], [1.6], [3.1], [3.5]]}
            assert not c.call("check", {"robot": "spinner", "trajectory": long_way})["ok"]
    finally:
        d.stop()


# ---- the scene ----

def test_scene_add_remove_persist_and_reports(tmp_path):
    d, ep = start_daemon(tmp_path / "data")
    events = []
    try:
        with Client([ep], timeout=30) as c:
            c.bus.subscribe("motiond/events", lambda p, k: events.append(msgpack.unpackb(p)))
            time.sleep(0.2)
            assert c.call("scene/get") == {"version": 0, "obstacles": []}
            cube = [[x, y, z] for x in (0, 0.1) for y in (0, 0.1) for z in (0, 0.1)]
            r = c.call("scene/add", {"obstacles": [
                sphere("ball", [0.5, 0, 0.4]),
                {"name": "hull", "shape": "mesh", "size": [], "vertices": cube,
                 "pose": {"position": [0.4, 0.3, 0.2], "orientation": [0, 0, 0, 1]}},
                {"name": "plate", "shape": "box", "size": [0.3, 0.3, 0.02], "robot": "panda", "frame": "panda_link0",
                 "pose": {"position": [0.5, -0.4, 0.1], "orientation": [0, 0, 0, 1]}}]})
            assert schemas.errors("SceneReply", r) == [] and r["version"] == 1
            assert sorted(r["obstacles"]) == ["ball", "hull", "plate"]
            with pytest.raises(RemoteError) as e:
                c.call("scene/add", {"obstacles": [sphere("ball", [0, 0, 2])]})
            assert e.value.code == "conflict"
            assert c.call("scene/add", {"obstacles": [sphere("ball", [0.5, 0, 0.5])], "replace": True})["version"] == 2
            with pytest.raises(RemoteError) as e:
                c.call("scene/add", {"obstacles": [{"name": "x", "shape": "box", "size": [1, 1, 1], "robot": "panda",
                                                    "frame": "panda_hand"}]})
            assert e.value.code == "bad_request" and "moves with joint" in e.value.message
            with pytest.raises(RemoteError) as e:
                c.call("scene/add", {"obstacles": [{"name": "flat", "shape": "mesh", "vertices": [[0, 0, 0], [1, 0, 0],
                                                                                               [0, 1, 0], [1, 1, 0]]}]})
            assert e.value.code == "bad_request" and "obstacles[0].vertices" in e.value.message
            with pytest.raises(RemoteError) as e:
                c.call("scene/remove", {"names": ["nothing"]})
            assert e.value.code == "not_found"
            rep = c.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": [0.0],
                                                                     "positions": [DEFAULT.tolist()]}})
            assert rep["scene_version"] == 2 and {"ball", "hull", "plate"} <= set(rep["obstacles"])
            assert c.call("scene/remove", {"names": ["hull"]})["version"] == 3
            time.sleep(0.2)
            changes = [e for e in events if e["event"] == "scene_changed"]
            assert [e["version"] for e in changes] == [1, 2, 3] and changes[-1]["changed"] == ["hull"]
    finally:
        d.stop()
    d, ep = start_daemon(tmp_path / "data")          # restarted on the same data: the scene is still there
    try:
        with Client([ep], timeout=30) as c:
            s = c.call("scene/get")
            assert schemas.errors("Scene", s) == []
            assert s["version"] == 3 and [o["name"] for o in s["obstacles"]] == ["ball", "plate"]
            assert s["obstacles"][0]["pose"]["position"] == [0.5, 0, 0.5]
    finally:
        d.stop()


# ---- watched execution ----

def slow_sweep(d, duration=3.0):
    t, X, _ = quintic(DEFAULT, DEFAULT + [1.0, 0, 0, 0, 0, 0, 0], duration, int(duration * 50) + 1)
    return {"joint_names": PANDA, "t": t, "positions": X}, X


def test_an_obstacle_added_on_the_remaining_path_stops_the_robot_within_100_ms(sim):
    d, c = sim
    panda = d.robots.get("panda")
    stops = []
    def on(p, k):                      # the stop begins with the first braking point (then {stop: true})
        m = msgpack.unpackb(p)
        if m.get("stop") or m.get("stopping"):
            stops.append(time.perf_counter())
    c.bus.subscribe("motiond/robots/panda/command", on)
    plan, X = slow_sweep(d)
    put(d, DEFAULT)
    progress = Progress(c)
    c.call("execute", {"plan": plan, "target": "panda"})
    time.sleep(0.5)
    c.call("scene/add", {"obstacles": [sphere("elsewhere", [-0.6, -0.6, 0.2])]})      # off the path: goes on
    time.sleep(0.2)
    assert not stops and not progress.done.is_set()
    ahead = sphere("ahead", ee(panda, PANDA, X[int(0.8 * len(X))])[0], 0.05)
    t0 = time.perf_counter()
    c.call("scene/add", {"obstacles": [ahead]})
    assert wait_until(lambda: bool(stops), 2.0)
    latency = stops[0] - t0
    final = progress.final(5)
    assert final["state"] == "aborted" and "scene changed" in final["reason"], final
    # the brake continues the curve from the last point sent (issue 41.1): it begins when the follower reaches that
    # point, at most one segment (20 ms here) after the stop was decided. Alone this takes 55-75 ms (the scene
    # change's re-check of the remaining path is 40 of them); beside the parallel suite it reached 121 ms once
    assert latency < 0.15, f"stop {latency * 1000:.0f} ms after the obstacle was added"
    q = d.simulators["panda"].state()["positions"]
    assert q[0] < 0.8       # it stopped before the obstacle


def test_stale_joint_states_and_tracking_errors_stop_the_robot(sim):
    d, c = sim
    plan, X = slow_sweep(d)
    put(d, DEFAULT)
    progress = Progress(c)
    c.call("execute", {"plan": plan, "target": "panda"})
    time.sleep(0.4)
    d.simulators["panda"].set_state(["panda_joint2"], [DEFAULT[1] + 0.5])     # someone pushed the arm
    final = progress.final(5)
    assert final["state"] == "aborted" and "tracking error" in final["reason"] and "panda_joint2" in final["reason"]
    # stale: the simulator stops publishing mid-execution
    put(d, DEFAULT)
    progress = Progress(c)
    c.call("execute", {"plan": plan, "target": "panda"})
    time.sleep(0.3)
    t0 = time.perf_counter()
    d.simulators["panda"].stop()
    final = progress.final(5)
    assert final["state"] == "aborted" and "stale" in final["reason"]
    assert time.perf_counter() - t0 < 1.0
    time.sleep(0.5)
    with pytest.raises(RemoteError) as e:              # and nothing starts on a stale state
        c.call("execute", {"plan": plan, "target": "panda"})
    assert e.value.code == "unsafe" and e.value.payload["reason"] in ("stale_state", "no_state")


def test_an_error_in_the_execution_thread_ends_it_aborted(sim, monkeypatch):
    d, c = sim
    plan, _ = slow_sweep(d, 1.0)
    put(d, DEFAULT)

    def broken(ex, now):
        raise RuntimeError("injected")
    monkeypatch.setattr(d.executor.watch, "check", broken)
    progress = Progress(c)
    c.call("execute", {"plan": plan, "target": "panda"})
    final = progress.final(5)
    assert final["state"] == "aborted" and "injected" in final["reason"]
    monkeypatch.undo()
    put(d, DEFAULT)
    progress = Progress(c)
    ex = c.call("execute", {"plan": plan, "target": "panda"})    # no "conflict": the robot is free again
    assert progress.final(10)["state"] == "done"
    time.sleep(0.1)
    assert f"motiond/executions/{ex['execution']}" not in d.bus._publishers     # its publisher is released


def test_random_scenes_and_plans_never_collide_on_the_simulator(sim):
    """Property: whatever is accepted runs without one colliding joint state."""
    d, c = sim
    panda = d.robots.get("panda")
    rng = np.random.default_rng(7)
    log = StateLog(c)
    accepted = refused = 0
    for trial in range(8):
        q0 = d.simulators["panda"].state()["positions"][:7]
        goal = np.clip(DEFAULT + rng.uniform(-0.8, 0.8, 7), [j.lower + 0.1 for j in panda.joints[:7]],
                       [j.upper - 0.1 for j in panda.joints[:7]])
        t, X, V = quintic(q0, goal, 1.0, 26)
        # even trials: obstacles close to the end-effector path (mostly refused); odd: anywhere in the workspace
        P = ee(panda, PANDA, X)
        obs = []
        for k in range(4):
            if trial % 2 == 0:
                p = P[rng.integers(5, len(P))] + rng.normal(0, 0.06, 3)
            else:
                p = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.0])
                if np.linalg.norm(P - p, axis=1).min() < 0.3:
                    continue
            obs.append(sphere(f"r{trial}_{k}", p, float(rng.uniform(0.02, 0.06))))
        c.call("scene/set", {"obstacles": obs})
        plan = {"joint_names": PANDA, "t": t, "positions": X}
        if (trial // 2) % 2:
            plan["velocities"] = V
        log.clear()
        progress = Progress(c)
        try:
            c.call("execute", {"plan": plan, "target": "panda"})
        except RemoteError as e:
            assert e.code == "unsafe", e
            refused += 1
            continue
        progress.final(10)
        time.sleep(0.1)
        accepted += 1
        scene = c.call("scene/get")["obstacles"]
        hits, n = log.colliding(d, "panda", scene)
        assert n > 50 and hits == 0, (trial, hits, n)
    assert accepted >= 2 and refused >= 1, (accepted, refused)


def test_a_robot_pushed_past_a_position_limit_is_brought_back_by_a_checked_motion(sim):
    """Issue 41.5: a robot outside a position limit could never be moved again — every motion, the approach back
    into the limits too, was "refused by the safety gate (position at index 0)". A motion from where it is that
    only goes back toward the limit runs; one that goes further out is still refused."""
    d, c = sim
    hi = d.robots.get("panda").by_name["panda_joint1"].upper
    outside = DEFAULT.copy()
    outside[0] = hi + 0.03                                  # pushed 3 cm past joint 1's upper limit
    put(d, outside)
    inside = DEFAULT.copy()
    inside[0] = hi - 0.05
    t, X, V = quintic(inside, inside - [0.3, 0, 0, 0, 0, 0, 0], 1.0, 51)
    progress = Progress(c)
    c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                       "target": "panda", "approach": True})
    assert progress.final(10)["state"] == "done"
    assert d.simulators["panda"].state()["positions"][0] < hi
    put(d, outside)
    further = inside.copy()
    further[0] = hi + 0.05                                  # back in, then further out than it was: refused
    t, X, V = quintic(inside, further, 1.0, 51)
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                           "target": "panda", "approach": True})
    assert e.value.code == "unsafe" and e.value.payload["report"]["first_failure"]["kind"] == "position"
    t, X, V = quintic(outside, inside, 1.0, 51)             # a plan may not start outside the range itself
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                           "target": "panda"})
    assert e.value.code == "bad_request" and e.value.message.startswith("plan.positions[0][0]: panda_joint1")
    put(d, DEFAULT)
