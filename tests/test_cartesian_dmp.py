"""Quaternion maps, the Cartesian DMP (positions + unit quaternions), on real EPFL demos and over Zenoh."""

import glob
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from daemon.codec import as_array
from daemon.learning import Demo, PlanRequest
from plugins.learners import quaternion as quat
from plugins.learners.cartesian_dmp import CartesianDmpLearner
from tests.conftest import need_shared
from tests.test_robot_services import panda_demo

RNG = np.random.default_rng(7)


def synthetic(T=400, duration=2.0, flip=False):
    t = np.linspace(0, duration, T)
    u = t / duration
    P = np.stack([0.3 * u, 0.2 * np.sin(np.pi * u), 0.1 * u ** 2], axis=1)
    r = np.stack([0.6 * np.sin(np.pi * u), 0.4 * (1 - np.cos(np.pi * u)), 0.8 * u], axis=1)
    Q = quat.exp(r)
    if flip:
        Q[1::3] *= -1          # the same rotations, signs flipped on input
    return Demo(t=t, positions=P, space="pose", frame="tool", orientations=Q)


def test_quaternion_maps_against_scipy():
    R = Rotation.random(200, random_state=1)
    q = R.as_quat()                                             # scipy is [x, y, z, w] too
    np.testing.assert_allclose(quat.log(q), R.as_rotvec(), atol=1e-12)
    back = quat.exp(quat.log(q))
    assert np.allclose(np.abs(np.einsum("ij,ij->i", back, q)), 1.0)
    a, b = R[:100], R[100:]
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", quat.mul(a.as_quat(), b.as_quat()), (a * b).as_quat())),
                               1.0, atol=1e-12)
    path = quat.continuous(np.where(RNG.random((50, 1)) < 0.5, -1, 1) * quat.exp(np.linspace(0, 1, 50)[:, None] * [0, 0, 2.0]))
    assert (np.einsum("ij,ij->i", path[1:], path[:-1]) > 0).all()


def test_angular_velocity_matches_the_quaternion_path():
    model, _ = CartesianDmpLearner().fit([synthetic()], {})
    plan = model.plan(PlanRequest(dt=0.001))
    Q, W = plan.extra["poses"]["orientations"], plan.extra["poses"]["velocities"][:, 3:]
    # space angular velocity from successive quaternions: ω ≈ log(q_{k+1} q̄_k)/dt
    w_fd = quat.log(quat.mul(Q[1:], quat.conj(Q[:-1]))) / 0.001
    np.testing.assert_allclose(0.5 * (W[1:] + W[:-1]), w_fd, atol=2e-3 * np.abs(W).max())


def test_reproduction_new_goals_and_sign_flips():
    demo = synthetic()
    model, fit = CartesianDmpLearner().fit([demo], {})
    assert fit["spring_position_rmse"] < 1e-4 and fit["spring_orientation_max_error_deg"] < 0.05
    flipped, fit2 = CartesianDmpLearner().fit([synthetic(flip=True)], {})
    np.testing.assert_allclose(flipped.inner.weights, model.inner.weights, atol=1e-9)
    goal_q = Rotation.from_euler("xyz", [0.3, -0.5, 1.0]).as_quat()
    plan = model.plan(PlanRequest.from_wire({"goal": {"position": [0.5, 0.1, 0.0], "orientation": goal_q.tolist()},
                                             "start": {"orientation": [0, 0, 0, 1.0]},
                                             "goal_tolerance": 1e-3, "dt": 0.01}))
    poses = plan.extra["poses"]
    assert plan.reached_goal and poses["goal_orientation_error"] < 1e-3 and poses["goal_position_error"] < 1e-3
    assert np.allclose(np.linalg.norm(poses["orientations"], axis=1), 1.0)
    # start == goal and start ≈ goal (1e-6 apart): a finite, still plan (no (g − y0) collapse or blow-up)
    for eps in (0.0, 1e-6):
        q = quat.exp(np.array([0.1, 0.2, 0.3]))
        q2 = quat.exp(np.array([0.1, 0.2, 0.3 + eps]))
        p = model.plan(PlanRequest.from_wire({"start": {"position": [0, 0, 0], "orientation": q.tolist()},
                                              "goal": {"position": [eps, 0, 0], "orientation": q2.tolist()}}))
        P = p.extra["poses"]["positions"]
        assert np.isfinite(P).all() and np.ptp(P[:, 1]) > 0.05      # the learned shape is still there
    # twice the duration: the same path, twice as slow
    slow = model.plan(PlanRequest.from_wire({"duration": 4.0, "dt": 0.02}))
    fast = model.plan(PlanRequest.from_wire({"duration": 2.0, "dt": 0.01}))
    np.testing.assert_allclose(slow.extra["poses"]["positions"], fast.extra["poses"]["positions"], atol=1e-9)


