"""dfki-ric/movement_primitives' ProMP test (test/test_promp.py, ``test_promp``), ported: its 20 demos of a
phase-jittered sine and cosine, 15 weights per dimension; the peer library as the control."""

import numpy as np
import pytest

from daemon.learning import Demo, PlanRequest
from plugins.learners.promp import ProMpLearner

mp = pytest.importorskip("movement_primitives.promp", reason="the peer library (movement_primitives) is absent")


def peer_demos(n_demos=20, n_steps=51):
    rs = np.random.RandomState(10)
    T = np.linspace(0.0, 1.0, n_steps)
    Y = np.empty((n_demos, n_steps, 2))
    for i in range(n_demos):
        Y[i, :, 0] = np.sin(2 * np.pi * T + rs.randn() * 0.3)
        Y[i, :, 1] = 0.5 + np.cos(2 * np.pi * T + rs.randn() * 0.5)
    return T, Y


def test_the_plans_std_is_the_demos_spread():
    """Peer: its trajectory std is the demos' empirical std, 0.975× (median). motiond's std adds a smoothness
    prior (so a via point off the demos can be met with few demos); it counted as much as all the demos
    together, however many there were: 1.069× median, 2.2× at most here (issue 44 measured up to 7.8× on
    other demos). It now weighs one pseudo-demo against the N − 1 the demos give: 1.005×, at most 1.10×."""
    T, Y = peer_demos()
    emp = Y.std(axis=0, ddof=1)
    promp = mp.ProMP(n_dims=2, n_weights_per_dim=15)
    promp.imitate(np.tile(T, (len(Y), 1)), Y)
    ratio_peer = np.sqrt(promp.var_trajectory(T)) / emp
    assert 0.9 < np.median(ratio_peer) < 1.05                                 # the control
    model, _ = ProMpLearner().fit([Demo(t=T, positions=y, joint_names=["a", "b"]) for y in Y], {"n_bases": 15})
    plan = model.plan(PlanRequest.from_wire({"dt": 0.02}))
    ratio = plan.extra["std"][: len(T)] / emp
    assert 0.97 < np.median(ratio) < 1.03 and ratio.max() < 1.2, (np.median(ratio), ratio.max())
    mean = np.mean(Y, axis=0)
    assert np.linalg.norm(plan.positions[: len(T)] - mean) / len(T) < 0.01     # the peer's bound on the mean


def test_certain_conditioning_on_the_start():
    """Peer (test_conditional_promps.py, test_certain_conditioning): 100 demos of its 1-D trajectory distribution,
    50 weights; the mean is the demos' mean (decimal 3) with a spread at the start; conditioned on a start from -1
    to 2.5 held exactly, the plan starts there (decimal 7) with no spread left there (decimal 7)."""
    from movement_primitives.data import generate_1d_trajectory_distribution
    T, Y = generate_1d_trajectory_distribution(100, 101)
    promp = mp.ProMP(n_dims=1, n_weights_per_dim=50)
    promp.imitate([T] * 100, Y)
    np.testing.assert_array_almost_equal(promp.mean_trajectory(T), Y.mean(axis=0), decimal=3)      # the control
    model, _ = ProMpLearner().fit([Demo(t=T, positions=y, joint_names=["y"]) for y in Y], {"n_bases": 50})
    free = model.plan(PlanRequest.from_wire({"dt": 0.01}))
    np.testing.assert_array_almost_equal(free.positions[: len(T)], Y.mean(axis=0), decimal=3)
    assert free.extra["std"][0, 0] > 0
    for y0 in np.linspace(-1, 2.5, 7):
        c = model.plan(PlanRequest.from_wire({"dt": 0.01, "start": [float(y0)], "start_std": 1e-9}))
        assert abs(c.positions[0, 0] - y0) < 1.5e-7, (y0, c.positions[0, 0])
        assert c.extra["std"][0, 0] ** 2 < 1.5e-7
