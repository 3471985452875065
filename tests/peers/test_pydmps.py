"""studywolf/pydmps' examples (examples/draw_number_2.py and draw_number_2_temporal_scaling.py), ported as
assertions on motiond's DMP learner, pydmps run beside it as the control. The examples draw a handwritten "2"
(a file not shipped here: a "2" of the same size is drawn from its strokes below), imitate it with 500 bases and
roll it out at its own pace, ten times slower and four times faster; they plot, we assert."""

import numpy as np
import pytest

from daemon.learning import Demo, PlanRequest
from plugins.learners.dmp import DmpLearner

pydmps = pytest.importorskip("pydmps.dmp_discrete", reason="the peer library (pydmps) is absent")


def number_two(n: int = 200) -> np.ndarray:
    """A "2" from the origin, about 1.5 × 1.5 as the example's (an arc over the top, a diagonal, a base stroke),
    (2, n) as pydmps takes it."""
    u = np.linspace(0, 1, n)
    arc = u < 0.45
    diag = (u >= 0.45) & (u < 0.75)
    x, y = np.empty(n), np.empty(n)
    a = np.pi * (1 - u[arc] / 0.45 * 1.25)                        # round the top, clockwise
    x[arc], y[arc] = 0.6 + 0.6 * np.cos(a), 0.9 + 0.6 * np.sin(a)
    s = (u[diag] - 0.45) / 0.3
    x0, y0 = 0.6 + 0.6 * np.cos(np.pi * -0.25), 0.9 + 0.6 * np.sin(np.pi * -0.25)
    x[diag], y[diag] = x0 + s * (0.0 - x0), y0 + s * (-0.6 - y0)
    s = (u[~arc & ~diag] - 0.75) / 0.25
    x[~arc & ~diag], y[~arc & ~diag] = 1.4 * s, -0.6 + 0.0 * s
    Y = np.stack([x, y])
    return Y - Y[:, :1]


def test_the_number_two_is_imitated_as_closely_as_pydmps_does():
    """pydmps imitates the "2" with 500 bases per dimension over 100 steps of 10 ms; motiond's DMP (its default
    bases, the demo's own times) reproduces it at least as closely, by the plain spring and by the default plan
    (which lands at rest where the "2" ends moving: the landing window is where the default may differ)."""
    Y = number_two()
    peer = pydmps.DMPs_discrete(n_dmps=2, n_bfs=500, ay=np.ones(2) * 10.0)
    peer.imitate_path(y_des=Y.copy())
    y_peer, _, _ = peer.rollout()
    td = np.linspace(0, 1.0, Y.shape[1])

    def ref(times):
        return np.stack([np.interp(times, td, Y[j]) for j in range(2)], axis=1)
    err_peer = np.linalg.norm(y_peer - ref(np.arange(len(y_peer)) * peer.dt), axis=1).max()
    assert err_peer < 0.25, err_peer          # the control: the peer draws its "2" (0.16 off: its ay = 10 lags)
    model, report = DmpLearner().fit([Demo(t=td, positions=Y.T, joint_names=["x", "y"])], {})
    spring = model.plan(PlanRequest.from_wire({"dt": 0.01, "arrival": "asymptotic", "duration": 1.0}))
    n = int(round(1.0 / 0.01)) + 1
    err = np.linalg.norm(spring.positions[:n] - ref(spring.t[:n]), axis=1).max()
    assert err <= err_peer, (err, err_peer)
    default = model.plan(PlanRequest.from_wire({"dt": 0.01}))
    early = int(0.7 * n)                                              # before the landing window
    assert np.linalg.norm(default.positions[:early] - ref(default.t[:early]), axis=1).max() <= err_peer
    assert np.abs(default.positions[-1] - Y[:, -1]).max() < 1e-9
    print(f"the '2' reproduced: motiond {err:.4f}, pydmps {err_peer:.4f} (max over the path)")


@pytest.mark.parametrize("factor", [10.0, 0.25])
def test_a_slower_or_faster_number_two_draws_the_same_figure(factor):
    """pydmps rolls its "2" out ten times slower (tau 0.1) and four times faster (tau 4) along the same figure.
    motiond's plan of ``factor`` × the duration is the same path in space: its points at the scaled times are
    the normal plan's points (to 1e-9), as the example's three curves lie on each other; the peer's own differ
    by its Euler integration at the scaled step (0.31 when four times faster), checked near as the control."""
    Y = number_two()
    peer = pydmps.DMPs_discrete(n_dmps=2, n_bfs=500, ay=np.ones(2) * 10.0)
    peer.imitate_path(y_des=Y.copy())
    normal, _, _ = peer.rollout(tau=1)
    scaled, _, _ = peer.rollout(tau=1 / factor)
    off = np.linalg.norm(scaled[:, None, :] - normal[None], axis=2).min(axis=1)    # each point to the normal curve
    # the control: the same figure (ten times slower 0.02 off; four times faster 0.31, its Euler steps of 40 ms)
    assert off.max() < (0.1 if factor > 1 else 0.5), off.max()
    t = np.linspace(0, 1.0, Y.shape[1])
    model, _ = DmpLearner().fit([Demo(t=t, positions=Y.T, joint_names=["x", "y"])], {})
    base = model.plan(PlanRequest.from_wire({"dt": 0.01, "duration": 1.0}))
    other = model.plan(PlanRequest.from_wire({"dt": 0.01 * factor, "duration": factor}))
    assert len(other.t) == len(base.t)
    np.testing.assert_allclose(other.positions, base.positions, atol=1e-9)
    np.testing.assert_allclose(other.velocities * factor, base.velocities, atol=1e-8)
