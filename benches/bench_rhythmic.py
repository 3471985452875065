"""Rhythmic movements (``python -m benches --only rhythmic``): the ``rhythmic_dmp`` learner against pydmps'
``DMPs_rhythmic`` (studywolf/pydmps, the rhythmic DMP of Ijspeert et al. 2013 that anchors offer) on the same
demo, one run.

The demo: a 7-joint panda wave, 4.3 periods of 1.25 s recorded at ~100 Hz with jittered time stamps
(±2 ms) and 1 mrad noise, starting mid-movement. motiond learns it as ``learn`` does (the period
estimated, the noisy samples on their own times); pydmps cannot estimate a period or take time stamps:
it is given the true period's worth of samples (the first period, on a uniform grid) — the advantage
is the anchor's. Both are then run and a steady period (motiond ramps in over the first period and
out over the last: its third of four; pydmps' third of three) compared with the noise-free wave at
the same phase: RMS error over the joints, and the time to fit + roll out.
"""

from __future__ import annotations

import time

import numpy as np

from benches.common import PANDA_ARM, PANDA_DEFAULT, row

PERIOD = 1.25


def truth(t: np.ndarray) -> np.ndarray:
    w = 2 * np.pi / PERIOD
    shape = np.stack([0.3 * np.sin(w * t + 0.7), 0.05 * np.sin(2 * w * t), 0.2 * np.cos(w * t),
                      0.15 * np.sin(w * t + 1.0) + 0.02 * np.sin(3 * w * t), 0.08 * np.sin(w * t - 0.4),
                      0.1 * np.cos(w * t), 0.05 * np.sin(w * t)], 1)
    return np.array(PANDA_DEFAULT) + shape


def wave_demo(seed: int = 0):
    """(t, X): the recorded wave, as the module docstring says."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, 4.3 * PERIOD, 0.01) + 0.3
    t = np.sort(t + rng.uniform(-0.002, 0.002, len(t)))
    return t - t[0], truth(t) + rng.normal(0, 1e-3, (len(t), 7)), t[0]


def motiond_run(t, X, t_shift):
    from daemon.learning import Demo, PlanRequest
    from plugins.learners.rhythmic_dmp import RhythmicDmpLearner
    model, fit = RhythmicDmpLearner().fit([Demo(t=t, positions=X, joint_names=PANDA_ARM, robot="panda")], {})
    r = model.plan(PlanRequest.from_wire({"cycles": 4, "dt": 0.005}))
    # the plan's phase 0 is the demo's t = 0 (its first sample, at t_shift on the true wave); its first and last
    # periods ramp in and out, the third is the steady one
    last = (r.t >= 2 * model.period) & (r.t < 3 * model.period)
    return r.positions[last] , r.t[last] + t_shift, fit["period"]


def pydmps_run(t, X, t_shift):
    from pydmps.dmp_rhythmic import DMPs_rhythmic
    first = t <= PERIOD
    grid = np.linspace(0, PERIOD, 251)[:-1]
    Y = np.stack([np.interp(grid, t[first], X[first, j]) for j in range(7)])      # one period, uniform
    dmp = DMPs_rhythmic(n_dmps=7, n_bfs=25, dt=2 * np.pi / 250)
    dmp.imitate_path(y_des=Y)
    dmp.reset_state()
    y, _, _ = dmp.rollout(timesteps=3 * dmp.timesteps)
    last = y[2 * dmp.timesteps:3 * dmp.timesteps]
    return last, grid[:len(last)] + t_shift


def rms_to_truth(Y, t):
    return float(np.sqrt(np.mean((Y - truth(t)) ** 2)))


def rows() -> list[dict]:
    try:
        import pydmps  # noqa: F401
    except ImportError:
        print("(rhythmic bench: pydmps is not installed — pip install pydmps; the motiond row alone)")
        pydmps = None
    t, X, t_shift = wave_demo()
    motiond_run(t, X, t_shift)                 # warm: imports
    t0 = time.perf_counter()
    for _ in range(5):
        Ym, tm, period = motiond_run(t, X, t_shift)
    ours = (time.perf_counter() - t0) / 5
    err_ours = rms_to_truth(Ym, tm)
    if pydmps is None:
        return [row("rhythmic dmp: fit + 4-period plan (7-joint wave)", ours, "(pydmps absent)", float("nan"),
                    rms_rad=err_ours, period_s=period)]
    pydmps_run(t, X, t_shift)
    t0 = time.perf_counter()
    for _ in range(5):
        Yp, tp = pydmps_run(t, X, t_shift)
    theirs = (time.perf_counter() - t0) / 5
    return [row("rhythmic dmp: fit + 4-period plan (7-joint wave)", ours, "pydmps DMPs_rhythmic (given the period)",
                theirs, rms_rad=err_ours, anchor_rms_rad=rms_to_truth(Yp, tp), period_s=period,
                true_period_s=PERIOD)]


if __name__ == "__main__":
    for r in rows():
        print(r)
