"""A goal that moves while the robot runs: executions/<id>/retarget on a simulated panda executing a DMP reach.

The running DMP continues from its phase and its planned state at a switch point just after the daemon's work
(position and velocity continuous), the new remainder is checked by the gate like any plan, and swapped in
before the streamer reaches that point; one the gate refuses leaves the old motion running."""

import threading
import time

import msgpack
import numpy as np
import pytest

from daemon.client import Client, RemoteError
from tests.conftest import start_daemon
from tests.test_safe_execution import DEFAULT, PANDA, quintic, sphere

# latency and staleness bounds in real time (a 50 Hz goal stream): make test runs this module last, alone (beside
# the MuJoCo campaign the simulated joint states went stale past the 100 ms bound) on two workers, each with the
# module's daemon of its own
pytestmark = [pytest.mark.realtime, pytest.mark.alone]


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    d, ep = start_daemon(tmp_path_factory.mktemp("retarget") / "data", simulate=["panda"], sim_rate=100.0)
    c = Client([ep], timeout=30)
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.5, 0.3, 0, 0.3, 0, 0, 0]), 3.0, 151)
    did = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [did]})["model"]["id"]
    try:
        yield d, c, model
    finally:
        c.close()
        d.stop()


OPEN: list = []          # every States of the running test: closed after it (autouse fixture below)


@pytest.fixture(autouse=True)
def _close_states():
    """A test's subscriptions end with it: left open, every earlier test's 100 Hz joint-state and command
    callbacks ran beside the next ones (four sets starved the simulated robot's states past the 100 ms
    staleness bound while a goal streamed at 50 Hz)."""
    yield
    while OPEN:
        OPEN.pop().close()


class States:
    def __init__(self, c):
        self.rows, self.progress, self.lock = [], [], threading.Lock()
        self.bus = c.bus
        self.subs = [c.bus.subscribe("motiond/robots/panda/joint_states", self._state),
                     c.bus.subscribe("motiond/executions/*", lambda p, k: self.progress.append(msgpack.unpackb(p)))]
        self.commands = []
        self.subs.append(c.bus.subscribe("motiond/robots/panda/command",
                                         lambda p, k: self.commands.append(msgpack.unpackb(p))))
        OPEN.append(self)

    def close(self):
        for sub in self.subs:
            self.bus.unsubscribe(sub)

    def _state(self, payload, key):
        m = msgpack.unpackb(payload)
        idx = [m["names"].index(n) for n in PANDA]
        with self.lock:
            self.rows.append((m["t"], np.array(m["positions"])[idx], np.array(m["velocities"])[idx]))

    def final(self, eid, timeout=15):
        deadline = time.time() + timeout
        while time.time() < deadline:
            done = [p for p in self.progress if p.get("execution") == eid and p["state"] in ("done", "aborted")]
            if done:
                return done[-1]
            time.sleep(0.05)
        raise AssertionError(f"{eid} did not end")


def commands_within_limits(states, ex, panda):
    """What the robot was told for execution ``ex``, point by point: every point once and in order, positions
    and velocities within the velocity and acceleration limits (continuous across switches). Returns the
    commanded velocities (points, 7)."""
    vmax = np.array([j.velocity for j in panda.joints][:7])
    amax = np.array([j.acceleration for j in panda.joints][:7])
    pts = [m for m in states.commands if m.get("execution") == ex and "positions" in m]
    assert [m["index"] for m in pts] == list(range(len(pts)))            # every point once, in order
    tc = np.array([m["t"] for m in pts])
    Pc = np.array([m["positions"] for m in pts])[:, :7]
    Vc = np.array([m["velocities"] for m in pts])[:, :7]
    h = np.diff(tc)[:, None]
    assert (np.abs(np.diff(Pc, axis=0)) <= 1.05 * vmax * h).all() and (np.abs(Vc) <= vmax).all()
    assert (np.abs(np.diff(Vc, axis=0)) <= amax * h).all(), (np.abs(np.diff(Vc, axis=0)) / h).max(axis=0)
    return Vc


def at_rest(d):
    # an execution an earlier test left running (it failed before its end) would move the arm on under this one
    for ex in list(d.executor.executions.values()):
        if ex.state == "running":
            ex.cancel.set()
        if ex.thread is not None:
            ex.thread.join(timeout=10)
    d.simulators["panda"].set_state(PANDA, list(DEFAULT))
    time.sleep(0.3)


