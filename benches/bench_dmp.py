"""Joint DMP vs movement_primitives 0.9.1: fit (7 DoF, 1000 samples, 50 bases) and a 1000-step rollout."""

from __future__ import annotations

import numpy as np

from benches.common import best_of, best_of_interleaved, row
from daemon.learning import Demo, PlanRequest
from plugins.learners.dmp import DmpLearner, fit_weights


def demo_arrays(T=1000, n=7, duration=1.0):
    t = np.linspace(0, duration, T)
    x = t / duration
    mj = 10 * x**3 - 15 * x**4 + 6 * x**5
    y = np.stack([(0.3 + 0.1 * j) * mj + 0.2 * np.sin(np.pi * x) ** 2 * (-1) ** j
                  + 0.05 * np.sin(3 * np.pi * x) * np.sin(np.pi * x) for j in range(n)], axis=1)
    return t, y


def rows() -> list[dict]:
    from movement_primitives.dmp import DMP

    t, y = demo_arrays()
    n_bases = 50
    demo = Demo(t=t, positions=y, joint_names=[f"j{i}" for i in range(7)], id="d-bench")
    learner = DmpLearner()
    params = {"n_bases": n_bases}
    model, _ = learner.fit([demo], params)
    # what `learn` runs: the learner's fit (checks, regression choice, the fit report), not fit_weights alone;
    # the anchor constructs its DMP and imitates, the same job on the same data
    ours_weights = best_of(lambda: fit_weights(t, y, model.params))

    def mp_fit():
        dmp = DMP(n_dims=7, execution_time=1.0, dt=0.001, n_weights_per_dim=n_bases, int_dt=0.001)
        dmp.imitate(t, y)
        return dmp
    mp = mp_fit()
    # rounds taken in turn: a slow spell of the shared machine falls on both columns (apart, the ratio swung 7-9x)
    ours_fit, anchor_fit = best_of_interleaved([lambda: learner.fit([demo], params), mp_fit])
    out = [row("dmp_fit_7dof_1000x50", ours_fit, "movement_primitives DMP() + imitate", anchor_fit,
               note="DmpLearner.fit, what learn runs", fit_weights_alone_ms=ours_weights * 1e3)]

    req = PlanRequest(dt=0.001)
    plan = model.plan(req)
    ours_err = float(np.sqrt(((plan.positions[: len(t)] - y) ** 2).mean()))
    # cold: the model forgets its grids before each plan (the forcing term and the
    # spring's filter run, as the anchor's integration does every time); warm: a new goal each call on a grid the
    # model has planned on, which is what a daemon's cached model does from its second plan on
    ours_roll = best_of(lambda: (model._grids.clear(), model.plan(req)))
    goals = [PlanRequest(dt=0.001, goal=y[-1] + 0.01 * k) for k in range(16)]
    turn = iter(range(1 << 62))
    ours_warm = best_of(lambda: model.plan(goals[next(turn) % 16]))
    best_anchor, best_name, best_err = float("inf"), "", float("nan")
    for step in ("euler-cython", "rk4-cython"):
        try:
            T_, Y_ = mp.open_loop(step_function=step)
        except Exception:  # noqa: BLE001 - cython step functions missing in this build
            continue
        tm = best_of(lambda: mp.open_loop(step_function=step), repeat=5)
        err = float(np.sqrt(((np.stack([np.interp(t, T_, Y_[:, j]) for j in range(7)], 1) - y) ** 2).mean()))
        if tm < best_anchor:
            best_anchor, best_name, best_err = tm, step, err
    out.append(row("dmp_rollout_1000_steps", ours_roll, f"movement_primitives open_loop {best_name}", best_anchor,
                   note="cold: no grid cached", warm_new_goal_ms=round(ours_warm * 1e3, 3),
                   motiond_rmse=ours_err, anchor_rmse=best_err))
    return out + cartesian_rows() + promp_rows() + real_rows()


