"""Refinement by PoWER: the update by hand, better returns on a via-point task, ask/tell = the built-in
loop, unsafe candidates never rolled out, the eigenforce space of a motion library, MuJoCo rollouts."""

import contextlib

import numpy as np
import pytest

from daemon import codec
from daemon.client import Client, RemoteError
from daemon.refine import Power, power_update
from daemon.rewards import Rollout, cost
from tests.conftest import reach_demo, start_daemon


def test_power_update_equals_the_hand_computed_one():
    theta = np.array([1.0, -1.0])
    samples = np.array([[2.0, -1.0], [1.0, 0.0], [0.0, -3.0]])
    returns = np.array([0.5, 0.25, 0.0])
    # the best two: θ + ((1, 0)·0.5 + (0, 1)·0.25) / 0.75 = (1 + 2/3, −1 + 1/3)
    assert np.allclose(power_update(theta, samples, returns, n_best=2), [1 + 2 / 3, -1 + 1 / 3])
    # all three: the zero-return episode adds nothing
    assert np.allclose(power_update(theta, samples, returns, n_best=3), [1 + 2 / 3, -1 + 1 / 3])
    assert np.allclose(power_update(theta, samples, np.zeros(3), n_best=3), theta)   # nothing to learn from
    p = Power(theta, [1.0, 1.0], exploration=0.5, rollouts=3, n_best=2, seed=0, weighting="returns")
    cands = p.ask()
    assert cands.shape == (3, 2) and np.array_equal(p.ask(), cands)     # asked twice: the same candidates
    p.tell([0.5, 0.25, 0.0])
    assert np.allclose(p.theta, power_update(theta, cands, np.array([0.5, 0.25, 0.0]), 2))