def test_the_goal_moves_three_times_and_the_arm_arrives_at_the_last(cell):
    d, c, model = cell
    at_rest(d)
    states = States(c)
    plan = c.call("plan", {"model": model, "dt": 0.01})
    assert plan["check"]["ok"]
    ex = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
    goals = [DEFAULT + np.array([0.45, 0.25, 0.1, 0.25, 0, 0, 0]), DEFAULT + np.array([0.6, 0.2, 0.1, 0.35, 0.1, 0, 0]),
             DEFAULT + np.array([0.4, 0.35, -0.1, 0.3, 0, 0.1, 0])]
    replies = []
    for g in goals:
        time.sleep(0.6)
        replies.append(c.call(f"executions/{ex}/retarget", {"goal": g.tolist()}))
    assert all(r["switched"] for r in replies), replies
    # the first new command point runs about the daemon's work (+ a quarter, + up to a command period) after the
    # request: within 0.22 s; when the work overran its lead (a loaded machine: 0.233 s once in CI beside two other
    # real-time tests) the switch point is planned again with twice the lead, so the bound follows the reply's work
    assert all(r["latency"] <= max(2 * 0.01 + 0.2, 2.5 * r["work"] + 2 * 0.01 + 0.05) for r in replies), \
        [(r["latency"], r["work"]) for r in replies]
    final = states.final(ex)
    assert final["state"] == "done", final.get("reason")
    time.sleep(0.2)
    with states.lock:
        ts = np.array([r[0] for r in states.rows])
        Q = np.array([r[1] for r in states.rows])
        V = np.array([r[2] for r in states.rows])
    assert np.abs(Q[-1] - goals[-1]).max() < 0.01                       # arrived at the last goal
    panda = d.robots.get("panda")
    vmax = np.array([j.velocity for j in panda.joints][:7])
    amax = np.array([j.acceleration for j in panda.joints][:7])
    dt = np.diff(ts)[:, None]
    ok = dt[:, 0] > 1e-4
    assert (np.abs(np.diff(Q, axis=0))[ok] <= 1.05 * vmax * dt[ok] + 1e-4).all()   # the arm never jumped
    # what the robot was told, point by point (the kinematic simulator's own velocities stall when a point
    # arrives late, retarget or not): positions and velocities continuous across the three switches, within
    # the velocity and acceleration limits
    Vc = commands_within_limits(states, ex, panda)
    switch = [r["index"] for r in replies]
    assert all(np.abs(Vc[k] - Vc[k - 1]).max() <= amax.max() * 0.01 for k in switch)


def test_a_goal_too_far_for_the_time_left_is_slowed_not_refused(cell):
    """Issue 43.5: a new goal 1.6 rad further on joint 1 with 1.2 s of the reach left was refused by the gate
    (the remainder over its acceleration limit). The remainder is the same DMP slowed from its phase at the switch point, by the least
    stretch that keeps the limits (the reply's check says by how much): the arm gets there, what it was told
    stays within the velocity and acceleration limits, and it never jumped."""
    d, c, model = cell
    at_rest(d)
    states = States(c)
    plan = c.call("plan", {"model": model, "dt": 0.01})
    ex = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
    time.sleep(1.8)                           # 1.2 s of the 3 s reach left
    goal = DEFAULT + np.array([0.45, 0.25, 0.1, 0.25, 0, 0, 0]) + np.array([1.6, 0, 0, 0, 0, 0, 0])
    r = c.call(f"executions/{ex}/retarget", {"goal": goal.tolist()})
    assert r["switched"] and r["check"]["stretch"] > 1.2, r.get("why")
    final = states.final(ex, timeout=30)
    assert final["state"] == "done", final.get("reason")
    time.sleep(0.2)
    with states.lock:
        ts = np.array([row[0] for row in states.rows])
        Q = np.array([row[1] for row in states.rows])
    assert np.abs(Q[-1] - goal).max() < 0.01
    panda = d.robots.get("panda")
    vmax = np.array([j.velocity for j in panda.joints][:7])
    dt = np.diff(ts)[:, None]
    ok = dt[:, 0] > 1e-4
    assert (np.abs(np.diff(Q, axis=0))[ok] <= 1.05 * vmax * dt[ok] + 1e-4).all()
    commands_within_limits(states, ex, panda)


