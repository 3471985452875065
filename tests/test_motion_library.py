"""The motion library (seed 000 ch. 3): construction, recursive update, sub-libraries, recognition, completion."""

import numpy as np
import pytest

from daemon.client import RemoteError
from daemon.codec import as_array
from daemon.errors import BadRequest
from daemon.learning import Demo, PlanRequest
from plugins.learners.library_forces import flat, forcing_term, resample
from plugins.learners.library_stats import batch_stats, merge, update_one
from plugins.learners.motion_library import MotionLibraryLearner
from tests.conftest import need_shared, wave_demo

SHAPES = ("line", "o", "s")


def shape(kind: str, rng, T=None):
    """A noisy 2-D pen stroke of one of three kinds, random size, speed and sample count."""
    T = T or int(rng.integers(80, 150))
    u = np.linspace(0, 1, T)
    s = 0.5 - 0.5 * np.cos(np.pi * u)                      # smooth start and stop
    size = rng.uniform(0.5, 2.0)
    if kind == "line":
        xy = np.stack([s, 0.3 * np.sin(np.pi * s)], axis=1)
    elif kind == "o":                                     # start ≈ goal
        xy = np.stack([np.sin(2 * np.pi * s), 1 - np.cos(2 * np.pi * s)], axis=1) * 0.5
    else:
        xy = np.stack([np.sin(2 * np.pi * s) * 0.4, s], axis=1)
    xy = xy * size + rng.normal(0, 0.002, xy.shape).cumsum(axis=0) * 0.1 + rng.normal(0, 1, 2)
    duration = rng.uniform(0.6, 1.2)
    return Demo(t=np.linspace(0, duration, T), positions=xy, joint_names=["x", "y"], label=kind)


def demos_of(n_each, seed=0):
    rng = np.random.default_rng(seed)
    return [shape(k, rng) for _ in range(n_each) for k in SHAPES]


def wire(demo: Demo) -> dict:
    return {"t": demo.t, "joint_names": demo.joint_names, "positions": demo.positions, "label": demo.label}


def test_recursive_update_equals_batch():
    demos = demos_of(10)
    learner = MotionLibraryLearner()
    full, _ = learner.fit(demos, {"samples": 50})
    part, _ = learner.fit(demos[:12], {"samples": 50, "kernel_scale": full.kern["scale"]})
    learner.update(part, demos[12:20])
    learner.update(part, demos[20:])
    for name in ("mean", "scatter", "within", "label_mean", "label_norm", "label_offset", "pos_mean", "pos_within"):
        np.testing.assert_allclose(getattr(part, name), getattr(full, name), atol=1e-11, err_msg=name)
    for name in ("mean", "within"):     # the recogniser's features: the map is the first fit's, kept by updates
        np.testing.assert_allclose(part.kern[name], full.kern[name], atol=1e-11, err_msg=f"kern.{name}")
    assert part.N == full.N == 30 and part.labels == full.labels
    # eq. 3.14/3.15 applied one demo at a time gives the same as the pairwise merge
    F, _, _, _, _, _ = learner.forces(demos, ["x", "y"], 50, 400.0)
    N, mu, C = 0, np.zeros(F.shape[1]), np.zeros((F.shape[1],) * 2)
    for f in F:
        N, mu, C = update_one(N, mu, C, f) if N else (1, f.copy(), np.zeros_like(C))
    np.testing.assert_allclose(C, full.scatter, atol=1e-11)
    np.testing.assert_allclose(mu, full.mean, atol=1e-13)
    n, m, S = merge(*batch_stats(F[:7]), *batch_stats(F[7:]))
    np.testing.assert_allclose(S, full.scatter, atol=1e-11)


def test_eigenforces_orthonormal_ordered_and_reconstruction_falls():
    learner = MotionLibraryLearner()
    model, fit = learner.fit(demos_of(20), {"samples": 40, "d": 10})
    lam, V = model.library((0, 1))
    np.testing.assert_allclose(V.T @ V, np.eye(V.shape[1]), atol=1e-10)
    assert (np.diff(lam) <= 1e-15).all() and lam[0] > 0
    errs = [fit["reconstruction"][k] for k in sorted(fit["reconstruction"], key=int)]
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert fit["libraries"][0]["explained"] > 0.9
    # a force is its weights: f = μ + V w (eq. 3.11) with all eigenforces
    F, _, _, _, _, _ = learner.forces(demos_of(1, seed=5), ["x", "y"], 40, 400.0)
    w = model.weights_of(F[0], d=80)
    np.testing.assert_allclose(model.force_of(w, d=80), F[0], atol=1e-10)