def test_normalized_weights_are_the_hand_computed_ones_and_ignore_the_cost_scale():
    theta = np.array([1.0, -1.0])
    samples = np.array([[2.0, -1.0], [1.0, 0.0], [0.0, -3.0]])
    # costs 1, 2, 3 (log returns −1, −2, −3), the best two: weights 1 and e^-10
    w = np.exp(-10.0)
    expect = theta + (np.array([1.0, 0.0]) + w * np.array([0.0, 1.0])) / (1 + w)
    log_r = np.array([-1.0, -2.0, -3.0])
    assert np.allclose(power_update(theta, samples, np.exp(log_r), 2, log_r), expect)
    # the same costs in other units (× 1e3): returns all underflow to 0, the update is the same
    assert np.allclose(power_update(theta, samples, np.exp(1e3 * log_r), 2, 1e3 * log_r), expect)
    assert np.allclose(power_update(theta, samples, np.exp(1e3 * log_r), 2), theta)      # PoWER's own: stuck
    # an unsafe episode (R = 0, log R = −inf) weighs nothing; all equal: the plain mean of the best
    assert np.allclose(power_update(theta, samples, np.zeros(3), 3, np.array([-1.0, -1.0, -np.inf])),
                       theta + (np.array([1.0, 0.0]) + np.array([0.0, 1.0])) / 2)
    p = Power(theta, [1.0, 1.0], exploration=0.5, rollouts=3, n_best=2, seed=0)   # the default
    cands = p.ask()
    p.tell(np.exp(1e3 * log_r), 1e3 * log_r)
    assert np.allclose(p.theta, cands[0] + (cands[1] - cands[0]) * w / (1 + w))


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    d, ep = start_daemon(tmp_path_factory.mktemp("refine") / "data", simulate=["panda"])
    c = Client([ep], timeout=120)
    demo = reach_demo(n=3)
    did = c.call("demos/add", demo)["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [did], "params": {"n_bases": 15}})["model"]
    plan = codec.decode_arrays(c.call("plan", {"model": model["id"]}))
    k = len(plan["t"]) // 2
    task = {"model": model["id"], "rollouts": 5, "exploration": 0.3, "seed": 7,
            "rewards": [{"term": "via", "t": float(plan["t"][k]), "point": (plan["positions"][k] + [0.05, 0, 0]).tolist()},
                        {"term": "demo", "weight": 0.1, "tolerance": 0.05}]}
    try:
        yield d, c, task, did
    finally:
        c.close()
        d.stop()


def test_refinement_raises_the_return_on_a_via_point_task_and_is_deterministic(lab):
    d, c, task, _ = lab
    a = c.call("refine", {**task, "episodes": 100})
    b = c.call("refine", {**task, "episodes": 100})
    assert a["returns"] == b["returns"] and a["best_return"] == b["best_return"]     # the same seed, the same run
    assert a["episodes"] == 100 and len(a["returns"]) == 100
    assert a["best_return"] > 100 * a["initial_return"]        # the via point is 5 cm off: exp(−25) at the start
    assert a["model"]["parent"] == task["model"] and a["model"]["id"] != task["model"]
    plan = codec.decode_arrays(c.call("plan", {"model": a["model"]["id"]}))
    k = len(plan["t"]) // 2
    miss = np.linalg.norm(plan["positions"][k] - task["rewards"][0]["point"])
    # from 5 cm to 1.0 cm in 100 episodes; with the update replaced by none (random search around θ₀, the same
    # episodes) 1.7 cm and a best return of 0.054 (here 0.23)
    assert miss < 0.013 and a["best_return"] > 0.12, (miss, a["best_return"])
    other = c.call("refine", {**task, "episodes": 100, "seed": 8})
    assert other["returns"] != a["returns"]


def test_ask_tell_gives_the_built_in_loops_result_with_the_same_returns(lab):
    d, c, task, _ = lab
    built_in = c.call("refine", {**task, "episodes": 30})
    first = c.call("refine/start", task)
    session, cands = first["session"], first["candidates"]
    reference = None
    terms = [dict(t, weight=float(t.get("weight", 1.0))) for t in task["rewards"]]
    while True:
        returns = []
        for cand in cands:
            plan = codec.decode_arrays(cand["plan"])
            if reference is None:        # the movement refinement started from: the model's own plan
                reference = codec.decode_arrays(c.call("plan", {"model": task["model"]}))["positions"]
            r = Rollout(t=plan["t"], joint_names=plan["joint_names"], positions=plan["positions"],
                        velocities=plan["velocities"], efforts=np.zeros_like(plan["positions"]), contacts=[],
                        plan=plan, reference=reference)
            returns.append(float(np.exp(-cost(terms, r, {})[0])))      # evaluated here, by the client
        reply = c.call("refine/tell", {"session": session, "returns": returns})
        if reply["episodes"] >= 30:
            break
        cands = reply["candidates"]
    done = c.call("refine/stop", {"session": session})
    assert np.allclose(done["returns"], built_in["returns"], rtol=1e-9, atol=1e-300)
    a = codec.decode_arrays(c.call("models/get", {"id": done["model"]["id"]})["data"])
    b = codec.decode_arrays(c.call("models/get", {"id": built_in["model"]["id"]})["data"])
    assert np.allclose(a["weights"], b["weights"])
    with pytest.raises(RemoteError) as e:
        c.call("refine/tell", {"session": session, "returns": [1.0]})
    assert e.value.code == "not_found"


def test_bad_refine_requests_name_the_field(lab):
    d, c, task, _ = lab
    for bad, field in [({"rewards": [{"term": "vai"}]}, "rewards[0].term"),
                       ({"rewards": [{"term": "via", "t": 1.0, "point": [1, 2]}]}, "rewards[0].point"),
                       ({"request": {"dt": "fast"}}, "request.dt"),
                       ({"request": {"coupling": True}}, "request.coupling"),
                       ({"simulator": "warp"}, "simulator")]:
        with pytest.raises(RemoteError) as e:
            c.call("refine", {**task, "episodes": 5, **bad})
        assert e.value.code == "bad_request" and e.value.message.startswith(field), (bad, e.value.message)


def test_unsafe_candidates_get_the_worst_return_and_are_never_rolled_out(lab, monkeypatch):
    """A panda reach with a ball beside its path: wide exploration makes some candidates hit it; those get
    return 0 and never reach a rollout."""
    from daemon import refine
    from tests.test_safe_execution import DEFAULT, PANDA, ee, quintic, sphere
    d, c, _, _ = lab
    panda = d.robots.get("panda")
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.6, 0.3, 0, 0.3, 0, 0, 0]), 1.0, 51)
    did = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [did], "params": {"n_bases": 10}})["model"]
    P = ee(panda, PANDA, X)
    ball = sphere("ball", P[25] + np.array([0.0, 0.0, -0.08]), r=0.05)
    rolled = []
    real = refine.Session.rollout

    def spy(self, cand, out=None):
        rolled.append(cand["safe"])
        return real(self, cand, out)
    monkeypatch.setattr(refine.Session, "rollout", spy)
    task = {"model": model["id"], "obstacles": [ball], "episodes": 40, "rollouts": 10,
            "exploration": 0.1, "seed": 3, "rewards": [{"term": "demo", "tolerance": 0.1}]}
    monkeypatch.setattr(refine, "BACKOFF", ())               # refused candidates are not tried shorter
    r = c.call("refine", task)
    assert r["initial_return"] > 0, r
    assert r["unsafe"] > 0 and r["returns"].count(0.0) >= r["unsafe"] and r["backed_off"] == 0
    assert rolled and all(rolled)                            # only safe candidates were rolled out
    assert len(rolled) == 40 - r["unsafe"] + 2               # + the initial and the final evaluation
    # exploration within the robot's limits: the refused ones run at a shorter step instead, ≤ 5 % stay unsafe
    monkeypatch.setattr(refine, "BACKOFF", (0.5, 0.25, 0.1))
    shaped = c.call("refine", task)
    assert shaped["backed_off"] > 0 and shaped["unsafe"] <= 0.05 * 40 < r["unsafe"], (shaped, r["unsafe"])