def pose_reach(d, c):
    """The panda at rest and a checked 4 s cartesian_dmp reach learned from the hand's poses along a joint demo:
    (panda, the demo's hand positions, its orientations, the plan)."""
    from scipy.spatial.transform import Rotation
    at_rest(d)
    panda = d.robots.get("panda")
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.5, 0.3, 0, 0.3, 0, 0, 0]), 4.0, 201)
    P, R = panda.fk(panda.to_q(PANDA, X), "panda_hand_tcp")
    O = Rotation.from_matrix(R).as_quat()
    did = c.call("demos/add", {"robot": "panda", "space": "pose", "frame": "panda_hand_tcp", "t": t, "positions": P,
                               "orientations": O})["id"]
    model = c.call("learn", {"learner": "cartesian_dmp", "demos": [did]})["model"]["id"]
    plan = c.call("plan", {"model": model, "dt": 0.02, "seed": DEFAULT.tolist()})
    assert plan["check"]["ok"], [(v["value"], v["limit"]) for v in plan["check"]["limit_violations"][:3]]
    return panda, P, O, plan


def test_a_pose_goal_moves_twice_and_the_hand_arrives_at_the_last(cell):
    """A cartesian_dmp reach (learned from the hand's poses along the joint demo) retargeted to two new pose goals
    while it runs: the pose DMP continues from its phase and the hand's planned pose and twist at the switch
    point, warm-started IK gives the joints; the hand arrives at the last goal, and what the robot is told stays
    within its limits, continuous across the switches."""
    from scipy.spatial.transform import Rotation
    d, c, _ = cell
    panda, P, O, plan = pose_reach(d, c)
    states = States(c)
    ex = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
    goals = [P[-1] + [0.0, 0.05, 0.03], P[-1] + [0.03, -0.03, 0.05]]
    replies = []
    for g in goals:
        time.sleep(0.8)
        replies.append(c.call(f"executions/{ex}/retarget",
                              {"goal": {"position": g.tolist(), "orientation": O[-1].tolist()}}))
    assert all(r["switched"] for r in replies), replies
    assert states.final(ex)["state"] == "done"
    time.sleep(0.2)
    with states.lock:
        q_end = states.rows[-1][1]
    hand, rot = panda.fk(panda.to_q(PANDA, q_end[None, :]), "panda_hand_tcp")
    assert np.linalg.norm(hand[0] - goals[-1]) < 0.01, hand[0] - goals[-1]       # the hand at the last goal
    assert (Rotation.from_matrix(rot[0]).inv() * Rotation.from_quat(O[-1])).magnitude() < 0.02
    commands_within_limits(states, ex, panda)


def test_a_pose_goal_too_far_for_the_time_left_is_slowed_not_refused(cell):
    """Issue 43.5 for a pose-space remainder: a cartesian_dmp reach retargeted, with 1 s of its 4 s left, to a
    hand goal 0.46 m further. The pose DMP is slowed from its phase at the switch point (its joints by IK along
    the slowed poses) instead of refused; the hand gets there and the commands keep the limits."""
    d, c, _ = cell
    panda, P, O, plan = pose_reach(d, c)
    states = States(c)
    ex = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
    time.sleep(3.0)
    goal = P[-1] + [-0.3, 0.35, 0.05]
    r = c.call(f"executions/{ex}/retarget", {"goal": {"position": goal.tolist(), "orientation": O[-1].tolist()}})
    assert r["switched"] and r["check"].get("stretch", 1.0) > 1.05, (r.get("why"), r["check"].get("stretch"))
    assert states.final(ex, timeout=30)["state"] == "done"
    time.sleep(0.2)
    with states.lock:
        q_end = states.rows[-1][1]
    hand, _ = panda.fk(panda.to_q(PANDA, q_end[None, :]), "panda_hand_tcp")
    assert np.linalg.norm(hand[0] - goal) < 0.01, hand[0] - goal
    commands_within_limits(states, ex, panda)


def goal_and_its_hand(d, c, model):
    """A goal away from the reach's, and where the hand ends when the DMP is planned to it (a ball there is in
    the way of a retarget to it, not of the reach itself)."""
    from daemon.codec import decode_arrays
    panda = d.robots.get("panda")
    bad = DEFAULT + np.array([1.4, 0.3, 0, 0.3, 0, 0, 0])
    probe = c.call("plan", {"model": model, "goal": bad.tolist(), "dt": 0.01, "check": False})
    X = probe["positions"] if isinstance(probe["positions"], list) else decode_arrays(probe["positions"])
    return bad, panda.fk(panda.to_q(PANDA, np.asarray(X)[-1:]), "panda_hand")[0][0]