def test_sub_library_from_the_joint_one_equals_a_direct_build():
    demos = demos_of(8)
    learner = MotionLibraryLearner()
    joint, _ = learner.fit(demos, {"samples": 30})
    F, _, _, _, _, _ = learner.forces(demos, ["x", "y"], 30, 400.0)
    _, _, Cy = batch_stats(F[:, 30:])                        # y's block, built directly
    lam_direct = np.sort(np.linalg.eigvalsh(Cy))[::-1] / len(F)
    lam, V = joint.library((1,))
    np.testing.assert_allclose(lam, np.maximum(lam_direct, 0), atol=1e-12)
    indep, _ = learner.fit(demos, {"samples": 30, "d": 5, "architecture": "independent"})
    groups, _ = learner.fit(demos, {"samples": 30, "d": 5, "architecture": "groups", "groups": {"pen": ["y"]}})
    assert indep.basis().shape == (60, 10) and groups.basis().shape == (60, 5)
    np.testing.assert_allclose(np.abs(groups.basis()[30:, :5]), np.abs(V[:, :5]), atol=1e-10)


def test_forcing_term_reproduces_the_demo_through_the_spring():
    """Integrating the stored (un-normalised) force from the demo's start state gives the demo back."""
    rng = np.random.default_rng(3)
    demo = shape("s", rng, T=120)
    learner = MotionLibraryLearner()
    model, _ = learner.fit([demo], {"samples": 200})
    f, Y = forcing_term(demo.t, demo.positions, 200, 400.0)
    t, y, _, _ = model.integrate(f, Y[0], Y[-1], np.zeros(2), demo.duration, demo.duration / 400, demo.duration)
    ref = np.stack([np.interp(t, demo.t, demo.positions[:, j]) for j in range(2)], axis=1)
    assert np.abs(y - ref).max() < 0.01 * np.ptp(demo.positions)


