"""dfki-ric/movement_primitives' own DMP tests (test/test_dmp.py), ported as assertions on motiond's DMP learner
with the same inputs, the peer library run beside it as the control (it is a test dependency).

motiond's default plan arrives *on time*, at rest with zero acceleration (a robot must be able to stop where the
plan ends); the peer's ``open_loop`` is the plain spring. Where the peer's assertion is about the plain spring, it
is asserted on ``arrival: asymptotic``; where it is about arriving, on the default. The deliberate deviations are
asserted as such (with their numbers) and listed in docs/learners.md, "Agreement with the peers"."""

import numpy as np
import pytest

from daemon.learning import Demo, PlanRequest
from plugins.learners.dmp import DmpLearner

mp = pytest.importorskip("movement_primitives.dmp", reason="the peer library (movement_primitives) is absent")

DT = 0.001
T = np.arange(0.0, 1.0 + DT, DT)
#: test_dmp1d_imitation and test_dmp2d_imitation: the demo, the peer's weights per dimension, a new start and goal
CASES = {
    "1d": (np.cos(2 * np.pi * T)[:, None], 30, [1.0], [0.5]),
    "2d": (np.stack([np.cos(2.5 * np.pi * T), 0.5 + np.cos(1.5 * np.pi * T)], axis=1), 100, [1.0, 1.5], [0.2, 0.3]),
}


def learn(t, Y, **params):
    return DmpLearner().fit([Demo(t=t, positions=Y, joint_names=[f"j{i}" for i in range(Y.shape[1])])], params)


def plan(model, **req):
    return model.plan(PlanRequest.from_wire(req))


def peer(Y, n_weights, start=None, goal=None):
    """The peer's reproduction of Y and its plan from ``start`` to ``goal`` over the execution time."""
    dmp = mp.DMP(n_dims=Y.shape[1], execution_time=1.0, dt=DT, n_weights_per_dim=n_weights)
    dmp.imitate(T, Y)
    dmp.configure(start_y=Y[0], goal_y=Y[-1])
    _, same = dmp.open_loop()
    dmp.configure(start_y=np.array(start), goal_y=np.array(goal))
    _, new = dmp.open_loop(run_t=1.0)
    return same, new