def test_a_motion_library_is_refined_in_its_first_eigenforces(lab):
    d, c, _, _ = lab
    rng = np.random.default_rng(0)
    ids = []
    for i in range(8):
        demo = reach_demo(n=3)
        demo["positions"] = demo["positions"] * (1 + 0.1 * rng.standard_normal(3)) + 0.02 * np.sin(
            np.linspace(0, np.pi, len(demo["t"])))[:, None] * rng.standard_normal(3)
        ids.append(c.call("demos/add", {**demo, "label": "reach"})["id"])
    lib = c.call("learn", {"learner": "motion_library", "demos": ids, "params": {"d": 4}})["model"]
    base = codec.decode_arrays(c.call("plan", {"model": lib["id"], "label": "reach", "start": [0, 0, 0]}))
    k = len(base["t"]) // 2
    via = (base["positions"][k] + [0.03, -0.02, 0]).tolist()
    r = c.call("refine", {"model": lib["id"], "label": "reach", "d": 3, "request": {"start": [0, 0, 0]},
                          "episodes": 100, "exploration": 0.5, "seed": 1,
                          "rewards": [{"term": "via", "t": float(base["t"][k]), "point": via}]})
    assert r["best_return"] > 1e-3, r["best_return"]      # 5e-13 → 0.07; random search around θ₀: 9e-8
    data = codec.decode_arrays(c.call("models/get", {"id": r["model"]["id"]})["data"])
    assert data["refined"]["d"] == 3 and data["refined"]["weights"].shape == (3,) and data["refined"]["label"] == "reach"
    assert c.call("recognize", {"model": r["model"]["id"], "demo": ids[0]})["label"] == "reach"   # still a library