def cartesian_rows() -> list[dict]:
    """Cartesian DMP (3 positions + quaternion), 1000 samples, 50 bases per dimension, vs CartesianDMP."""
    from movement_primitives.dmp import CartesianDMP

    from plugins.learners import quaternion as quat
    from plugins.learners.cartesian_dmp import CHANNELS, CartesianDmpLearner, orientation_path

    T = 1000
    t = np.linspace(0, 1, T)
    P = np.stack([0.3 * t, 0.2 * np.sin(np.pi * t), 0.1 * t ** 2], axis=1)
    Q = quat.exp(np.stack([0.6 * np.sin(np.pi * t), 0.4 * (1 - np.cos(np.pi * t)), 0.8 * t], axis=1))
    demo = Demo(t=t, positions=P, space="pose", frame="tool", orientations=Q)
    learner = CartesianDmpLearner()
    model, fit = learner.fit([demo], {"n_bases": 50})

    def ours_fit():
        _, E = orientation_path(demo)
        return fit_weights(t, np.hstack([P, E]), model.params)

    Y = np.hstack([P, Q[:, [3, 0, 1, 2]]])                        # movement_primitives is [w, x, y, z]

    def mp_fit():
        dmp = CartesianDMP(execution_time=1.0, dt=0.001, n_weights_per_dim=50, int_dt=0.001)
        dmp.imitate(t, Y)
        return dmp
    mp = mp_fit()
    out = [row("cartesian_dmp_fit_1000x50", best_of(ours_fit), "movement_primitives CartesianDMP.imitate",
               best_of(mp_fit, repeat=3), channels=len(CHANNELS))]
    req = PlanRequest(dt=0.001)
    plan = model.plan(req)
    _, Ymp = mp.open_loop()
    n = min(len(Ymp), T)
    ours_err = float(np.degrees(quat.angle_between(plan.extra["poses"]["orientations"][:n], Q[:n])).max())
    mp_err = float(np.degrees(quat.angle_between(Ymp[:n, [4, 5, 6, 3]], Q[:n])).max())
    out.append(row("cartesian_dmp_rollout_1000_steps",
                   best_of(lambda: (model.inner._grids.clear(), model.plan(req))),
                   "movement_primitives CartesianDMP.open_loop", best_of(lambda: mp.open_loop(), repeat=3),
                   motiond_max_deg=ours_err, anchor_max_deg=mp_err,
                   motiond_rmse_m=fit["spring_position_rmse"]))
    return out


def promp_rows() -> list[dict]:
    """ProMP, 7 DoF, 20 demos × 200 samples, 20 bases: fit and one via-point plan vs movement_primitives ProMP."""
    from movement_primitives.promp import ProMP

    from plugins.learners.promp import ProMpLearner

    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 200)
    demos = []
    for _ in range(20):
        _, y = demo_arrays(T=200)
        y = y * rng.normal(1, 0.1, 7) + rng.normal(0, 0.02, 7)
        demos.append(Demo(t=t, positions=y, joint_names=[f"j{i}" for i in range(7)]))
    learner = ProMpLearner()
    params = {"n_bases": 20}
    model, _ = learner.fit(demos, params)
    Ts, Ys = np.tile(t, (20, 1)), np.stack([d.positions for d in demos])

    def mp_fit():
        p = ProMP(n_dims=7, n_weights_per_dim=20)
        p.imitate(Ts, Ys)
        return p
    mp = mp_fit()
    out = [row("promp_fit_7dof_20demos", best_of(lambda: learner.fit(demos, params)),
               "movement_primitives ProMP.imitate (EM; ours: per-demo ridge + ML Gaussian)", best_of(mp_fit, repeat=3))]
    via = demos[3].positions[100]
    req = PlanRequest.from_wire({"via_points": [{"t": 0.5, "positions": via.tolist(), "std": 1e-3}], "dt": 0.001})
    z = np.linspace(0, 1, 1001)

    def mp_cond():
        c = mp.condition_position(via, y_cov=np.eye(7) * 1e-6, t=0.5, t_max=1.0)
        return c.mean_trajectory(z), c.var_trajectory(z)
    out.append(row("promp_condition_and_plan_1001_points", best_of(lambda: model.plan(req)),
                   "movement_primitives condition_position + mean/var_trajectory", best_of(mp_cond, repeat=3)))
    return out


def real_rows() -> list[dict]:
    """Cartesian DMP on a real recording: hand-guided Panda at 1 kHz (../shared/data), vs CartesianDMP."""
    from pathlib import Path

    import scipy.io as sio
    from movement_primitives.dmp import CartesianDMP

    from plugins.learners.cartesian_dmp import CartesianDmpLearner

    path = Path(__file__).resolve().parents[2] / "shared/data/panda_comanipulation/Panda_CoManipulation_Data/17/symbol_data.mat"
    if not path.exists():
        return []
    P = sio.loadmat(str(path))["symbol_data"][0, 1]["pos"].T
    t = np.arange(len(P)) * 0.001
    Q = np.tile([0, 0, 0, 1.0], (len(P), 1))
    demo = Demo(t=t, positions=P, space="pose", frame="panda_EE", orientations=Q)
    learner = CartesianDmpLearner()
    model, fit = learner.fit([demo], {})
    n_bases = fit["n_bases"]

    def mp_fit():
        dmp = CartesianDMP(execution_time=float(t[-1]), dt=0.001, n_weights_per_dim=n_bases, int_dt=0.001)
        dmp.imitate(t, np.hstack([P, Q[:, [3, 0, 1, 2]]]))
        return dmp
    dmp = mp_fit()
    _, Y = dmp.open_loop()
    n = min(len(Y), len(P))
    mp_rmse = float(np.sqrt(((Y[:n, :3] - P[:n]) ** 2).sum(1).mean()))
    return [row(f"cartesian_dmp_fit_panda_1khz_{len(P)}_samples", best_of(lambda: learner.fit([demo], {}), repeat=3),
                "movement_primitives CartesianDMP.imitate", best_of(mp_fit, repeat=1, number=1),
                motiond_rmse_m=fit["spring_position_rmse"], anchor_rmse_m=mp_rmse, regression=fit["regression"])]