@pytest.mark.parametrize("formulation", ["pastor2009", "ijspeert2013"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_dmp_imitation(case, formulation):
    """Peer: reproduction within decimal 2 (|error| < 0.015); a new start and goal hit at the ends (decimal 4 / 3).
    motiond, the plain spring: 5.2e-4 (1-D) and 1.4e-4 (2-D) against the peer's 6.3e-3 and 1.0e-2. The default
    plan lands at rest with zero acceleration, where the 1-D demo ends at rest but accelerating (−4π² rad/s²)
    and the 2-D one moving (−7.9 rad/s): 0.055 and 0.47 off over the landing — a deviation on purpose, and
    the fit report says it (its ``max_error`` is the default plan's; before, it reported the spring's 5.7e-4)."""
    Y, n_weights, start, goal = CASES[case]
    same_peer, new_peer = peer(Y, n_weights, start, goal)
    np.testing.assert_array_almost_equal(same_peer, Y, decimal=2)          # the control: the peer's own claim
    model, report = learn(T, Y, n_bases=n_weights, formulation=formulation)
    spring = plan(model, dt=DT, arrival="asymptotic").positions[: len(T)]
    np.testing.assert_array_almost_equal(spring, Y, decimal=2)
    assert np.abs(spring - Y).max() < np.abs(same_peer - Y).max()            # closer than the peer
    default = plan(model, dt=DT).positions
    assert np.abs(default - Y).max() == pytest.approx(max(report["max_error"]), rel=1e-3)    # the report is true
    assert np.abs(default[-1] - Y[-1]).max() < 1e-9
    k = len(T) - 1
    new = plan(model, dt=DT, start=start, goal=goal)
    np.testing.assert_array_almost_equal(new.positions[0], start, decimal=4)
    np.testing.assert_array_almost_equal(new.positions[k], goal, decimal=4)  # on time: tighter than the peer's 3
    late = plan(model, dt=DT, start=start, goal=goal, arrival="asymptotic")
    off = np.abs(late.positions[k] - goal).max()
    if formulation == "ijspeert2013":     # the peer's form: its number (1.7e-4, 1.1e-4 vs the peer's 7.9e-5, 2.7e-4)
        np.testing.assert_array_almost_equal(late.positions[k], goal, decimal=3)
    else:                                 # Pastor's start term slows the plain spring: 0.012, 0.0049 (why on_time)
        assert 1e-3 < off < 0.02, off
    assert np.abs(new_peer[-1] - goal).max() < 1.5e-3


@pytest.mark.parametrize("formulation, arrival, bound", [("pastor2009", "on_time", 1e-9), ("ijspeert2013", "on_time", 1e-9),
                                                         ("ijspeert2013", "asymptotic", 1e-4),
                                                         ("pastor2009", "asymptotic", 0.03)])
def test_dmp_steps(formulation, arrival, bound):
    """Peer: a DMP with zero weights from 0 to 1 over 1 s is within 1e-4 of its goal after 101 steps of 10 ms
    (4.48e-5). motiond: exact on time; the plain spring in the peer's form 4.48e-5, the same number; in Pastor's
    form (the default formulation) 0.024 — its start term pulls back while the phase decays, which is why the
    default plan arrives on time."""
    sd = mp.DMP(n_dims=1, execution_time=1.0, dt=0.01)
    sd.configure(start_y=np.zeros(1), goal_y=np.ones(1), start_yd=np.zeros(1))
    y, yd = np.zeros(1), np.zeros(1)
    for _ in range(101):
        y, yd = sd.step(y, yd)
    assert abs(1 - y[0]) < 1e-4                                            # the control
    s = np.linspace(0, 1, 101)[:, None]
    model, _ = learn(np.linspace(0, 1, 101), s, formulation=formulation)
    zero = model.with_parameters(np.zeros(model.weights.size))
    r = plan(zero, start=[0.0], goal=[1.0], dt=0.01, duration=1.0, max_duration=1.5, goal_tolerance=1e-12,
             arrival=arrival)
    k = min(101, len(r.positions) - 1)
    assert abs(1 - r.positions[k][0]) < bound
    if bound == 0.03:
        assert abs(1 - r.positions[k][0]) > 1e-3                           # the deviation is what the docs say


@pytest.mark.parametrize("formulation, arrival", [("ijspeert2013", "asymptotic"), ("pastor2009", "asymptotic"),
                                                   ("pastor2009", "on_time")])
def test_set_current_time(formulation, arrival):
    """Peer: a zero-weight DMP from 0 to 1 over 1 s, its clock set to 0.5 s with y = 0 at rest, stepped to
    1.15 s: 2.70e-3 from the goal. motiond replans from the same state at ``t0 = 0.5`` (``origin`` where the
    movement began): the plain spring in the peer's form gives the peer's number (to 1e-8), Pastor's form 0.0148
    (its start term, the documented deviation), and the default plan is at the goal at τ, at rest."""
    sd = mp.DMP(n_dims=1, execution_time=1.0, dt=0.01)
    sd.configure(start_y=np.zeros(1), goal_y=np.ones(1), start_yd=np.zeros(1))
    sd.t = 0.5
    y, yd = np.zeros(1), np.zeros(1)
    while sd.t < 1.15 - 1e-9:
        y, yd = sd.step(y, yd)
    peer_off = abs(1 - y[0])
    assert 1e-3 < peer_off < 5e-3                                          # the control
    s = np.linspace(0, 1, 101)[:, None]
    model, _ = learn(np.linspace(0, 1, 101), s, formulation=formulation)
    zero = model.with_parameters(np.zeros(model.weights.size))
    r = plan(zero, start=[0.0], goal=[1.0], origin=[0.0], t0=0.5, dt=0.01, duration=1.0, max_duration=1.5,
             goal_tolerance=1e-12, arrival=arrival)
    assert abs(r.t[0] - 0.5) < 1e-12
    if arrival == "on_time":
        assert abs(r.t[-1] - 1.0) < 1e-9 and abs(1 - r.positions[-1][0]) < 1e-9
        assert abs(r.velocities[-1][0]) < 1e-9
        return
    k = int(np.argmin(np.abs(r.t - 1.15)))
    off = abs(1 - r.positions[k][0])
    if formulation == "ijspeert2013":
        assert abs(off - peer_off) < 1e-6, (off, peer_off)
    else:
        assert 0.01 < off < 0.02, off


def test_dmp1d_random_weights_end_at_the_goal():
    """Peer (test_dmp1d): 6 random weights of scale 200, from 0 to 1 at dt 0.05, run for twice the execution time:
    41 samples from the start, the last within decimal 3 of the goal. motiond's weights are on normalised
    features; the same draw, scaled to the same forcing energy, ends on the goal on time and asymptotically."""
    rng = np.random.RandomState(0)
    dmp = mp.DMP(n_dims=1, execution_time=1.0, dt=0.05, n_weights_per_dim=6)
    dmp.configure(start_y=np.zeros(1), goal_y=np.ones(1))
    dmp.forcing_term.weights_ = 200 * rng.randn(*dmp.forcing_term.weights_.shape)    # (0.9.1 spells it weights_)
    t_peer, Y_peer = dmp.open_loop(run_t=2.0)
    assert Y_peer.shape == (41, 1) and abs(Y_peer[-1, 0] - 1) < 1.5e-3
    s = np.linspace(0, 1, 21)[:, None]
    model, _ = learn(np.linspace(0, 1, 21), s, n_bases=6, formulation="ijspeert2013")
    w = np.random.RandomState(0).randn(6) * 200 / 156.25        # the peer's forcing is not divided by K
    for arrival in ("on_time", "asymptotic"):
        r = plan(model.with_parameters(w), start=[0.0], goal=[1.0], dt=0.05, duration=1.0, max_duration=2.0,
                 goal_tolerance=1e-12, arrival=arrival)
        assert r.positions[0, 0] == 0.0 and abs(r.positions[-1, 0] - 1) < 1.5e-3, (arrival, r.positions[-1])
        assert r.t[-1] <= 2.0 + 1e-9


def _sigmoid_pose_demo():
    """The peers' Cartesian test demo (test_cartesian_dmp.py): a sigmoid in y, the axis of a 45° rotation swung
    from y to z, 1001 samples over 1 s."""
    from pytransform3d import rotations as pr
    Y = np.zeros((len(T), 7))
    sig = 0.5 * (np.tanh(1.5 * np.pi * (T - 0.5)) + 1.0)
    Y[:, 0], Y[:, 1], Y[:, 2] = 0.6, -0.2 + 0.4 * sig, 0.45
    a, b = np.array([0.0, 1.0, 0.0, 0.25 * np.pi]), np.array([0.0, 0.0, 1.0, 0.25 * np.pi])
    for i in range(len(T)):
        aa = (1.0 - sig[i]) * a + sig[i] * b
        aa[:3] /= np.linalg.norm(aa[:3])
        Y[i, 3:] = pr.quaternion_from_axis_angle(aa)
    return Y


def test_cartesian_dmp_imitation_new_goals_and_a_half_turn():
    """Peer (test_imitate_cartesian_dmp): reproduction within decimal 2. motiond: 2.4 mm and 0.5° (the default
    plan); a new position goal and a goal turned 180° about z are reached at τ exactly on time, where the plain
    spring was 3.7 mm and 0.081 rad off (the Cartesian plan had no on-time arrival: issue 44 measured 2.5 mm
    and 0.079 rad)."""
    from plugins.learners import quaternion as quat
    from plugins.learners.cartesian_dmp import CartesianDmpLearner
    Y = _sigmoid_pose_demo()
    dmp = mp.CartesianDMP(execution_time=1.0, dt=DT, n_weights_per_dim=10, int_dt=0.0001)
    dmp.imitate(T, Y, allow_final_velocity=True)
    dmp.configure(start_y=Y[0], goal_y=Y[-1])
    np.testing.assert_array_almost_equal(dmp.open_loop()[1], Y, decimal=2)                # the control
    xyzw = Y[:, [4, 5, 6, 3]]
    demo = Demo(t=T, positions=Y[:, :3], orientations=xyzw, space="pose", frame="tool")
    model, fit = CartesianDmpLearner().fit([demo], {"n_bases": 10})
    r = plan(model, dt=DT)
    P, Q = r.extra["poses"]["positions"], r.extra["poses"]["orientations"]
    np.testing.assert_array_almost_equal(P, Y[:, :3], decimal=2)
    assert np.degrees(quat.angle_between(Q, xyzw)).max() < 1.0
    assert np.linalg.norm(P - Y[:, :3], axis=1).max() == pytest.approx(fit["position_max_error"], rel=1e-3)
    k = len(T) - 1
    new_p = (Y[-1, :3] + [0.1, -0.1, 0.05]).tolist()
    half_turn = quat.mul(np.array([0.0, 0.0, 1.0, 0.0]), xyzw[-1])
    for goal in ({"position": new_p}, {"orientation": half_turn.tolist()}):
        on_time = plan(model, dt=DT, goal=goal).extra["poses"]
        late = plan(model, dt=DT, goal=goal, arrival="asymptotic").extra["poses"]
        want_p = np.array(goal.get("position", Y[-1, :3]))
        want_q = np.array(goal.get("orientation", xyzw[-1]))[None, :]
        assert np.linalg.norm(on_time["positions"][k] - want_p) < 1e-9
        assert quat.angle_between(on_time["orientations"][k:k + 1], want_q)[0] < 1e-6
        late_off = max(np.linalg.norm(late["positions"][k] - want_p),
                       quat.angle_between(late["orientations"][k:k + 1], want_q)[0])
        assert late_off > 1e-3                       # the plain spring is still on its way (what on time fixes)