def test_recognition_completion_generation_in_process():
    learner = MotionLibraryLearner()
    model, _ = learner.fit(demos_of(15), {"d": 8})
    test = demos_of(5, seed=99)
    assert np.mean([model.recognize(d)["label"] == d.label for d in test]) >= 0.95
    half = [Demo(t=d.t[:len(d.t) // 2], positions=d.positions[:len(d.t) // 2], joint_names=d.joint_names)
            for d in test]
    assert np.mean([model.recognize(h, 0.5)["label"] == d.label for h, d in zip(half, test)]) >= 0.8
    # completion: the whole movement from its first half, to the demo's own goal
    d = test[2]
    m = len(d.t) // 2
    plan = model.plan(PlanRequest.from_wire({"observed": {"t": d.t[:m], "positions": d.positions[:m]},
                                             "fraction": (d.t[m - 1] - d.t[0]) / d.duration,
                                             "goal": d.positions[-1].tolist(), "dt": 0.005}))
    ref = np.stack([np.interp(plan.t, d.t, d.positions[:, j]) for j in range(2)], axis=1)
    assert np.abs(plan.positions[-1] - d.positions[-1]).max() < 0.02
    assert np.sqrt(((plan.positions - ref) ** 2).mean()) < 0.1 * np.ptp(d.positions)
    # generation: a label's mean from a new start, and a plan from weights
    gen = model.plan(PlanRequest.from_wire({"label": "o", "start": [1.0, 1.0]}))
    assert np.abs(gen.positions[0] - 1.0).max() < 1e-12 and np.ptp(gen.positions[:, 1]) > 0.3
    w = np.zeros(model.basis().shape[1])
    mean_plan = model.plan(PlanRequest.from_wire({"weights": w.tolist(), "goal": [1.0, 0.0]}))
    assert mean_plan.reached_goal


def test_params_and_demos_are_checked():
    learner = MotionLibraryLearner()
    with pytest.raises(Exception, match="params.architecture"):
        learner.fit(demos_of(2), {"architecture": "tree"})
    with pytest.raises(Exception, match="params.groups"):
        learner.fit(demos_of(2), {"architecture": "groups", "groups": {"pen": ["z"]}})
    # found: d above the library's dimension was accepted, and every recognition then failed naming d
    with pytest.raises(BadRequest, match="params.d: 30 eigenforces, but a library of 2 DoFs × 8 samples has 16"):
        learner.fit(demos_of(2), {"samples": 8})
    small, _ = learner.fit(demos_of(2), {"samples": 8, "d": 4})
    assert small.recognize(demos_of(1, seed=3)[0])["method"] == "kernel"
    other = demos_of(1)
    other[1].joint_names = ["a", "b"]
    with pytest.raises(Exception, match=r"demos\[1\].*joint_names"):
        learner.fit(other, {})


def test_over_zenoh_learn_update_recognize_complete(client):
    ids = [client.call("demos/add", wire(d))["id"] for d in demos_of(8)]
    learned = client.call("learn", {"learner": "motion_library", "demos": ids[:12], "params": {"d": 6}})
    mid = learned["model"]["id"]
    assert learned["fit"]["demos"] == 12 and sorted(learned["fit"]["labels"]) == sorted(SHAPES)
    updated = client.call("models/update", {"id": mid, "demos": ids[12:]})["model"]
    assert updated["fit"]["demos"] == 24 and updated["demos"] == ids
    probe = demos_of(1, seed=42)
    by_id = client.call("recognize", {"model": mid, "demo": client.call("demos/add", wire(probe[1]))["id"]})
    assert by_id["label"] == "o" and [s["label"] for s in by_id["scores"]][0] == "o"
    assert as_array(by_id["weights"], "w").shape == (6,)
    m = len(probe[2].t) // 2
    inline = {"t": probe[2].t[:m], "joint_names": ["x", "y"], "positions": probe[2].positions[:m]}
    half = client.call("recognize", {"model": mid, "demo": inline, "fraction": 0.5})
    assert half["label"] == "s" and half["fraction"] == 0.5
    plan = client.call("plan", {"model": mid, "observed": {"t": inline["t"], "positions": inline["positions"]},
                                "fraction": 0.5})
    assert plan["recognized"]["label"] == "s" and as_array(plan["positions"], "p").shape[1] == 2
    gen = client.call("plan", {"model": mid, "weights": [0.0] * 6, "start": [0, 0], "goal": [1, 1]})
    assert gen["reached_goal"]
    # errors name the field and the daemon keeps serving
    dmp = client.call("learn", {"learner": "dmp", "demos": [client.call("demos/add", wave_demo())["id"]]})
    for service, req, words in [
            ("recognize", {"model": dmp["model"]["id"], "demo": ids[0]}, "motion_library"),
            ("models/update", {"id": dmp["model"]["id"], "demos": ids[:1]}, "cannot be updated"),
            ("plan", {"model": mid, "weights": [0.0] * 5}, "weights"),
            ("recognize", {"model": mid, "demo": ids[0], "fraction": 0.01}, "fraction")]:
        with pytest.raises(RemoteError) as e:
            client.call(service, req)
        assert e.value.code == "bad_request" and words in str(e.value), (service, e.value)
    assert client.call("info", {})["protocol"] == 1


def test_uci_characters_recognised():
    """Real handwriting: a library of 400 characters recognises 200 others (whole and first half), clearly better
    than nearest class mean on the same split (issue 44: recognition replaced by nearest class mean passed the
    old bounds, 0.9 and 0.7). Measured: 0.98 / 0.97 against nearest class mean's 0.90 / 0.875."""
    need_shared("uci_character_trajectories/characters_dev.npz")
    from benches.bench_library import head, load_characters, ncm_accuracy
    demos = load_characters()
    model, _ = MotionLibraryLearner().fit(demos[:400], {})
    test = demos[400:600]
    full = np.mean([model.recognize(d)["label"] == d.label for d in test])
    half = np.mean([model.recognize(head(d, 0.5), 0.5)["label"] == d.label for d in test])
    ncm = [ncm_accuracy(demos, np.arange(400), np.arange(400, 600), f) for f in (1.0, 0.5)]
    assert full >= 0.95 and half >= 0.9, (full, half)
    assert full >= ncm[0] + 0.05 and half >= ncm[1] + 0.05, (full, half, ncm)


def test_flat_is_dof_major():
    f = np.arange(6.0).reshape(3, 2)
    assert flat(f).tolist() == [0, 2, 4, 1, 3, 5]


def test_architectures_from_one_set_of_statistics_over_zenoh(client):
    ids = [client.call("demos/add", wire(d))["id"] for d in demos_of(10, seed=4)]
    mid = client.call("learn", {"learner": "motion_library", "demos": ids, "params": {"d": 6}})["model"]["id"]
    probe = {**wire(demos_of(1, seed=8)[0]), "label": None}
    joint = client.call("recognize", {"model": mid, "demo": probe})
    indep = client.call("recognize", {"model": mid, "demo": probe, "architecture": "independent"})
    only_y = client.call("recognize", {"model": mid, "demo": probe, "groups": {"pen_y": ["y"]}})
    assert as_array(joint["weights"], "w").shape == (6,) and as_array(indep["weights"], "w").shape == (12,)
    assert as_array(only_y["weights"], "w").shape == (6,)
    assert joint["label"] == indep["label"] == "line"
    # found: under the independent view the default (kernel) scores were replaced by the per-DoF eigenforce
    # ones while the reply still said "kernel"; the architecture changes the eigenforce recogniser only
    assert indep["method"] == joint["method"] == "kernel" and indep["scores"] == joint["scores"]
    eig = [client.call("recognize", {"model": mid, "demo": probe, "method": "eigenforces", **a})
           for a in ({}, {"architecture": "independent"})]
    assert eig[0]["method"] == eig[1]["method"] == "eigenforces" and eig[0]["scores"] != eig[1]["scores"]
    with pytest.raises(RemoteError, match="groups.pen"):
        client.call("recognize", {"model": mid, "demo": probe, "groups": {"pen": ["z"]}})


def test_the_default_recogniser_beats_nearest_neighbour_and_keeps_only_statistics():
    """Found: on the UCI characters the eigenforce recogniser lost to nearest neighbour (95.9 % / 85.9 % vs
    98.2 % / 96.2 %), and so did LDA on the positions (97.3 % / 94.5 %). The default is now a kernel
    discriminant on random Fourier features of the observed positions: per-label means and one pooled scatter,
    statistics only, updated recursively. It must recognise whole and half movements at least as well as
    nearest neighbour over all the training demos, on the same split; the seed's method stays available."""
    need_shared("uci_character_trajectories/characters_dev.npz")
    from benches.bench_library import head, load_characters, nn_accuracy
    demos = load_characters()
    learner = MotionLibraryLearner()
    train, test = demos[:600], demos[600:]
    model, _ = learner.fit(train, {})
    acc = {}
    for method in ("kernel", "positions", "eigenforces"):
        acc[method] = (np.mean([model.recognize(d, 1.0, None, method)["label"] == d.label for d in test]),
                       np.mean([model.recognize(head(d, 0.5), 0.5, None, method)["label"] == d.label for d in test]))
    nn = tuple(nn_accuracy(demos, np.arange(600), np.arange(600, len(demos)), f) for f in (1.0, 0.5))
    assert model.recognize(test[0])["method"] == "kernel"
    assert acc["kernel"][0] >= nn[0] and acc["kernel"][1] >= nn[1], (acc, nn)
    assert acc["kernel"][1] >= acc["eigenforces"][1] + 0.05, acc
    # the statistics are the same whether built at once or recursively, given the same feature map (memory
    # independent of the demos: D means per label and one D × D scatter)
    part, _ = learner.fit(train[:200], {"kernel_scale": model.kern["scale"]})
    learner.update(part, train[200:])
    assert np.allclose(part.kern["mean"], model.kern["mean"]) and np.allclose(part.kern["within"], model.kern["within"])
    assert np.allclose(part.pos_mean, model.pos_mean) and np.allclose(part.pos_within, model.pos_within)
    assert part.kern["within"].shape == (1000, 1000) and part.pos_within.shape == (model.T * 2, model.T * 2)
    assert [s["label"] for s in part.recognize(test[0])["scores"]] == [s["label"] for s in model.recognize(test[0])["scores"]]


def test_the_kernel_recogniser_from_a_sliver_falls_back_and_its_params_are_checked():
    """Below the first feature level (a tenth of the movement) there is no kernel feature: the positions decide.
    A library built with kernel_features 0 (or before the kernel statistics) recognises from positions, and
    asking it for the kernel names why not. The feature map survives a round trip through plain data."""
    demos = demos_of(6)
    learner = MotionLibraryLearner()
    model, _ = learner.fit(demos, {"samples": 50})
    probe = demos_of(1, seed=9)
    sliver = Demo(t=probe[1].t[:8], positions=probe[1].positions[:8], joint_names=["x", "y"])
    assert model.recognize(sliver, 0.08)["method"] == "positions"
    assert model.recognize(probe[1], 0.5)["method"] == "kernel"
    back = learner.load(model.to_data())
    assert back.recognize(probe[2])["scores"] == model.recognize(probe[2])["scores"]
    for broken in ({"scale": -1.0}, {"scale": 0.0}, {"within": np.zeros((7, 7))}):
        with pytest.raises(BadRequest, match="kern"):
            learner.load({**model.to_data(), "kern": {**model.kern, **broken}})
    plain, _ = learner.fit(demos, {"samples": 50, "kernel_features": 0})
    assert plain.kern is None and plain.recognize(probe[0])["method"] == "positions"
    with pytest.raises(BadRequest, match="no kernel statistics"):
        plain.recognize(probe[0], 1.0, None, "kernel")
    for bad, field in (({"kernel_features": 5000}, "params.kernel_features"), ({"kernel_scale": -1.0}, "params.kernel_scale"),
                       ({"kernel_scale": float("inf")}, "params.kernel_scale"), ({"kernel_features": "9"}, "params.kernel_features")):
        with pytest.raises(BadRequest, match=field):
            learner.fit(demos, bad)
    one, _ = learner.fit(demos[:1], {"samples": 30})           # one demo: the scale is its own size
    assert one.kern["scale"] > 0 and one.recognize(demos[0])["label"] == demos[0].label


def test_the_goal_of_a_partial_reach_is_estimated_better_than_by_doubling():
    """Found: from the first half of a min-jerk reach the goal was off by a median 17 % (doubling the half-way
    displacement: 3.5 %). The goal is now the end of the movement conditioned on the observed positions
    under the recognised label's Gaussian, with its standard deviation."""
    rng = np.random.default_rng(0)

    def reach(goal, T=121, duration=1.0):
        """A curved min-jerk reach (the hand bows to the left of the line), with sensor noise."""
        t = np.linspace(0, duration, T)
        s = t / duration
        mj = 10 * s**3 - 15 * s**4 + 6 * s**5
        start = rng.normal(0, 0.05, 2)
        d = goal - start
        bow = 0.15 * np.sin(np.pi * mj)[:, None] * np.array([-d[1], d[0]])
        noise = rng.normal(0, 2e-3, (T, 2))
        return Demo(t=t, positions=start + mj[:, None] * d + bow + noise, joint_names=["x", "y"], label="reach")
    train = [reach(rng.uniform(-1, 1, 2)) for _ in range(30)]
    model, _ = MotionLibraryLearner().fit(train, {})
    errors, doubling, inside = [], [], []
    for _ in range(20):
        goal = rng.uniform(-1, 1, 2)
        whole = reach(goal)
        half = Demo(t=whole.t[:61], positions=whole.positions[:61], joint_names=["x", "y"])
        amplitude = np.linalg.norm(goal - whole.positions[0])
        rec = model.recognize(half, 0.5)
        errors.append(np.linalg.norm(rec["goal"] - goal) / amplitude)
        doubling.append(np.linalg.norm(2 * half.positions[-1] - half.positions[0] - goal) / amplitude)
        inside.append(np.all(np.abs(rec["goal"] - goal) <= 3 * rec["goal_std"] + 1e-6))
        plan = model.plan(PlanRequest.from_wire({"observed": {"t": half.t, "positions": half.positions},
                                                 "fraction": 0.5}))
        assert np.allclose(plan.extra["goal_estimate"]["goal"], rec["goal"])
    assert np.median(errors) < np.median(doubling), (np.median(errors), np.median(doubling))
    assert np.median(errors) < 0.02 and np.mean(inside) >= 0.8, (np.median(errors), np.mean(inside))


def test_independent_is_built_from_each_dofs_own_normalised_forces():
    """Found: `independent` came from blocks of the jointly normalised scatter, not from per-DoF normalised
    forces (seed 000 §3.4.2). Each DoF's library now equals one learned from that DoF alone; the joint-block
    view stays as independent_blocks."""
    demos = demos_of(6, seed=2)
    learner = MotionLibraryLearner()
    model, _ = learner.fit(demos, {})
    for j, name in enumerate(["x", "y"]):
        alone, _ = learner.fit([Demo(t=d.t, positions=d.positions[:, j:j + 1], joint_names=[name], label=d.label)
                                for d in demos], {})
        mine = model.dof_library(j)
        for key in ("mean", "scatter", "within", "label_mean", "label_norm"):
            assert np.allclose(getattr(mine, key), getattr(alone, key), rtol=1e-9, atol=1e-12), (name, key)
    part, _ = learner.fit(demos[:7], {})
    learner.update(part, demos[7:])
    for key in ("mean", "scatter", "within", "label_mean", "label_norm", "norm_mean"):
        assert np.allclose(part.dof[key], model.dof[key], rtol=1e-9, atol=1e-12), key
    seed = model.view("independent")
    blocks = model.view("independent_blocks")
    test = demos_of(2, seed=9)
    for d in test:
        a = seed.recognize(d, 1.0, None, "eigenforces")
        b = blocks.recognize(d, 1.0, None, "eigenforces")
        assert a["scores"] != b["scores"]                       # two different architectures, both available
    assert np.mean([seed.recognize(d, 1.0, None, "eigenforces")["label"] == d.label for d in test]) >= 0.8


def test_a_library_of_noisy_demos_with_a_gap_plans_within_the_demos_speed():
    """8 demos with 1 mrad of sensor noise at 100 Hz (and one with a 0.3 s recording gap): the forces came from
    an interpolating quintic, so noise went into second derivatives and every plan ran 3-5x too fast. Plans
    stay within 1.5x the demos' peak speed, as they do from the clean demos, and the fit reports how far its
    estimate is from the samples."""
    from daemon.learning import Demo, PlanRequest
    from plugins.learners.motion_library import MotionLibraryLearner
    rng = np.random.default_rng(0)
    q0 = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])
    names = [f"panda_joint{i}" for i in range(1, 8)]
    clean, noisy, peak = [], [], 0.0
    for k in range(8):
        dur = 2.0 + 0.2 * k
        t = np.arange(0, dur, 0.01)
        s = t / dur
        mj = 10 * s**3 - 15 * s**4 + 6 * s**5
        X = q0 + np.outer(mj, np.array([0.4, 0.2, 0.1, 0.3, 0.1, 0.2, 0.1]) * (1 + 0.1 * k)) \
            + 0.05 * np.sin(np.pi * s)[:, None] * (-1) ** np.arange(7)
        peak = max(peak, np.abs(np.gradient(X, t, axis=0)).max())
        keep = np.ones(len(t), bool)
        if k == 2:
            keep[80:110] = False                     # a 0.3 s hole in the recording, real times kept
        for out, Xk in ((clean, X), (noisy, X + rng.normal(0, 1e-3, X.shape))):
            out.append(Demo.from_wire({"robot": "panda", "joint_names": names, "t": t[keep],
                                       "positions": Xk[keep], "label": "reach"}))
    for demos in (clean, noisy):
        model, report = MotionLibraryLearner().fit(demos, {})
        for d in demos:
            res = model.plan(PlanRequest.from_wire({"start": d.positions[0].tolist(), "goal": d.positions[-1].tolist()}))
            speed = np.abs(np.gradient(np.asarray(res.positions), np.asarray(res.t), axis=0)).max()
            assert speed <= 1.5 * peak, f"plan at {speed:.2f} rad/s, the demos peak at {peak:.2f}"
        est = report["estimate"]
        assert est["residual_max"] < (0.003 if demos is noisy else 1e-3)
    assert 0.0005 < np.mean(report["estimate"]["residual_rms"]) < 0.0015     # the noise it smoothed away: ~1 mrad


