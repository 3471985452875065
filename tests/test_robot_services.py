"""describe, check, ik and the gate inside plan, over Zenoh."""

import numpy as np
import pytest

from daemon import schemas
from daemon.client import RemoteError
from daemon.codec import as_array

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])


def panda_demo(T=150, duration=3.0):
    t = np.linspace(0, duration, T)
    x = t / duration
    mj = 10 * x**3 - 15 * x**4 + 6 * x**5
    q = DEFAULT + np.outer(mj, [1.2, 0.2, 0, 0.2, 0, 0, 0])
    return {"robot": "panda", "label": "sweep", "joint_names": PANDA, "t": t, "positions": q}


def test_describe(client):
    d = client.call("robots/panda/describe")
    assert schemas.errors("RobotDescription", d) == []
    assert d["joint_names"][:7] == PANDA and d["end_effector"] == "panda_hand_tcp"
    # issue 45.8: by default it fits a default zenoh-pico client's 4 KB (it was 7.2 KB); detail: true has every
    # pair, and the counts say how many of each reason there are either way
    import msgpack
    full = client.call("robots/panda/describe", {"detail": True})
    assert len(msgpack.packb(d, use_bin_type=True)) < 4096 < len(msgpack.packb(full, use_bin_type=True))
    assert d["self_collision_counts"] == full["self_collision_counts"]
    assert sum(full["self_collision_counts"].values()) == len(full["self_collision"])
    assert {p["reason"].split()[0] for p in d["self_collision"]} <= {"always", "default", "hull_only", "enabled"}
    assert any(p["reason"].startswith("enabled") for p in d["self_collision"])      # what was turned back on
    with pytest.raises(RemoteError) as e:
        client.call("robots/nosuchbot/describe")
    assert e.value.code == "bad_request" and "unknown robot 'nosuchbot'" in e.value.message


def test_check_service(client):
    t = np.linspace(0, 1, 10)
    X = DEFAULT + np.outer(t, [0.1] * 7)
    rep = client.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X}})
    assert schemas.errors("CheckReport", rep) == [] and rep["ok"]
    bad = X.copy()
    bad[5, 0] = 4.0
    rep = client.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": bad}})
    assert not rep["ok"] and rep["first_failure"]["index"] == 5
    assert any(v["joint"] == "panda_joint1" and v["kind"] == "position" for v in rep["limit_violations"])
    # issue 45.8: a refusal with many findings was 17–23 KB, past a default zenoh-pico client's 4 KB: the first
    # 8 of each by default (the counts exact), every one with detail: true
    import msgpack
    tt = np.linspace(0, 0.3, 301)
    fast = DEFAULT + np.outer(np.linspace(0, 1, 301), [2.5, 0, 0, 2.2, 0, 0, 0])
    req = {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": tt, "positions": fast}}
    short, full = client.call("check", req), client.call("check", {**req, "detail": True})
    assert len(msgpack.packb(short, use_bin_type=True)) < 4096 < len(msgpack.packb(full, use_bin_type=True))
    assert len(short["limit_violations"]) == 8 < len(full["limit_violations"]) <= full["violation_count"]
    assert short["violation_count"] == full["violation_count"] and short["first_failure"] == full["first_failure"]
    with pytest.raises(RemoteError) as e:
        client.call("check", {"robot": "panda", "trajectory": {"joint_names": ["elbow"], "t": [0], "positions": [[0]]}})
    assert e.value.code == "bad_request" and "trajectory.joint_names" in e.value.message and "elbow" in e.value.message
    with pytest.raises(RemoteError) as e:
        client.call("check", {"robot": "panda", "obstacles": [{"shape": "cone", "size": [1]}],
                              "trajectory": {"joint_names": PANDA, "t": t, "positions": X}})
    assert e.value.code == "bad_request" and "obstacles[0].shape" in e.value.message


def test_ik_service(client):
    poses = [{"position": [0.4, 0.1, 0.4], "orientation": [1, 0, 0, 0]},
             {"position": [0.41, 0.1, 0.4], "orientation": [1, 0, 0, 0]},
             {"position": [5.0, 0, 0], "orientation": [1, 0, 0, 0]}]   # out of reach
    r = client.call("ik", {"robot": "panda", "poses": poses})
    assert schemas.errors("IkReply", r) == []
    assert r["success"] == [True, True, False] and r["frame"] == "panda_hand_tcp"
    assert as_array(r["position_error"], "e")[2] > 1.0
    with pytest.raises(RemoteError) as e:
        client.call("ik", {"robot": "panda", "poses": [{"position": [0, 0, 0], "orientation": [0, 0, 0, 2]}]})
    assert "unit quaternions" in e.value.message


def test_demo_for_a_robot_checks_joint_names(client):
    with pytest.raises(RemoteError) as e:
        client.call("demos/add", {**panda_demo(), "joint_names": ["a"] * 1 + PANDA[1:]})
    assert e.value.code == "bad_request" and "joint_names" in e.value.message
    with pytest.raises(RemoteError) as e:
        client.call("demos/add", {**panda_demo(), "robot": "r2d2"})
    assert "unknown robot 'r2d2'" in e.value.message


def test_plan_is_gated_and_a_plan_into_an_obstacle_carries_a_failing_report(client):
    demo = client.call("demos/add", panda_demo())["id"]
    client.call("learn", {"learner": "dmp", "demos": [demo]})
    plan = client.call("plan", {})
    assert plan["robot"] == "panda" and plan["check"]["ok"], plan["check"]
    box = {"name": "crate", "shape": "box", "size": [0.2, 0.2, 0.5],
           "pose": {"position": [0.3, 0.3, 0.4], "orientation": [0, 0, 0, 1]}}
    plan = client.call("plan", {"obstacles": [box]})
    assert schemas.errors("Plan", plan) == []
    rep = plan["check"]
    assert not rep["ok"] and any("crate" in (c["a"], c["b"]) for c in rep["collisions"])
    assert "check" not in client.call("plan", {"check": False})


def test_persistent_obstacles_from_config(tmp_path):
    from daemon.client import Client
    from tests.conftest import start_daemon
    wall = {"name": "wall", "shape": "box", "size": [0.1, 2.0, 2.0], "robot": "panda",
            "pose": {"position": [0.35, 0.0, 0.5], "orientation": [0, 0, 0, 1]}}
    d, ep = start_daemon(tmp_path, obstacles=[wall])
    try:
        with Client([ep]) as c:
            rep = c.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": [0.0],
                                                                    "positions": [DEFAULT.tolist()]}})
            assert not rep["ok"] and any("wall" in (x["a"], x["b"]) for x in rep["collisions"])
            rep = c.call("check", {"robot": "ur5", "trajectory": {"joint_names": ["shoulder_pan_joint"], "t": [0.0],
                                                                  "positions": [[0.0]]}})
            assert rep["ok"]  # the wall belongs to the panda's cell only
    finally:
        d.stop()