def test_refinement_in_mujoco_halves_the_summed_cost_in_100_episodes(lab):
    """Returns exp(−cost) of this task are ~1e-13 (PoWER's own weights then differ by 1e-13 and it followed
    noise: 5.4e-14 → 3.6e-13 in 50 episodes); here they are all 0.0 and ``weighting: returns`` ends at 762 of
    916. The normalised weights do not depend on the cost's scale: 916 → 237. With the update replaced by none
    (random search around θ₀, the same 100 episodes) the best cost went 916 → 762 too."""
    pytest.importorskip("mujoco")
    d, c, _, _ = lab
    from benches.bench_refine import mujoco_task
    r = c.call("refine", {**mujoco_task(c), "episodes": 100}, timeout=300)
    print({k: r[k] for k in ("initial_cost", "best_cost", "costs", "unsafe", "backed_off")})
    assert r["episodes"] == 100 and r["costs"]["0:effort"] > 0        # MuJoCo measured efforts (kinematic: 0)
    assert r["best_cost"] <= 0.5 * r["initial_cost"], r
    assert r["costs"]["3:contact"] == 0                                  # never bought by touching the ball
    assert r["unsafe"] <= 5, r                                            # ≤ 5 % of the candidates refused


@contextlib.contextmanager
def daemon_with_plugin(tmp_path, module):
    """A Client of an in-process daemon whose plugin host also has ``module`` registered."""
    from daemon.config import Config
    from daemon.plugins import PluginHost
    from daemon.server import Daemon
    from tests.conftest import endpoint
    host = PluginHost()
    host.load_entry_points()
    host.register_plugin(module, module.__name__)
    ep = endpoint()
    d = Daemon(Config.load(None, listen=[ep], data_dir=str(tmp_path / "data"), rerun={"mode": "off"},
                           check_replies=True), host=host).start()
    try:
        with Client([ep], timeout=60) as c:
            yield c
    finally:
        d.stop()


def test_a_reward_term_comes_in_as_a_plugin(tmp_path):
    """register_rewards: a plugin's cost term (here: the height of the middle point) is used by name; a term
    that returns a negative cost is refused naming it."""
    import types
    from daemon import hookimpl

    def low_end(term, rollout):
        return float(rollout.positions[len(rollout.t) // 2, 2] ** 2) / term.get("scale", 0.01) ** 2

    def broken(term, rollout):
        return -1.0

    mod = types.ModuleType("myrewards")

    @hookimpl
    def register_rewards(register):
        register(low_end, name="low_end")
        register(broken, name="broken")
    mod.register_rewards = register_rewards
    with daemon_with_plugin(tmp_path, mod) as c:
        assert "low_end" in c.call("info")["rewards"]
        did = c.call("demos/add", reach_demo(n=3))["id"]
        model = c.call("learn", {"learner": "dmp", "demos": [did], "params": {"n_bases": 10}})["model"]
        r = c.call("refine", {"model": model["id"], "episodes": 50, "exploration": 0.3, "seed": 2,
                              "rewards": [{"term": "low_end", "scale": 0.1}]})
        # 1e-9 → 9e-3 in 50 episodes; random search around θ₀: 3e-7
        assert r["best_return"] > 1e-3 > 1e3 * r["initial_return"] and "0:low_end" in r["costs"], r
        with pytest.raises(RemoteError) as e:
            c.call("refine", {"model": model["id"], "episodes": 5, "rewards": [{"term": "broken"}]})
        assert e.value.code == "bad_request" and "rewards[0]" in e.value.message and "broken" in e.value.message


def test_a_cartesian_dmp_is_refined_on_its_path(lab):
    """A pose-space primitive (no robot): PoWER on the inner DMP's weights moves its path through a via point."""
    d, c, _, _ = lab
    t = np.linspace(0, 2.0, 101)
    s = t / 2.0
    P = np.stack([0.3 + 0.2 * s, 0.1 * np.sin(np.pi * s), 0.4 + 0 * s], 1)
    Q = np.tile([0.0, 0.0, 0.0, 1.0], (101, 1))
    did = c.call("demos/add", {"space": "pose", "frame": "tool", "t": t, "positions": P, "orientations": Q})["id"]
    model = c.call("learn", {"learner": "cartesian_dmp", "demos": [did], "params": {"n_bases": 10}})["model"]
    via = (P[50] + [0.0, 0.0, 0.03]).tolist()
    r = c.call("refine", {"model": model["id"], "episodes": 200, "exploration": 0.1, "seed": 4,
                          "rewards": [{"term": "via", "t": 1.0, "point": via}]})
    assert r["best_return"] > 10 * r["initial_return"]
    plan = codec.decode_arrays(c.call("plan", {"model": r["model"]["id"]}))
    miss = np.linalg.norm(plan["poses"]["positions"][50] - via)
    assert miss < 0.025, miss                              # from 3 cm: on its way in 200 episodes


def test_a_cartesian_dmp_of_a_robot_is_refined_through_ik(lab):
    """A pose-space primitive of the panda: every candidate's pose path goes through IK to joints, is gated on
    the robot and rolled out; the via point is the hand's."""
    from daemon.ik import matrix_to_quat_xyzw
    from tests.test_safe_execution import DEFAULT, PANDA, quintic
    d, c, _, _ = lab
    panda = d.robots.get("panda")
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.5, 0.2, 0, 0.3, 0, 0, 0]), 2.0, 51)
    P, R = panda.fk(panda.to_q(PANDA, X), "panda_hand_tcp")
    did = c.call("demos/add", {"robot": "panda", "space": "pose", "frame": "panda_hand_tcp", "t": t, "positions": P,
                               "orientations": matrix_to_quat_xyzw(R)})["id"]
    model = c.call("learn", {"learner": "cartesian_dmp", "demos": [did], "params": {"n_bases": 8}})["model"]
    via = (P[25] + [0.0, 0.0, 0.02]).tolist()
    r = c.call("refine", {"model": model["id"], "episodes": 30, "exploration": 0.05, "seed": 1,
                          "rewards": [{"term": "via", "frame": "panda_hand_tcp", "t": 1.0, "point": via}]})
    # 0.018 → 0.032 in 30 episodes; random search around θ₀: 0.023
    assert r["episodes"] == 30 and r["best_return"] > 1.5 * r["initial_return"] > 0, r
    plan = c.call("plan", {"model": r["model"]["id"]})
    assert plan["check"]["ok"] and plan["joint_names"][:7] == PANDA