def test_replanning_mid_motion_keeps_the_path():
    model, _ = CartesianDmpLearner().fit([synthetic()], {})
    start = {"position": [0.1, 0.0, 0.0], "orientation": quat.exp(np.array([0.0, 0.0, 0.5])).tolist()}
    whole = model.plan(PlanRequest.from_wire({"start": start, "dt": 0.01}))
    k = 80
    poses = whole.extra["poses"]
    again = model.plan(PlanRequest.from_wire({
        "t0": float(whole.t[k]), "origin": start, "dt": 0.01,
        "start": {"position": poses["positions"][k].tolist(), "orientation": poses["orientations"][k].tolist()},
        "start_velocity": poses["velocities"][k].tolist()}))
    np.testing.assert_allclose(again.extra["poses"]["positions"], poses["positions"][k:], atol=1e-6)
    assert quat.angle_between(again.extra["poses"]["orientations"], poses["orientations"][k:]).max() < 1e-5


def test_reproduces_than_movement_primitives_at_least_as_well():
    """Property check against the anchor (its orientation form is Ude 2014, ours the log-error form)."""
    from movement_primitives.dmp import CartesianDMP
    demo = synthetic(T=500, duration=1.0)
    Y = np.hstack([demo.positions, demo.orientations[:, [3, 0, 1, 2]]])          # it is [w, x, y, z]
    mp = CartesianDMP(execution_time=1.0, dt=0.002, n_weights_per_dim=25, int_dt=0.001)
    mp.imitate(demo.t, Y)
    _, Ymp = mp.open_loop()
    n = min(len(Ymp), len(demo.t))
    mp_pos = np.sqrt(((Ymp[:n, :3] - demo.positions[:n]) ** 2).sum(1).mean())
    mp_ang = np.degrees(quat.angle_between(Ymp[:n, [4, 5, 6, 3]], demo.orientations[:n])).max()
    model, fit = CartesianDmpLearner().fit([demo], {"n_bases": 25})
    assert fit["spring_position_rmse"] <= mp_pos and fit["spring_orientation_max_error_deg"] <= mp_ang, (fit, mp_pos, mp_ang)


def epfl_demos():
    """The EPFL LASA 3-D kinesthetic demos, with time stamps rebuilt across recording holes (benches.data)."""
    from benches.data import epfl_file
    folder = need_shared("epfl_kuka_3d_kinesthetic")
    return [(t, P) for f in sorted(glob.glob(str(folder / "*.mat"))) for t, P, _ in epfl_file(Path(f))]


def test_epfl_demos_reproduce_within_2mm_and_1deg():
    demos = epfl_demos()
    assert len(demos) == 86
    worst_p, worst_a = 0.0, 0.0
    for t, P in demos:
        u = t / t[-1]
        r = np.stack([0.6 * np.sin(np.pi * u), 0.4 * (1 - np.cos(np.pi * u)), 0.8 * u], axis=1)   # smooth rotation
        demo = Demo(t=t, positions=P, space="pose", frame="tool", orientations=quat.exp(r))
        _, fit = CartesianDmpLearner().fit([demo], {})          # "auto" picks trajectory regression here
        worst_p, worst_a = max(worst_p, fit["spring_position_rmse"]), max(worst_a, fit["spring_orientation_max_error_deg"])
    assert worst_p < 2e-3 and worst_a < 1.0, (worst_p, worst_a)


def test_pose_plan_on_panda_over_zenoh(client, daemon):
    joints = panda_demo()
    panda = daemon.robots.get("panda")
    X = np.asarray(joints["positions"])
    P, R = panda.fk(panda.to_q(joints["joint_names"], X), "panda_hand_tcp")
    demo = {"robot": "panda", "space": "pose", "frame": "panda_hand_tcp", "t": joints["t"], "positions": P,
            "orientations": Rotation.from_matrix(R).as_quat()}
    demo_id = client.call("demos/add", demo)["id"]
    learned = client.call("learn", {"learner": "cartesian_dmp", "demos": [demo_id]})
    assert learned["model"]["space"] == "pose" and learned["fit"]["position_rmse"] < 1e-3
    goal = {"position": (P[-1] + [0.0, 0.0, 0.03]).tolist(), "orientation": Rotation.from_matrix(R[-1]).as_quat().tolist()}
    plan = client.call("plan", {"goal": goal, "dt": 0.05, "seed": X[0].tolist()})
    Xp = as_array(plan["positions"], "positions")
    assert plan["joint_names"][:7] == joints["joint_names"] and Xp.shape[1] == len(plan["joint_names"])
    assert plan["check"]["ok"], plan["check"]
    Pp, _ = panda.fk(panda.to_q(plan["joint_names"], Xp), "panda_hand_tcp")
    np.testing.assert_allclose(Pp, as_array(plan["poses"]["positions"], "p"), atol=2e-3)
    # a goal out of reach: the report lists the unreachable poses and the plan is not ok
    far = client.call("plan", {"goal": {"position": [2.0, 0.0, 0.5]}, "dt": 0.1})
    assert not far["check"]["ok"] and far["check"]["unreachable"]
    # bounded: every pose past the reach took 30 cold restarts (630 here, 4.5 s of CPU)
    from daemon.ik import PATH_RESTART_BUDGET
    assert daemon.robots.ik("panda", "panda_hand_tcp").restarts_used <= PATH_RESTART_BUDGET


