"""ProMP: oracle against movement_primitives' ProMP where the maths coincide; conditioning properties; over Zenoh."""

import numpy as np
import pytest

from daemon.client import RemoteError
from daemon.codec import as_array
from daemon.learning import Demo, PlanRequest
from plugins.learners.promp import ProMpLearner, bases


def skill(n_demos=12, T=150, n=3, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_demos):
        t = np.linspace(0, 2.0, T)
        z = t / 2.0
        amp = rng.normal(1.0, 0.2, n)
        off = rng.normal(0.0, 0.05, n)
        y = off + amp * np.sin(np.pi * z)[:, None] * np.arange(1, n + 1) * 0.3 + 0.5 * z[:, None]
        out.append(Demo(t=t, positions=y, joint_names=[f"j{i}" for i in range(n)]))
    return out


def test_oracle_weights_and_conditioning_match_movement_primitives():
    from movement_primitives.promp import ProMP
    demos = skill()
    model, fit = ProMpLearner().fit(demos, {"n_bases": 10, "ridge": 0.0})
    mp = ProMP(n_dims=3, n_weights_per_dim=10)
    w_mp = mp.weights(demos[0].t / demos[0].t[-1], demos[0].positions)
    phi = bases(demos[0].t / demos[0].t[-1], 10, 0.7)
    w_ours = np.linalg.solve(phi.T @ phi, phi.T @ demos[0].positions).T.reshape(-1)
    np.testing.assert_allclose(w_ours, w_mp, atol=1e-6)
    # condition on one via point: the same weight Gaussian, mean trajectory and variance
    mp.from_weight_distribution(model.mean, model.cov)
    y_via, std = np.array([0.2, 0.5, 0.9]), 0.01
    cond = mp.condition_position(y_via, y_cov=np.eye(3) * std ** 2, t=0.6, t_max=2.0)
    mean, cov = model.conditioned(np.array([0.3]), y_via[None, :], np.full((1, 3), std))
    np.testing.assert_allclose(mean, cond.weight_mean, atol=1e-9)
    np.testing.assert_allclose(cov, cond.weight_cov, atol=1e-9)
    plan = model.plan(PlanRequest.from_wire({"via_points": [{"t": 0.6, "positions": y_via.tolist(), "std": std}],
                                             "dt": 0.02}))
    z = plan.t / 2.0
    np.testing.assert_allclose(plan.positions, cond.mean_trajectory(z), atol=1e-9)
    np.testing.assert_allclose(plan.extra["std"] ** 2, cond.var_trajectory(z), atol=1e-9)


def test_via_points_start_goal_and_std():
    model, fit = ProMpLearner().fit(skill(), {})
    assert fit["rmse"] < 3e-3 and fit["demos"] == 12
    free = model.plan(PlanRequest.from_wire({"dt": 0.01}))
    assert free.extra["std"].shape == free.positions.shape and (free.extra["std"] > 0).all()
    via = [0.3, 0.9, 1.4]
    plan = model.plan(PlanRequest.from_wire({"via_points": [{"t": 1.0, "positions": via}], "start": [0.0, 0.0, 0.0],
                                             "goal": [0.5, 0.5, 0.5], "goal_tolerance": 0.01, "dt": 0.01}))
    k = 100
    assert np.abs(plan.positions[k] - via).max() < 1e-3
    assert np.abs(plan.positions[0]).max() < 1e-3 and plan.reached_goal
    assert (plan.extra["std"][k] < 0.1 * free.extra["std"][k]).all()        # conditioning removes the spread there
    again, _ = ProMpLearner().fit(skill(), {})
    np.testing.assert_array_equal(again.cov, model.cov)                      # deterministic
    fine = model.plan(PlanRequest.from_wire({"dt": 0.0005}))
    np.testing.assert_allclose(fine.velocities[1:-1], np.gradient(fine.positions, fine.t, axis=0)[1:-1], atol=1e-3)


def test_params_and_requests_are_checked():
    with pytest.raises(Exception, match="params.overlap"):
        ProMpLearner().fit(skill(3), {"overlap": 1.5})
    model, _ = ProMpLearner().fit(skill(3), {})
    with pytest.raises(Exception, match=r"via_points\[0\].t"):
        model.plan(PlanRequest.from_wire({"via_points": [{"t": 5.0, "positions": [0, 0, 0]}]}))
    with pytest.raises(Exception, match=r"via_points\[0\].positions"):
        model.plan(PlanRequest.from_wire({"via_points": [{"t": 1.0, "positions": [0, 0]}]}))