def test_a_library_movement_exported_as_a_dmp_plans_and_refines_like_one(client):
    """Seed 000 §3.2: a library movement (here planned for a new goal) becomes a DMP with the chosen number of
    bases — learn {learner: dmp, plan} — which reproduces it, keeps its lineage and refines like any DMP."""
    ids = [client.call("demos/add", wire(d))["id"] for d in demos_of(4, seed=3)]
    lib = client.call("learn", {"learner": "motion_library", "demos": ids})["model"]["id"]
    label = demos_of(1, seed=3)[0].label
    goal = (demos_of(1, seed=3)[0].positions[-1] + 0.1).tolist()
    plan = client.call("plan", {"model": lib, "label": label, "goal": goal, "dt": 0.01})
    out = client.call("learn", {"learner": "dmp", "plan": plan["id"], "params": {"n_bases": 40}})
    model = out["model"]
    assert model["learner"] == "dmp" and model["params"]["n_bases"] == 40
    demo = client.call("demos/get", {"id": model["demos"][0]})
    assert demo["meta"]["from_plan"] == plan["id"] and demo["meta"]["model"] == lib
    X = as_array(plan["positions"], "p", ndim=2)
    again = client.call("plan", {"model": model["id"], "dt": 0.01})
    Y = as_array(again["positions"], "p", ndim=2)
    n = min(len(X), len(Y))
    assert np.abs(Y[:n] - X[:n]).max() < 0.02 * np.ptp(X, axis=0).max()
    refined = client.call("refine", {"model": model["id"], "rewards": [{"term": "jerk"}], "episodes": 10,
                                     "rollouts": 5})
    assert refined["model"]["parent"] == model["id"] and refined["episodes"] == 10
    with pytest.raises(RemoteError, match=r"^bad_request: plan: give demos or a plan"):
        client.call("learn", {"learner": "dmp", "plan": plan["id"], "demos": ids[:1]})
    with pytest.raises(RemoteError) as e:
        client.call("learn", {"learner": "dmp", "plan": "p-nothere0"})
    assert e.value.code == "not_found"


