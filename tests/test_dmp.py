import numpy as np
import pytest

from daemon.errors import BadRequest
from daemon.learning import Demo, PlanRequest
from plugins.learners.dmp import DmpLearner, spring_response
from tests.conftest import reach_demo, wave_demo


def fit(msg, **params):
    d = Demo.from_wire(msg, demo_id="d-test")
    return DmpLearner().fit([d], params)


def rel_rmse(model, msg, dt=None):
    t, q = msg["t"], msg["positions"]
    p = model.plan(PlanRequest(dt=dt or (t[1] - t[0])))
    ref = np.stack([np.interp(p.t, t, q[:, j]) for j in range(q.shape[1])], 1)
    return (np.sqrt(((p.positions - ref) ** 2).mean(0)) / np.ptp(q, 0)).max()


def test_spring_response_is_exact_against_an_ode_solver():
    from scipy.integrate import solve_ivp
    om, h = 6.0, 0.01
    tt = np.arange(301) * h
    u = np.stack([5 * np.sin(3 * tt), np.cos(tt)], 1)
    e, v, a = spring_response(np.array([1.0, -0.5]), np.array([0.3, 2.0]), u, om, h, tt)

    def f(t, x):
        ui = np.array([np.interp(t, tt, u[:, 0]), np.interp(t, tt, u[:, 1])])
        return np.concatenate([x[2:], ui - 2 * om * x[2:] - om * om * x[:2]])
    sol = solve_ivp(f, (0, 3), [1, -0.5, 0.3, 2.0], t_eval=tt, rtol=1e-10, atol=1e-12, max_step=h / 4)
    assert np.abs(sol.y[:2].T - e).max() < 1e-6 and np.abs(sol.y[2:].T - v).max() < 1e-5


@pytest.mark.parametrize("formulation", ["pastor2009", "ijspeert2013", "ijspeert2013_noscale"])
@pytest.mark.parametrize("make", [reach_demo, wave_demo])
def test_reproduction_under_one_percent(formulation, make):
    msg = make()
    model, report = fit(msg, formulation=formulation)
    assert rel_rmse(model, msg) < 0.01
    assert (np.array(report["rmse"]) / np.array(report["range"])).max() < 0.01


def test_start_equals_goal_does_not_collapse():
    msg = wave_demo()
    assert np.allclose(msg["positions"][0], msg["positions"][-1])
    model, _ = fit(msg)
    p = model.plan(PlanRequest(dt=0.01))
    assert np.ptp(p.positions, 0).min() > 0.5 * np.ptp(msg["positions"], 0).min()  # the wave is there


def test_new_goal_reached_within_tolerance():
    msg = reach_demo()
    model, _ = fit(msg)
    goal = msg["positions"][-1] + 0.3
    p = model.plan(PlanRequest(goal=goal.tolist(), goal_tolerance=1e-3))
    assert p.reached_goal and np.abs(p.positions[-1] - goal).max() <= 1e-3
    assert p.stop_reason in ("duration", "goal_reached")


def test_max_duration_stops_a_plan_that_cannot_settle():
    model, _ = fit(reach_demo())
    p = model.plan(PlanRequest(goal=[3.0] * 7, goal_tolerance=1e-9, max_duration=3.0))
    assert p.stop_reason == "max_duration" and not p.reached_goal and p.t[-1] == pytest.approx(3.0)


def test_twice_the_duration_is_the_same_path_twice_as_slow():
    msg = reach_demo()
    model, _ = fit(msg)
    p1 = model.plan(PlanRequest(dt=0.01))
    p2 = model.plan(PlanRequest(dt=0.01, duration=2 * model.tau))
    assert p2.t[-1] == pytest.approx(2 * p1.t[-1])
    # equal up to the discretisation of the input (the grids differ in movement time)
    assert np.abs(p2.positions[::2] - p1.positions).max() < 1e-4
    assert np.abs(p2.velocities[::2] * 2 - p1.velocities).max() < 1e-3


def test_velocities_and_accelerations_are_consistent():
    model, _ = fit(reach_demo())
    p = model.plan(PlanRequest(dt=0.001, start_velocity=[0.5] * 7))
    assert np.allclose(p.velocities[0], 0.5)
    dq = np.gradient(p.positions, p.t, axis=0)
    ddq = np.gradient(p.velocities, p.t, axis=0)
    assert np.abs(dq - p.velocities)[2:-2].max() < 1e-3 * np.abs(p.velocities).max()
    assert np.abs(ddq - p.accelerations)[2:-2].max() < 1e-2 * np.abs(p.accelerations).max()


def test_n_bases_really_changes_the_fit():
    msg = reach_demo()
    m5, r5 = fit(msg, n_bases=5)
    m50, r50 = fit(msg, n_bases=50)
    assert m5.weights.shape[0] == 5 and m50.weights.shape[0] == 50
    assert max(r50["rmse"]) < 0.5 * max(r5["rmse"])


def test_model_round_trips_as_plain_data():
    from daemon import codec
    model, _ = fit(reach_demo())
    data = codec.decode_arrays(codec.unpack(codec.pack(model.to_data()), 1 << 30))
    again = DmpLearner().load(data)
    assert np.array_equal(again.plan(PlanRequest()).positions, model.plan(PlanRequest()).positions)


@pytest.mark.parametrize("params, words", [({"n_bases": 1}, "params.n_bases"), ({"formulation": "x"}, "formulation"),
                                           ({"K": "stiff"}, "params.K"), ({"nope": 1}, "unknown parameter")])
def test_params_are_validated(params, words):
    with pytest.raises(BadRequest, match=words):
        fit(reach_demo(), **params)


def test_plan_request_errors_name_the_field():
    model, _ = fit(reach_demo())
    with pytest.raises(BadRequest, match="goal: has 2 values, expected 7"):
        model.plan(PlanRequest(goal=[0, 0]))
    with pytest.raises(BadRequest, match="start: holds NaN"):
        model.plan(PlanRequest(start=[float("nan")] * 7))
    with pytest.raises(BadRequest, match="plan cap"):
        model.plan(PlanRequest(dt=1e-7))
