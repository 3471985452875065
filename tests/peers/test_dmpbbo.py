"""stulp/dmpbbo's integration tests (tests/integration/test_dmp.py, test_dynamical_systems.py,
test_function_approximators.py), ported as assertions on motiond's DMP. dmpbbo is not on the package registry,
so it cannot run beside ours as a control. Its assertions are ported instead: two independent solutions of the
same system agree.

dmpbbo trains a DMP on a 2-D trajectory that starts moving (10 radial bases per dimension). It then checks that
the DMP's analytical solution and its step-by-step Runge-Kutta integration agree within 1e-6. It checks the
same for the phase systems, and that two implementations of the function approximator agree. Ours, on a demo
of the same kind:

- the closed-form rollout (a sum of exact unit responses of the spring, daemon's plan path) against scipy's
  DOP853 integration of the same ODE, both with the input piecewise linear between the grid's points;
- the same against the continuous input, the phase exp(−α t/τ) at every instant: only the grid's
  discretisation separates them;
- the phase against its ODE ṡ = −α s / τ;
- the forcing term as served (each sample's few nonzero bases, gathered) against the dense design matrix times
  the weights.

Replacing the closed form by explicit Euler steps on the same grid (tried, by swapping `spring_response`) fails
the first two: 2.1e-3 and 2.2e-3 off.
"""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from daemon.learning import Demo
from plugins.learners.dmp import DmpLearner, features


def loop_demo(T: int = 221, duration: float = 1.1) -> Demo:
    """A 2-D loop that starts moving and ends near where it began, as dmpbbo's fixture does."""
    t = np.linspace(0.0, duration, T)
    u = t / duration
    x = 0.14 * np.sin(2 * np.pi * u) * (1 - 0.3 * u) + 0.01 * u
    y = 0.08 * np.cos(2 * np.pi * u) + 0.06 * np.sin(4 * np.pi * u) * u
    return Demo(t=t, positions=np.stack([x, y], axis=1), joint_names=["x", "y"])


@pytest.fixture(scope="module")
def model():
    demo = loop_demo()
    assert np.abs(np.diff(demo.positions[:2], axis=0)).max() > 1e-3        # it starts moving
    m, _ = DmpLearner().fit([demo], {"n_bases": 10})
    return m


def _ode(model, goal, tau, u_of):
    omega = math.sqrt(model.K) / tau

    def rhs(t, x):
        e, v = x[:2], x[2:]
        return np.concatenate([v, u_of(t) - 2 * omega * v - omega ** 2 * e])
    return rhs


def _grid_input(model, y0, goal, tau, t):
    s = np.exp(-model.alpha_s * t / tau)
    return model.drive(s, y0, goal) / tau ** 2


def test_the_analytical_solution_and_a_runge_kutta_integration_agree(model):
    """dmpbbo: ``max_diff_ana < 10e-7`` between the analytical solution and the step-by-step integration."""
    y0, goal, tau, dt = model.y0, model.goal, model.tau, 0.005
    v0 = np.array([0.3, -0.2])                        # and from a moving start, as a replan from a measured state
    t, y, v, _ = model.rollout(y0, goal, tau, dt, tau, v0=v0)
    U = _grid_input(model, y0, goal, tau, t)

    def u_of(tq):                                     # the input the closed form is exact for: linear between points
        return np.array([np.interp(tq, t, U[:, j]) for j in range(2)])
    sol = solve_ivp(_ode(model, goal, tau, u_of), (t[0], t[-1]), np.concatenate([y0 - goal, v0]), method="DOP853",
                    t_eval=t, rtol=1e-12, atol=1e-12, max_step=dt / 4)
    assert sol.success
    assert np.abs(sol.y[:2].T + goal - y).max() < 1e-6
    assert np.abs(sol.y[2:].T - v).max() < 1e-6


def test_the_grid_solution_stays_within_its_discretisation_of_the_continuous_dmp(model):
    """Against the DMP with the phase at every instant (not linear between points): at most 1e-4 on a 5 ms grid.
    A plan is the solution of the continuous system, not of its sampling."""
    y0, goal, tau, dt = model.y0, model.goal, model.tau, 0.005
    t, y, _, _ = model.rollout(y0, goal, tau, dt, tau)

    def u_of(tq):
        return _grid_input(model, y0, goal, tau, np.array([tq]))[0]
    sol = solve_ivp(_ode(model, goal, tau, u_of), (t[0], t[-1]), np.concatenate([y0 - goal, np.zeros(2)]),
                    method="DOP853", t_eval=t, rtol=1e-11, atol=1e-11, max_step=dt / 4)
    assert sol.success
    err = np.abs(sol.y[:2].T + goal - y).max()
    assert err < 1e-4, err
    # the check can fail: Euler steps on the same grid, the integrator dmpbbo's test would catch
    omega = math.sqrt(model.K) / tau
    U = _grid_input(model, y0, goal, tau, t)
    e, ev = y0 - goal, np.zeros(2)
    euler = [e]
    for k in range(len(t) - 1):
        e, ev = e + dt * ev, ev + dt * (U[k] - 2 * omega * ev - omega ** 2 * e)
        euler.append(e)
    assert np.abs(np.array(euler) + goal - y).max() > 1e-3


def test_the_phase_system_solves_its_ode(model):
    """dmpbbo's test_dynamical_systems: the exponential system's analytical solution against its integration."""
    tau = model.tau
    phase = model.insides()["series"]["phase"]
    t = np.linspace(0.0, tau, len(phase))                 # the times insides() samples the phase at
    sol = solve_ivp(lambda _, s: -model.alpha_s * s / tau, (0.0, tau), [1.0], method="DOP853", t_eval=t,
                    rtol=1e-12, atol=1e-14)
    assert sol.success and phase[-1] < 0.05                 # it decays (to exp(−α_s) at τ)
    assert np.abs(sol.y[0] - phase).max() < 1e-9


def test_the_forcing_term_as_served_is_the_design_matrix_times_the_weights(model):
    """dmpbbo's test_function_approximators: two implementations of one RBFN agree. Ours: the served forcing
    term (the few nonzero bases of each sample, gathered) and the dense features times the weights."""
    s = np.exp(-model.alpha_s * np.linspace(0.0, 1.5 * model.tau, 997) / model.tau)
    dense = features(s, model.centres, model.widths) @ model.weights
    served = model.forcing(s)
    scale = np.abs(dense).max()
    assert scale > 1e-3                                        # a forcing term that does something
    assert np.abs(served - dense).max() <= 1e-6 * scale