def test_recognition_holds_on_splits_nobody_tuned_on():
    """The recogniser's constants were chosen on the split demos[:600] / [600:]. On three random splits of the
    UCI characters (seeds 11-13, never used while tuning), with margin: the kernel recogniser stays above 95 %
    whole and 93 % half-observed (measured 98.2-99.8 % / 95.8-98.2 %), beats nearest neighbour over all the
    training demos on average, and beats the seed's eigenforce recogniser on half movements by 5 points."""
    need_shared("uci_character_trajectories/characters_dev.npz")
    from benches.bench_library import head, load_characters, nn_accuracy
    demos = load_characters()
    mine, theirs = [], []
    for seed in (11, 12, 13):
        perm = np.random.default_rng(seed).permutation(len(demos))
        train, test = perm[:600], perm[600:]
        model, _ = MotionLibraryLearner().fit([demos[i] for i in train], {})
        probe = [demos[i] for i in test]
        full = np.mean([model.recognize(d)["label"] == d.label for d in probe])
        half = np.mean([model.recognize(head(d, 0.5), 0.5)["label"] == d.label for d in probe])
        eig = np.mean([model.recognize(head(d, 0.5), 0.5, None, "eigenforces")["label"] == d.label for d in probe])
        assert full >= 0.95 and half >= 0.93 and half >= eig + 0.05, (seed, full, half, eig)
        mine.append((full, half))
        theirs.append(tuple(nn_accuracy(demos, train, test, f) for f in (1.0, 0.5)))
    assert (np.mean(mine, axis=0) >= np.mean(theirs, axis=0)).all(), (mine, theirs)