def test_the_guides_refinable_learner_is_refined(tmp_path):
    """docs/plugins.md shows the two methods that make a learner refinable, on the example minjerk learner. Those
    very lines, added to the example's model, let PoWER move its goal onto a reward's point; an option the model
    does not take is refused naming it."""
    import importlib.util
    import textwrap
    import types
    from pathlib import Path

    from daemon import hookimpl
    from daemon.errors import BadRequest
    from daemon.learning import from_data

    root = Path(__file__).resolve().parents[1]
    guide = (root / "docs" / "plugins.md").read_text()
    block = guide.split("### A refinable learner", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    spec = importlib.util.spec_from_file_location("minjerk_example", root / "examples" / "motiond_examples" / "minjerk.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    ns = {"np": np, "BadRequest": BadRequest}
    exec(textwrap.dedent(block), ns)                                 # noqa: S102 - the guide's own lines
    Model = type("MinJerkModel", (example.MinJerkModel,),
                 {"parameters": ns["parameters"], "with_parameters": ns["with_parameters"]})
    ns["MinJerkModel"] = Model

    class Learner(example.MinJerkLearner):
        def fit(self, demos, params):
            m, report = super().fit(demos, params)
            return Model(m.joint_names, m.robot, m.duration, m.start, m.goal), report

        def load(self, data):
            return from_data(Model, data, self.name)

    mod = types.ModuleType("refinable_minjerk")

    @hookimpl
    def register_learners(register):
        register(Learner, name="minjerk")
    mod.register_learners = register_learners
    with daemon_with_plugin(tmp_path, mod) as c:
        demo = reach_demo(n=3)
        did = c.call("demos/add", demo)["id"]
        model = c.call("learn", {"learner": "minjerk", "demos": [did]})["model"]
        target = demo["positions"][-1] + np.array([0.05, -0.04, 0.03])
        r = c.call("refine", {"model": model["id"], "episodes": 60, "exploration": 0.3, "seed": 1,
                              "rewards": [{"term": "goal", "point": target.tolist(), "tolerance": 0.05}]})
        assert r["best_return"] > r["initial_return"], r
        refined = r["model"]["id"]
        assert c.call("models/get", {"id": refined})["model"]["parent"] == model["id"]
        end = codec.decode_arrays(c.call("plan", {"model": refined}))["positions"][-1]
        assert np.linalg.norm(end - target) < 0.5 * np.linalg.norm(demo["positions"][-1] - target)
        with pytest.raises(RemoteError) as e:
            c.call("refine", {"model": model["id"], "episodes": 5, "label": "a",
                              "rewards": [{"term": "goal", "point": target.tolist()}]})
        assert e.value.code == "bad_request" and e.value.message.startswith("label:"), e.value.message


def test_power_beats_random_search_with_the_same_budget(lab, monkeypatch):
    """The update is what learns: with PoWER's update replaced by none (pure random search around θ₀, best of
    the same 100 episodes) the via point is missed about twice as far. (The older tests here pass either way.)"""
    import daemon.refine as refine
    d, c, task, _ = lab
    k = None

    def miss(model_id):
        nonlocal k
        plan = codec.decode_arrays(c.call("plan", {"model": model_id}))
        k = len(plan["t"]) // 2 if k is None else k
        return float(np.linalg.norm(plan["positions"][k] - task["rewards"][0]["point"]))
    seeds = range(4)
    power = [miss(c.call("refine", {**task, "episodes": 100, "seed": s})["model"]["id"]) for s in seeds]
    monkeypatch.setattr(refine, "power_update", lambda theta, *_: np.array(theta, float))
    random = [miss(c.call("refine", {**task, "episodes": 100, "seed": s})["model"]["id"]) for s in seeds]
    print("miss, PoWER:", power, "random search:", random)
    assert np.median(power) < 0.7 * np.median(random), (power, random)
    assert max(power) < 0.015 < max(random), (power, random)


def test_the_benchs_cma_es_baseline_learns_what_random_sampling_does_not():
    """Issue 44: the refinement bench compares PoWER with CMA-ES (docs/simulation.md), and CMA-ES replaced by
    random sampling failed no test. Here the bench's own ``run_cma`` on its via-point task (the EPFL demo, 100
    episodes, 3 seeds) against the baseline it must beat: the same budget of samples at the same σ around θ₀.
    Measured: CMA-ES best returns 0.45, 0.36, 0.11; random sampling 0, 0, 0 (initial return 2e-12)."""
    from tests.conftest import need_shared
    need_shared("epfl_kuka_3d_kinesthetic")
    from benches import bench_refine as bench
    from daemon.learning import PlanRequest
    from plugins.learners.dmp import DmpLearner
    demo = bench.load_demos()[0]
    terms, obstacles = bench.task(demo)
    dmp, _ = DmpLearner().fit([demo], {})
    request = {"start": demo.positions[0].tolist(), "goal": demo.positions[-1].tolist(), "duration": demo.duration,
               "dt": 0.02}
    reference = dmp.plan(PlanRequest.from_wire(dict(request))).positions
    theta0, scale = dmp.parameters({})

    def evaluator():
        return bench.Evaluator(dmp, request, terms, obstacles, reference)

    def random_sampling(ev, seed, episodes=100, sigma=0.1):
        rng = np.random.default_rng(seed)
        return [ev(theta0 + sigma * scale * rng.standard_normal(theta0.size)) for _ in range(episodes)]
    saved = bench.EPISODES
    try:
        bench.EPISODES = 100
        cma_best = [max(bench.run_cma(evaluator(), theta0, scale, s, 0.1)) for s in range(3)]
    finally:
        bench.EPISODES = saved
    rand_best = [max(random_sampling(evaluator(), s)) for s in range(3)]
    initial = evaluator()(theta0)
    print("best returns, CMA-ES:", cma_best, "random sampling:", rand_best, "initial:", initial)
    assert np.median(cma_best) > 0.05 and min(cma_best) > 1e3 * max(initial, max(rand_best), 1e-12), \
        (cma_best, rand_best, initial)
