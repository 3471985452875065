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
    p = model.plan(PlanRequest.from_wire({"goal": [3.0] * 7, "goal_tolerance": 1e-9, "max_duration": 3.0,
                                          "arrival": "asymptotic"}))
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


# ---- oracle tests against movement_primitives 0.9.1 where the formulations coincide ----
# Its DMP is our ijspeert2013_noscale: α_y β_y = 25 · 6.25 = K, α_y = D = 2√K, phase s(τ) = 0.01, bases evenly
# spaced in time, each worth `overlap` = 0.8 at its neighbour's centre (our width factor √(4 ln 2 / −ln 0.8)).
MP_OVERLAP = 0.8
MP_WIDTH = float(np.sqrt(4 * np.log(2) / -np.log(MP_OVERLAP)))


def minimum_jerk(T=501, n=3, duration=1.0):
    t = np.linspace(0, duration, T)
    x = t / duration
    mj = 10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5
    y = np.stack([(0.5 + 0.2 * j) * mj + 0.1 * np.sin(np.pi * x) ** 3 * (-1) ** j for j in range(n)], axis=1)
    return t, y


def mp_dmp(t, y, n_bases, **kw):
    from movement_primitives.dmp import DMP
    dmp = DMP(n_dims=y.shape[1], execution_time=float(t[-1]), dt=float(t[1] - t[0]), n_weights_per_dim=n_bases,
              int_dt=1e-4, **kw)
    dmp.imitate(t, y)
    return dmp


def test_oracle_basis_functions_equal_movement_primitives():
    from plugins.learners.dmp import basis_centres, features
    t, y = minimum_jerk()
    dmp = mp_dmp(t, y, 20)
    assert dmp.forcing_term.overlap == MP_OVERLAP
    c, h = basis_centres(20, np.log(100.0), MP_WIDTH)
    np.testing.assert_allclose(c, dmp.forcing_term.centers, rtol=1e-12)
    np.testing.assert_allclose(h, dmp.forcing_term.widths, rtol=1e-9)
    s = np.exp(-np.log(100.0) * t / t[-1])
    np.testing.assert_allclose(features(s, c, h), dmp.forcing_term.design_matrix(t).T, atol=1e-12)


def test_oracle_same_weights_same_trajectory_as_movement_primitives():
    t, y = minimum_jerk()
    dmp = mp_dmp(t, y, 20)
    demo = Demo(t=t, positions=y, joint_names=["a", "b", "c"])
    model, _ = DmpLearner().fit([demo], {"n_bases": 20, "formulation": "ijspeert2013_noscale",
                                         "width": MP_WIDTH, "ridge": 0.0})
    # weights: the same least-squares problem, up to how each estimates ÿ from samples
    w_mp = dmp.forcing_term.weights_.T
    assert np.abs(model.weights - w_mp).max() < 0.02 * np.abs(w_mp).max()
    # dynamics: with its weights, our closed form is its rollout integrated at int_dt = 1e-4 (its Euler step;
    # its "rk4" steps only at dt and is 15x further off the demo), and ours is the nearer to the demo
    model.weights = w_mp.copy()
    for goal in (None, y[-1] + [0.2, -0.1, 0.3]):
        if goal is not None:
            dmp.configure(goal_y=goal)
        T_mp, Y_mp = dmp.open_loop(step_function="euler")
        plan = model.plan(PlanRequest.from_wire({"dt": float(t[1] - t[0]), "arrival": "asymptotic",   # the plain DMP
                                                 **({} if goal is None else {"goal": goal.tolist()})}))
        n = min(len(T_mp), len(plan.t))
        assert np.abs(plan.positions[:n] - Y_mp[:n]).max() < 3e-4 * np.ptp(y, axis=0).max()
        if goal is None:
            assert np.abs(plan.positions[:n] - y[:n]).max() <= np.abs(Y_mp[:n] - y[:n]).max()