def test_dmp_obstacle_coupling_on_the_panda_end_effector(client, daemon):
    demo = client.call("demos/add", panda_demo())["id"]
    model = client.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    panda = daemon.robots.get("panda")
    free = client.call("plan", {"model": model, "dt": 0.02, "check": False})
    X = as_array(free["positions"], "p")
    P, _ = panda.fk(panda.to_q(PANDA, X))
    centre = P[len(P) // 2] + [0.0, 0.0, -0.03]                 # just under the end effector's path
    ball = [{"name": "ball", "shape": "sphere", "size": [0.04], "pose": {"position": centre.tolist(), "orientation": [0, 0, 0, 1]}}]
    steer = client.call("plan", {"model": model, "dt": 0.02, "obstacles": ball, "coupling": {"reach": 0.05}})
    Ps, _ = panda.fk(panda.to_q(PANDA, as_array(steer["positions"], "p")))
    d_free = np.linalg.norm(P - centre, axis=1).min()
    d_steer = np.linalg.norm(Ps - centre, axis=1).min()
    assert d_free < 0.04 < d_steer, (d_free, d_steer)
    with pytest.raises(RemoteError, match="coupling"):
        client.call("plan", {"model": model, "coupling": True})     # no obstacles to avoid


def test_concurrent_plans_get_the_same_gate_verdict(client):
    """Four service workers share each robot's gate and IK: concurrent requests take turns, none garbles another."""
    from concurrent.futures import ThreadPoolExecutor
    model = client.call("learn", {"learner": "dmp", "demos": [client.call("demos/add", panda_demo())["id"]]})
    box = {"name": "crate", "shape": "box", "size": [0.3, 0.3, 0.3],
           "pose": {"position": [0.3, 0.3, 0.5], "orientation": [0, 0, 0, 1]}}
    reqs = [{"model": model["model"]["id"], "dt": 0.02, **({"obstacles": [box]} if i % 2 else {})} for i in range(12)]
    with ThreadPoolExecutor(6) as pool:
        reports = list(pool.map(lambda r: client.call("plan", r)["check"], reqs))
    free = {(r["ok"], r["collision_count"]) for r in reports[0::2]}
    boxed = {(r["ok"], r["collision_count"], tuple((c["index"], c["a"], c["b"]) for c in r["collisions"]))
             for r in reports[1::2]}
    assert len(free) == 1 and len(boxed) == 1, (free, boxed)
    assert next(iter(free))[0] and not next(iter(boxed))[0]          # the crate is in the sweep's way


def test_goals_and_starts_outside_a_joints_range_are_refused_before_planning(client):
    """Issue 43.3 (and 40's plan to [100]*7, which tied up the gate for seconds while an execution ran): a goal
    or start outside a joint's range is bad_request naming the field, the joint, the value and the range, at
    once; so is an execute whose first point is outside."""
    import time
    demo = client.call("demos/add", panda_demo())["id"]
    model = client.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    t0 = time.perf_counter()
    with pytest.raises(RemoteError) as e:
        client.call("plan", {"model": model, "goal": [100.0] * 7})
    took = time.perf_counter() - t0
    assert e.value.code == "bad_request" and e.value.message.startswith("goal[0]: panda_joint1 = 100 is outside")
    assert "[-2.8973, 2.8973]" in e.value.message and took < 0.5
    start = DEFAULT.copy()
    start[3] = 0.1                                  # joint 4 is at most -0.0698
    with pytest.raises(RemoteError) as e:
        client.call("plan", {"model": model, "start": start.tolist(), "goal": DEFAULT.tolist()})
    assert e.value.code == "bad_request" and e.value.message.startswith("start[3]: panda_joint4 = 0.1 is outside")
    t = np.linspace(0, 1, 11)
    X = np.tile(start, (11, 1))
    with pytest.raises(RemoteError) as e:
        client.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X}, "target": "panda"})
    assert e.value.code == "bad_request" and e.value.message.startswith("plan.positions[0][3]: panda_joint4")
    client.call("plan", {"model": model, "goal": (DEFAULT + 0.1).tolist()})   # inside: planned as before