def test_a_library_finds_its_own_labels_over_zenoh(client):
    """Unlabelled demos of three shapes, clustered in the eigenforce weights (params.clusters): every cluster is
    one shape, recognize answers with the cluster, and a new unlabelled demo joins the cluster of its shape."""
    rng = np.random.default_rng(5)
    t = np.linspace(0, 1, 60)
    shapes = [np.stack([t, np.sin(np.pi * t)], 1), np.stack([t, np.sin(2 * np.pi * t)], 1),
              np.stack([np.sin(np.pi * t), t ** 2], 1)]
    ids, truth = [], []
    for k in range(15):
        s = k % 3
        X = shapes[s] * (1 + 0.1 * rng.standard_normal()) + 0.005 * rng.standard_normal((60, 2))
        ids.append(client.call("demos/add", {"joint_names": ["x", "y"], "t": t, "positions": X})["id"])
        truth.append(s)
    lib = client.call("learn", {"learner": "motion_library", "demos": ids, "params": {"clusters": 3, "d": 5}})
    assert lib["model"]["fit"]["labels"] == ["cluster-0", "cluster-1", "cluster-2"]
    assert lib["fit"]["clustering"]["sizes"] == [5, 5, 5]
    got = [client.call("recognize", {"model": lib["model"]["id"], "demo": i})["label"] for i in ids]
    assert len(set(got)) == 3 and all(len({g for g, s in zip(got, truth) if s == k}) == 1 for k in range(3)), got
    new = client.call("demos/add", {"joint_names": ["x", "y"], "t": t, "positions": shapes[1] * 1.05})["id"]
    client.call("models/update", {"id": lib["model"]["id"], "demos": [new]})
    lab = client.call("recognize", {"model": lib["model"]["id"], "demo": new})["label"]
    assert lab == got[1]                                     # the cluster of the second shape
    with pytest.raises(RemoteError) as e:
        client.call("learn", {"learner": "motion_library", "demos": ids[:2], "params": {"clusters": 3}})
    assert e.value.code == "bad_request" and e.value.message.startswith("params.clusters"), e.value.message