# ---- properties where the formulations differ ----

def test_start_close_to_goal_is_finite_and_keeps_the_shape():
    msg = wave_demo()
    for form in ("pastor2009", "ijspeert2013"):
        model, _ = fit(msg, formulation=form)
        start = msg["positions"][0]
        p = model.plan(PlanRequest(start=start.tolist(), goal=(start + 1e-6).tolist(), dt=0.01))
        assert np.isfinite(p.positions).all() and np.abs(p.positions).max() < 10
        assert np.ptp(p.positions, 0).min() > 0.5 * np.ptp(msg["positions"], 0).min(), form


def test_new_start_reaches_the_goal_and_still_ends_are_kept():
    t = np.linspace(0, 3.0, 300)
    x = np.clip((t - 0.5) / 2.0, 0, 1)                    # still for 0.5 s at each end
    y = np.stack([10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5, np.sin(np.pi * x) ** 2], 1)
    model, report = fit({"t": t, "positions": y, "joint_names": ["a", "b"]})
    assert (np.array(report["rmse"]) < 0.01).all()
    p = model.plan(PlanRequest(start=[0.3, -0.2], goal_tolerance=1e-3, dt=0.01))
    assert p.reached_goal and np.abs(p.positions[0] - [0.3, -0.2]).max() < 1e-12


def test_noisy_demo_reproduces_the_clean_shape():
    msg = reach_demo()
    rng = np.random.default_rng(0)
    clean = msg["positions"].copy()
    noisy = {**msg, "positions": clean + rng.normal(0, 0.002, clean.shape)}
    for regression in ("trajectory", "auto"):
        model, _ = fit(noisy, regression=regression)
        p = model.plan(PlanRequest(dt=float(msg["t"][1] - msg["t"][0])))
        ref = np.stack([np.interp(p.t, msg["t"], clean[:, j]) for j in range(clean.shape[1])], 1)
        err = np.sqrt(((p.positions - ref) ** 2).mean(0)) / np.ptp(clean, 0)
        assert err.max() < 0.02, (regression, err.max())


def test_replanning_at_t0_from_the_current_state_continues_the_same_path():
    msg = reach_demo()
    model, _ = fit(msg)
    start = (msg["positions"][0] + 0.1).tolist()
    # the spring itself (arrival: asymptotic) continues exactly
    whole = model.plan(PlanRequest.from_wire({"start": start, "dt": 0.01, "arrival": "asymptotic"}))
    k = 70
    rest = model.plan(PlanRequest.from_wire({"t0": float(whole.t[k]), "origin": start, "dt": 0.01,
                                             "start": whole.positions[k].tolist(), "arrival": "asymptotic",
                                             "start_velocity": whole.velocities[k].tolist()}))
    np.testing.assert_allclose(rest.positions, whole.positions[k:], atol=1e-9)
    np.testing.assert_allclose(rest.t, whole.t[k:], atol=1e-12)
    # arriving on time (the default), a replan re-spreads the remaining correction: close, and on time
    whole = model.plan(PlanRequest.from_wire({"start": start, "dt": 0.01}))
    rest = model.plan(PlanRequest.from_wire({"t0": float(whole.t[k]), "origin": start, "dt": 0.01,
                                             "start": whole.positions[k].tolist(),
                                             "start_velocity": whole.velocities[k].tolist()}))
    assert np.abs(rest.positions - whole.positions[k:]).max() < 3e-3 * np.ptp(msg["positions"], 0).max()
    assert np.allclose(rest.positions[-1], whole.positions[-1])