def test_promp_over_zenoh(client):
    ids = [client.call("demos/add", {"t": d.t, "joint_names": d.joint_names, "positions": d.positions})["id"]
           for d in skill(6)]
    with pytest.raises(RemoteError, match="at least 2"):
        client.call("learn", {"learner": "promp", "demos": ids[:1]})
    model = client.call("learn", {"learner": "promp", "demos": ids, "params": {"n_bases": 15}})["model"]["id"]
    plan = client.call("plan", {"model": model, "via_points": [{"t": 1.0, "positions": [0.3, 0.9, 1.4], "std": 0.001}]})
    Y, S = as_array(plan["positions"], "p"), as_array(plan["std"], "std")
    assert Y.shape == S.shape and np.abs(Y[50] - [0.3, 0.9, 1.4]).max() < 0.005


def test_promp_on_the_panda_recordings():
    """Six 1 kHz recordings of one traced symbol (same path, very different timing), x, y, z as DoFs."""
    from tests.test_cartesian_dmp import panda_recordings
    demos = [Demo(t=np.arange(len(P)) * 0.001, positions=P, joint_names=["x", "y", "z"]) for P in panda_recordings()]
    model, fit = ProMpLearner().fit(demos, {"n_bases": 30})
    free = model.plan(PlanRequest.from_wire({"dt": 0.01}))
    std = free.extra["std"][:, :2].max(axis=1)
    assert std[0] < 0.5 * std[len(std) // 2]                 # the fixed start is surer than the middle
    via = demos[0].positions[len(demos[0].t) // 2]
    plan = model.plan(PlanRequest.from_wire({"via_points": [{"t": 0.5 * model.duration, "positions": via.tolist(),
                                                             "std": 1e-4}], "dt": 0.01}))
    k = int(round(0.5 * model.duration / 0.01))
    assert np.abs(plan.positions[k] - via).max() < 1e-3


def reach7(n_demos, seed=0):
    """Noisy demos of a 7-DoF reach (as in the finding)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2.0, 101)
    s = t / 2.0
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    goal = np.linspace(0.3, 0.9, 7)
    return [Demo(t=t, positions=mj[:, None] * (goal + rng.normal(0, 0.02, 7)) + rng.normal(0, 0.003, (101, 7))
                 + 0.05 * np.sin(np.pi * s)[:, None] * rng.normal(0, 1, 7), joint_names=[f"j{i}" for i in range(7)])
            for _ in range(n_demos)]


@pytest.mark.parametrize("n_demos", [2, 6])
def test_a_via_point_off_the_demos_is_met_within_its_std_with_few_demos(n_demos):
    """Found: 6 noisy demos, a via point 0.05 rad off (std 1e-4): the conditioned mean missed it by 0.064 rad,
    the maximum-likelihood covariance of 6 demos having rank 5. With the smoothness prior it is met, from as
    few as 2 demos, and the plan reports each condition's residual."""
    demos = reach7(n_demos)
    model, _ = ProMpLearner().fit(demos, {"n_bases": 20})
    mid = np.mean([d.positions[50] for d in demos], axis=0)
    via = mid + 0.05
    start, goal = np.zeros(7), np.linspace(0.3, 0.9, 7) + 0.02
    plan = model.plan(PlanRequest.from_wire({"via_points": [{"t": 1.0, "positions": via.tolist(), "std": 1e-4}],
                                             "start": start.tolist(), "goal": goal.tolist(), "dt": 0.02}))
    assert np.abs(plan.positions[50] - via).max() < 3e-4
    assert np.abs(plan.positions[0] - start).max() < 3e-4 and np.abs(plan.positions[-1] - goal).max() < 3e-4
    met = {c["kind"]: c for c in plan.extra["conditions"]}
    assert set(met) == {"via_points[0]", "start", "goal"}
    assert all((c["residual"] <= 3 * c["std"]).all() for c in met.values())


def test_start_velocity_is_conditioned_on_not_ignored():
    """Found: start_velocity was silently ignored by promp."""
    model, _ = ProMpLearner().fit(reach7(4), {"n_bases": 20})
    v0 = np.full(7, 0.2)
    plan = model.plan(PlanRequest.from_wire({"start_velocity": v0.tolist(), "dt": 0.01}))
    assert np.abs(plan.velocities[0] - v0).max() < 1e-3
    assert "start_velocity" in {c["kind"] for c in plan.extra["conditions"]}