def test_clustering_uci_characters_is_as_pure_as_k_means_on_positions():
    """Seed 000 §3.4 says the library clusters movements: with the labels hidden, k-means in the first d = 30
    eigenforce weights is about as pure as k-means (the same seeding and restarts) on the resampled positions —
    not better: 78.2 vs 73.7 % on all 1000 characters, 79.2 / 77.3 / 77.8 vs 79.5 / 80.3 / 77.0 % on three
    subsets of 600 (here the first 600). A random assignment would be ~12 %."""
    need_shared("uci_character_trajectories/characters_dev.npz")
    from benches.bench_library import load_characters
    from plugins.learners.motion_library import best_kmeans, purity
    demos = load_characters()[:600]
    truth = np.array([d.label for d in demos])
    k = len(set(truth))
    _, fit = MotionLibraryLearner().fit(demos, {"clusters": k})
    P = np.stack([(lambda Y: (Y - Y[0]).T.ravel())(resample(d.t, d.positions, 1.0, 100)[0]) for d in demos])
    pos = purity(best_kmeans(P, k)[1], truth)
    assert fit["clustering"]["purity"] > pos - 0.03 and fit["clustering"]["purity"] > 0.7, (fit["clustering"], pos)


def test_a_library_is_stored_with_its_symmetric_statistics_halved_and_old_data_still_reads():
    """A 7-DoF library was 21 MB in the store: its scatters are symmetric, and now stored as upper triangles
    (data version 2, exact); version-1 data (full matrices) still loads."""
    from daemon.codec import pack
    from tests.conftest import reach_demo
    rng = np.random.default_rng(0)
    demos = []
    for i in range(6):
        d = reach_demo(n=7)
        demos.append(Demo(t=d["t"], positions=d["positions"] * (1 + 0.1 * rng.standard_normal(7)),
                          joint_names=d["joint_names"], label="ab"[i % 2]))
    learner = MotionLibraryLearner()
    model, _ = learner.fit(demos, {})
    full, packed = len(pack(model.full_data())), len(pack(model.to_data()))
    assert packed < 0.55 * full, (packed, full)                 # 20.9 MB → 10.5 MB at 7 DoFs
    back = learner.load(model.to_data())
    for name in ("scatter", "within", "pos_within"):
        assert np.array_equal(getattr(back, name), getattr(model, name)), name
    assert np.array_equal(back.kern["within"], model.kern["within"]) and np.array_equal(back.dof["within"],
                                                                                          model.dof["within"])
    old = learner.load({**model.full_data(), "version": 1})
    assert np.array_equal(old.scatter, model.scatter) and old.recognize(demos[0])["label"] == "a"


def test_recognising_at_every_fraction_keeps_a_bounded_cache_and_the_same_answers():
    """A partial movement's factorisations are cached per observed row count: a client asking for every fraction
    in turn must not grow the model past MotionLibrary.CACHED of them, and an answer recomputed after its entry
    was evicted is the one first given (labels, distances and the goal estimate)."""
    model, _ = MotionLibraryLearner().fit(demos_of(6), {})
    probe = shape("s", np.random.default_rng(3))
    fractions = np.linspace(0.05, 1.0, 120)
    first = [model.recognize(probe, float(f)) for f in fractions]
    assert 0 < len(model._pos) <= model.CACHED
    again = model.recognize(probe, float(fractions[0]))          # long evicted
    assert again["label"] == first[0]["label"]
    assert [s["distance"] for s in again["scores"]] == pytest.approx([s["distance"] for s in first[0]["scores"]])
    np.testing.assert_allclose(again["goal"], first[0]["goal"])
    np.testing.assert_allclose(again["goal_std"], first[0]["goal_std"])