def test_a_retarget_into_an_obstacle_is_refused_and_the_old_motion_goes_on(cell):
    d, c, model = cell
    at_rest(d)
    states = States(c)
    bad, hand = goal_and_its_hand(d, c, model)
    plan = c.call("plan", {"model": model, "dt": 0.01})
    ex = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
    time.sleep(0.5)
    c.call("scene/add", {"obstacles": [sphere("in_the_way", hand, 0.05)]})
    try:
        assert not [p for p in states.progress if p.get("execution") == ex and p["state"] == "aborted"]
        r = c.call(f"executions/{ex}/retarget", {"goal": bad.tolist()})
        assert r["switched"] is False and "refused by the safety gate" in r["why"] and not r["check"]["ok"], r
        assert states.final(ex)["state"] == "done"                      # the old motion, safe, to its end
    finally:
        c.call("scene/remove", {"names": ["in_the_way"]})


def test_an_obstacle_added_while_a_remainder_is_checked_is_judged_before_the_swap(cell, monkeypatch):
    """The scene changes between the gate's check of a new remainder and its swap (the scene's own re-check then
    judged the old remainder, still running): the retarget checks again against the new scene and refuses. Before,
    the remainder checked against the old scene was swapped in, into the new obstacle."""
    d, c, model = cell
    at_rest(d)
    states = States(c)
    bad, hand = goal_and_its_hand(d, c, model)
    real, armed = d.check_trajectory, threading.Event()

    def check_then_the_scene_changes(*a, **kw):
        report = real(*a, **kw)
        if armed.is_set():
            armed.clear()
            d.scene.add([sphere("late", hand, 0.05)])          # lands after the check, before the swap
        return report
    monkeypatch.setattr(d, "check_trajectory", check_then_the_scene_changes)
    plan = c.call("plan", {"model": model, "dt": 0.01})
    ex = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
    time.sleep(0.5)
    try:
        armed.set()
        r = c.call(f"executions/{ex}/retarget", {"goal": bad.tolist()})
        assert not armed.is_set()
        assert r["switched"] is False and "refused by the safety gate" in r["why"], r
        assert states.final(ex)["state"] == "done"                      # the old motion, safe, to its end
    finally:
        d.scene.remove(["late"])


def test_a_cancel_while_a_remainder_is_checked_refuses_the_retarget_and_the_brake_keeps_the_old_path(cell,
                                                                                                  monkeypatch):
    """Issue 40 (a retarget racing a cancel): a cancel that lands while the new remainder is checked stops the
    robot along the old path; the retarget's swap came after it and put a new path under a braking execution
    (answered "switched"). Now it is refused, conflict, saying the execution began to stop."""
    d, c, model = cell
    at_rest(d)
    states = States(c)
    real, armed, holder = d.check_trajectory, threading.Event(), {}

    def check_then_a_cancel(*a, **kw):
        report = real(*a, **kw)
        if armed.is_set():
            armed.clear()
            ex = d.executor.executions[holder["ex"]]
            ex.abort("cancelled")                       # what executions/<id>/cancel does, at this moment
            holder["X"] = ex.X
        return report
    monkeypatch.setattr(d, "check_trajectory", check_then_a_cancel)
    plan = c.call("plan", {"model": model, "dt": 0.01})
    ex = holder["ex"] = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
    time.sleep(0.5)
    armed.set()
    with pytest.raises(RemoteError) as e:
        c.call(f"executions/{ex}/retarget", {"goal": (DEFAULT + np.array([0.5, 0.3, 0, 0.3, 0, 0, 0])).tolist()})
    assert e.value.code == "conflict" and "began to stop" in e.value.message, e.value.message
    assert d.executor.executions[ex].X is holder["X"]             # no new path under the brake
    assert states.final(ex)["state"] == "aborted"


def test_a_new_remainder_is_certified_to_its_end_right_after_the_swap(cell):
    """A switch certifies the first RETARGET_TUBE_S of the new remainder before the swap (the latency bound) and
    the rest right after it: the execution's tube soon reaches its last point."""
    d, c, model = cell
    at_rest(d)
    plan = c.call("plan", {"model": model, "dt": 0.01})
    eid = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
    time.sleep(0.4)
    r = c.call(f"executions/{eid}/retarget", {"goal": (DEFAULT + np.array([0.45, 0.25, 0.1, 0.25, 0, 0, 0])).tolist()})
    assert r["switched"], r
    ex = d.executor.executions[eid]
    deadline = time.time() + 1.0
    while ex.tube["t"][-1] < ex.t[-1] and time.time() < deadline:
        time.sleep(0.005)
    assert ex.tube["t"][-1] == ex.t[-1] and ex.tube["X"].shape[0] > 50
    assert States(c).final(eid)["state"] == "done"