def test_a_dmp_arrives_at_its_goal_at_its_duration():
    """Found: in the Pastor form a new goal was still 1 % of the amplitude short at duration (1e-4 took 4.38 s
    for a 2 s movement). By default the plan now arrives at duration, at rest; arrival: asymptotic keeps the
    plain spring. The Pastor form's start ≈ goal robustness is the same in both."""
    msg = reach_demo()
    model, _ = fit(msg)
    goal = (msg["positions"][-1] + 0.4).tolist()
    amp = np.abs(np.array(goal) - msg["positions"][0]).max()
    on_time = model.plan(PlanRequest.from_wire({"goal": goal, "dt": 0.01, "goal_tolerance": 1e-4}))
    late = model.plan(PlanRequest.from_wire({"goal": goal, "dt": 0.01, "goal_tolerance": 1e-4, "arrival": "asymptotic"}))
    k = int(round(model.tau / 0.01))
    assert np.abs(on_time.positions[k] - goal).max() < 1e-9 * amp and np.abs(on_time.velocities[k]).max() < 1e-9
    assert on_time.stop_reason == "duration" and on_time.t[-1] == pytest.approx(model.tau)
    # ... and with its acceleration at zero: it lands with continuous acceleration (it was 0.62 rad/s² at τ,
    # then rest: a step), and the jerk of the landing stays that of the movement
    assert np.abs(on_time.accelerations[k]).max() < 1e-9
    jerk = np.abs(np.diff(on_time.accelerations, axis=0)).max(axis=1) / 0.01
    assert jerk[int(0.75 * k):].max() < 2 * jerk[:int(0.7 * k)].max()
    assert np.abs(late.positions[k] - goal).max() > 1e-3 * amp and late.t[-1] > model.tau + 0.5
    # start ≈ goal (a gesture): no collapse, the shape is kept and it still ends on time
    wave = wave_demo()
    wmodel, _ = fit(wave)
    w = wmodel.plan(PlanRequest.from_wire({"dt": 0.01}))
    assert np.ptp(w.positions, 0).min() > 0.5 * np.ptp(wave["positions"], 0).min()
    assert np.abs(w.positions[-1] - wave["positions"][-1]).max() < 1e-9


@pytest.mark.parametrize("cut", [25, 50])
def test_a_demo_that_starts_moving_is_reproduced_on_time_as_well_as_asymptotically(cut):
    """A 7-joint reach recorded already moving (up to 0.24 rad/s at t = 0), planned with its own start and goal
    from rest: on-time arrival must reproduce it as well as the plain spring does (< 2 % of each joint's range
    RMS), and land at rest with zero acceleration."""
    msg = reach_demo(T=500, duration=2.5, n=7)
    t, X = msg["t"][cut:] - msg["t"][cut], msg["positions"][cut:]
    assert np.abs(np.gradient(X, t, axis=0)[0]).max() > 0.09
    model, _ = fit({**msg, "t": t, "positions": X})
    span = np.ptp(X, axis=0)
    errs = {}
    for arrival in ("on_time", "asymptotic"):
        p = model.plan(PlanRequest.from_wire({"start": X[0].tolist(), "goal": X[-1].tolist(), "arrival": arrival}))
        ref = np.stack([np.interp(p.t, t, X[:, j]) for j in range(7)], axis=1)
        errs[arrival] = float(np.sqrt(np.mean(((p.positions - ref) / span) ** 2)))
        if arrival == "on_time":
            assert np.abs(p.accelerations[-1]).max() < 1e-9 and np.abs(p.velocities[-1]).max() < 1e-9
    assert errs["on_time"] < 0.02 and errs["on_time"] < errs["asymptotic"] + 0.005, errs