def test_pose_demo_checks_name_the_field(client):
    from daemon.client import RemoteError
    demo = synthetic()
    bad = {"space": "pose", "frame": "tool", "t": demo.t, "positions": demo.positions,
           "orientations": demo.orientations * 2}
    with pytest.raises(RemoteError, match="orientations"):
        client.call("demos/add", bad)
    ok = client.call("demos/add", {**bad, "orientations": demo.orientations})["id"]
    model = client.call("learn", {"learner": "cartesian_dmp", "demos": [ok]})["model"]["id"]
    with pytest.raises(RemoteError, match="goal.orientation"):
        client.call("plan", {"model": model, "goal": {"orientation": [0, 0, 0, 3]}})
    plan = client.call("plan", {"model": model})
    assert plan["joint_names"] == ["x", "y", "z"] and "check" not in plan


def test_obstacle_coupling_steers_the_cartesian_path_around_a_sphere():
    t = np.linspace(0, 2.0, 200)
    u = t / 2.0
    s = 10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5
    P = np.stack([0.5 * s, 0.01 * np.sin(np.pi * u), np.zeros_like(s)], axis=1)
    demo = Demo(t=t, positions=P, space="pose", frame="tool", orientations=np.tile([0, 0, 0, 1.0], (200, 1)))
    model, _ = CartesianDmpLearner().fit([demo], {})
    ball = [{"name": "ball", "shape": "sphere", "size": [0.05], "pose": {"position": [0.25, 0.0, 0.0]}}]
    free = model.plan(PlanRequest.from_wire({"obstacles": ball, "dt": 0.01}))
    steer = model.plan(PlanRequest.from_wire({"obstacles": ball, "coupling": True, "dt": 0.01,
                                              "goal_tolerance": 2e-3, "max_duration": 6.0}))
    dist = lambda plan: np.linalg.norm(plan.extra["poses"]["positions"] - [0.25, 0, 0], axis=1).min()  # noqa: E731
    assert dist(free) < 0.05 < dist(steer), (dist(free), dist(steer))
    assert steer.reached_goal
    with pytest.raises(Exception, match="coupling.gamma"):
        model.plan(PlanRequest.from_wire({"obstacles": ball, "coupling": {"gamma": -1}}))


def panda_recordings():
    import scipy.io as sio
    path = need_shared("panda_comanipulation/Panda_CoManipulation_Data/17/symbol_data.mat")
    m = sio.loadmat(str(path))
    return [m["symbol_data"][0, k]["pos"].T for k in range(m["symbol_data"].shape[1])]


def test_panda_1khz_recordings_reproduce_within_1mm():
    """Hand-guided Panda tracing a symbol at 1 kHz, 5.5–17.7 s with pauses: every recording reproduced."""
    for P in panda_recordings():
        t = np.arange(len(P)) * 0.001
        demo = Demo(t=t, positions=P, space="pose", frame="panda_EE", orientations=np.tile([1.0, 0, 0, 0], (len(P), 1)))
        _, fit = CartesianDmpLearner().fit([demo], {})
        assert fit["spring_position_rmse"] < 1e-3, fit


def test_a_demo_rotating_more_than_180_degrees_is_reproduced():
    """Found: a demo rotating 270° reproduced with 19.6° RMSE (167° worst): the quaternion log took the short
    way. The log error is now continuous past 180°, and a plan keeps the demo's way round."""
    T = 300
    t = np.linspace(0, 3.0, T)
    s = t / t[-1]
    ang = np.radians(270) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    Q = np.stack([np.zeros(T), np.zeros(T), np.sin(ang / 2), np.cos(ang / 2)], axis=1)
    P = np.stack([0.3 + 0.1 * s, 0.1 * np.sin(np.pi * s), 0.4 + 0 * s], axis=1)
    demo = Demo(t=t, positions=P, space="pose", frame="tool", orientations=Q)
    model, fit = CartesianDmpLearner().fit([demo], {})
    assert fit["spring_orientation_rmse_deg"] < 1.0 and fit["spring_orientation_max_error_deg"] < 3.0, fit
    plan = model.plan(PlanRequest.from_wire({"dt": 0.01}))
    Qp = plan.extra["poses"]["orientations"]
    yaw = np.unwrap(2 * np.arctan2(Qp[:, 2], Qp[:, 3]))
    assert yaw[-1] - yaw[0] == pytest.approx(np.radians(270), abs=np.radians(1))      # the long way, as shown
    assert np.all(np.diff(yaw) > -1e-6)                                              # never back


def test_auto_regression_judges_orientation_too():
    """Found: the auto regression's error ignored orientation, so a pose fit could stay on ridge while its
    orientation reproduced badly."""
    from plugins.learners.dmp import AUTO_TOLERANCE, relative_error
    good_position_bad_orientation = {"spring_position_rmse": 1e-5, "range": 0.5, "spring_orientation_rmse_deg": 5.0}
    assert relative_error(good_position_bad_orientation) > AUTO_TOLERANCE
    assert relative_error({"spring_position_rmse": 1e-5, "range": 0.5, "spring_orientation_rmse_deg": 0.01}) <= AUTO_TOLERANCE