def test_what_cannot_be_retargeted_says_why(cell):
    d, c, model = cell
    at_rest(d)
    t, X, V = quintic(DEFAULT, DEFAULT + np.array([0.1, 0, 0, 0, 0, 0, 0]), 1.0, 51)
    ex = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                            "target": "panda"})["execution"]
    with pytest.raises(RemoteError) as e:
        c.call(f"executions/{ex}/retarget", {"goal": DEFAULT.tolist()})
    assert e.value.code == "bad_request" and "inline" in e.value.message
    with pytest.raises(RemoteError) as e:
        c.call("executions/e-nothere/retarget", {"goal": DEFAULT.tolist()})
    assert e.value.code == "not_found"
    time.sleep(1.5)
    plan = c.call("plan", {"model": model, "dt": 0.01})
    ex = c.call("execute", {"plan": plan["id"], "target": "panda", "approach": True})["execution"]
    with pytest.raises(RemoteError) as e:
        c.call(f"executions/{ex}/retarget", {"goal": [0.1, 0.2]})
    assert e.value.code == "bad_request" and e.value.message.startswith("goal"), e.value.message
    c.call(f"executions/{ex}/cancel", {})


def reaching(cell):
    """The cell's DMP reach executed from rest and watched (its states and the daemon's events), 0.3 s in:
    (daemon, client, states, events, execution id, the reach's goal)."""
    d, c, model = cell
    at_rest(d)
    states = States(c)
    events = []
    c.bus.subscribe("motiond/events", lambda p, k: events.append(msgpack.unpackb(p)))
    plan = c.call("plan", {"model": model, "dt": 0.01})
    ex = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
    time.sleep(0.3)
    return d, c, states, events, ex, DEFAULT + np.array([0.5, 0.3, 0, 0.3, 0, 0, 0])


def test_a_goal_streamed_at_50_hz_is_followed(cell):
    """executions/<id>/goal, a topic: a client streams a moving target; the arm ends at the last goal sent."""
    d, c, states, events, ex, base = reaching(cell)
    for i in range(50):                                       # 1 s at 50 Hz: the target drifts by 0.1 rad
        goal = base + np.array([0.1 * i / 49, -0.05 * i / 49, 0, 0, 0, 0, 0])
        c.bus.publish(f"motiond/executions/{ex}/goal", msgpack.packb({"goal": goal.tolist()}))
        time.sleep(0.02)
    final = states.final(ex)
    assert final["state"] == "done", final.get("reason")
    time.sleep(0.2)
    with states.lock:
        q = states.rows[-1][1]
    assert np.abs(q - goal).max() < 0.01, q - goal
    switched = [e for e in events if e.get("event") == "execution_retargeted" and e.get("execution") == ex]
    assert 5 <= len(switched) <= 50, len(switched)            # coalesced: at most one per goal, many switches


def test_the_goal_topic_takes_only_its_exact_key_counts_malformed_goals_and_reads_json(cell):
    """Issue 40: one put on executions/*/goal retargeted every running execution, and malformed goals were
    dropped with no count and no event (20,000 puts, one in five malformed: 0 refusals reported). Issue 45.9: a
    JSON {goal} was silently dropped."""
    import json
    d, c, states, events, ex, base = reaching(cell)
    c.bus.publish("motiond/executions/*/goal", msgpack.packb({"goal": (base + [0.1, 0, 0, 0, 0, 0, 0]).tolist()}))
    for junk in (b"\xc1", msgpack.packb({"goal": "up"}), msgpack.packb([1, 2]), b"{not json"):
        c.bus.publish(f"motiond/executions/{ex}/goal", junk)
    time.sleep(0.3)
    mine = [e for e in events if e.get("execution") == ex]
    assert not [e for e in mine if e["event"] == "execution_retargeted"]     # the wildcard moved nothing
    assert [e for e in mine if e["event"] == "execution_goal_malformed"]      # the junk was said
    goal = base + np.array([0.08, -0.04, 0, 0, 0, 0, 0])
    c.bus.publish(f"motiond/executions/{ex}/goal", json.dumps({"goal": goal.tolist()}).encode())
    final = states.final(ex)
    assert final["state"] == "done", final.get("reason")
    time.sleep(0.3)
    with states.lock:
        q = states.rows[-1][1]
    assert np.abs(q - goal).max() < 0.01, q - goal                            # the JSON goal was followed
    summary = [e for e in events if e.get("event") == "execution_goals" and e.get("execution") == ex]
    assert summary and summary[-1]["malformed"] == 4 and summary[-1]["not_exact"] == 1
    assert summary[-1]["retargeted"] == 1 and summary[-1]["received"] == 5