@pytest.mark.parametrize("regression", ["ridge", "trajectory", "lwr"])
@pytest.mark.parametrize("uniform", [True, False])
def test_the_fit_report_reusing_the_fits_features_is_the_report_from_scratch(regression, uniform):
    """The fit report's reproduction reuses the design matrix the regression built on the same grid; what it
    reports is what evaluating the bases again gives (and a demo with uneven times keeps nothing)."""
    from plugins.learners.dmp import DmpLearner, fit_report
    t = np.linspace(0.0, 2.0, 400)
    if not uniform:
        t = t + np.r_[0.0, np.random.default_rng(0).uniform(-1e-3, 1e-3, 398), 0.0]
    s = t / 2.0
    y = np.stack([0.4 * (10 * s**3 - 15 * s**4 + 6 * s**5) + 0.1 * j * np.sin(3 * s) for j in range(3)], axis=1)
    demo = Demo(t=t, positions=y, joint_names=["a", "b", "c"], id="d-1")
    model, report = DmpLearner().fit([demo], {"regression": regression})
    again = fit_report(model, demo)
    for key in ("rmse", "max_error"):
        np.testing.assert_allclose(report[key], again[key], rtol=1e-9, atol=1e-12)


def test_the_positions_only_spring_and_the_start_velocity_are_what_they_shortcut():
    """The fit report's one-filter positions are spring_response's, and the demo's start velocity is the slope
    np.polyfit's quadratic has at the first sample (times of any scale, uneven)."""
    from plugins.learners.dmp import spring_positions, start_velocity
    rng = np.random.default_rng(0)
    for N in (2, 3, 7, 601):
        u, e0, v0 = rng.normal(size=(N, 5)), rng.normal(size=5), rng.normal(size=5)
        for omega, h in ((12.5, 0.001), (2.08, 0.01), (50.0, 0.02)):
            e = spring_response(e0, v0, u, omega, h, np.arange(N) * h)[0]
            np.testing.assert_allclose(spring_positions(e0, v0, u, omega, h), e, rtol=0, atol=1e-12 * np.abs(e).max())
    for T, span in ((5, 3.0), (30, 1e-3), (1000, 3.0), (5000, 300.0)):
        t = np.sort(rng.uniform(0, span, T))
        y = rng.normal(size=(T, 4)) + np.outer(t - t[0], [1.0, 2.0, 3.0, 4.0])
        m = min(T, max(5, min(T // 20, 50)))
        np.testing.assert_allclose(start_velocity(t, y), np.polyfit(t[:m] - t[0], y[:m], 2)[1], rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("formulation", ["pastor2009", "ijspeert2013", "ijspeert2013_noscale"])
def test_a_plan_is_the_sum_of_its_grids_unit_responses_and_equals_the_direct_solution(formulation):
    """rollout() sums the grid's cached unit responses (start error, start velocity, phase, forcing terms): for
    new starts, goals, start velocities and a replan from t0 > 0 it equals the spring solved directly on the drive
    (to 1e-11), and a model keeps at most GRIDS grids."""
    import math
    t = np.linspace(0, 2.0, 201)
    X = np.stack([np.sin(t), t ** 2 / 4, np.cos(2 * t)], axis=1)
    model, _ = DmpLearner().fit([Demo(t=t, positions=X, joint_names=["a", "b", "c"])], {"formulation": formulation})
    rng = np.random.default_rng(4)
    for k in range(12):
        y0, goal, v0 = X[0] + rng.uniform(-0.2, 0.2, 3), X[-1] + rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.5, 0.5, 3)
        t0, dt = [0.0, 0.37, 1.1][k % 3], [0.01, 0.004][k % 2]
        tt, y, v, a = model.rollout(y0, goal, 2.0, dt, 2.5, v0=v0, t0=t0, origin=X[0])
        u = model.drive(np.exp(-model.alpha_s * tt / 2.0), X[0], goal) / 4.0
        e, v_ref, a_ref = spring_response(y0 - goal, v0, u, math.sqrt(model.K) / 2.0, dt, tt - tt[0])
        np.testing.assert_allclose(y, e + goal, rtol=0, atol=1e-11)
        np.testing.assert_allclose(v, v_ref, rtol=0, atol=1e-11)
        np.testing.assert_allclose(a, a_ref, rtol=0, atol=1e-10)
    assert 0 < len(model._grids) <= model.GRIDS
