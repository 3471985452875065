"""Refinement (``python -m benches --only refine``): does exploring in the first eigenforces find new
motions faster (seed 000's claim)? PoWER on a motion library's first d eigenforce weights (a library of
the 21 demos of one task, and one of all 86 EPFL demos of 7 tasks) vs PoWER on the raw DMP weights vs
separable CMA-ES (``cma``, 10 per generation) on the raw DMP weights; same task, same seeds, one run.

Task (the EPFL kinesthetic via-point demonstrations, 3-D end-effector paths of a KUKA LWR, as an
abstract 3-DoF movement rolled out kinematically, loaded with their real times by ``benches.data``):
the movement to refine is demo 0 of ``3D_viapoint_1``, imitated by a DMP and, in each library, by its
own first d eigenforce weights. The refined movement must pass a new via point 5 cm off demo 0 at mid
time and keep 3 cm clearance from a sphere next to its path, staying near the demo. Reported: the
episodes each method needs to reach 95 % of the best return found in that seed (by any method), and
to reach a return of 0.5 (a bar that does not depend on which methods are compared), median over 10
seeds. Also: a panda reach past a ball with low effort refined through the service in MuJoCo (the
summed cost reached, episodes per second) and MuJoCo's real-time factor at a 1 kHz control rate.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from benches.common import row
from daemon.learning import Demo, PlanRequest
from daemon.refine import Power
from daemon.rewards import Rollout, cost

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "epfl_kuka_3d_kinesthetic" / "3D_viapoint_1.mat"
SEEDS = 10
EPISODES = 200
ROLLOUTS = 5
D = 6


def load_demos(path: Path = DATA, label: str = "via") -> list[Demo]:
    """The 3-D end-effector paths of one EPFL file with their real times (``benches.data``: recording holes get
    their real duration, never a one-step jump)."""
    from benches.data import epfl_file
    return [Demo(t=t, positions=P, joint_names=["x", "y", "z"], label=label, id=f"epfl-{path.stem}-{i}")
            for i, (t, P, _) in enumerate(epfl_file(path))]


def task(demo: Demo):
    """Reward terms: a via point 5 cm off the demo at mid time (perpendicular to its direction there), a
    sphere 4 cm beside the path at 70 % of the time to keep 3 cm from, and the demo itself."""
    t, X = demo.t, demo.positions
    k = len(t) // 2
    tangent = X[k + 1] - X[k - 1]
    side = np.cross(tangent, [0, 0, 1.0])
    side /= np.linalg.norm(side)
    via = X[k] + 0.05 * side
    j = int(0.7 * len(t))
    ball = {"name": "ball", "shape": "sphere", "size": [0.03],
            "pose": {"position": (X[j] - 0.05 * side).tolist(), "orientation": [0, 0, 0, 1]}}
    terms = [{"term": "via", "t": float(t[k]), "point": via.tolist(), "tolerance": 0.01, "weight": 1.0},
             {"term": "clearance", "distance": 0.03, "tolerance": 0.01, "weight": 1.0},
             {"term": "demo", "tolerance": 0.05, "weight": 0.2}]
    return terms, [ball]


def family_task(demo: Demo, demos: list[Demo]):
    """A new motion of the same family: pass, at mid time, the mid point of the demo whose mid point is
    farthest from this one's (every demo passes the dataset's via point; this one is elsewhere on it)."""
    k = len(demo.t) // 2
    mids = np.array([d.positions[len(d.t) // 2] for d in demos])
    other = int(np.argmax(np.linalg.norm(mids - demo.positions[k], axis=1)))
    terms = [{"term": "via", "t": float(demo.t[k]), "point": mids[other].tolist(), "tolerance": 0.1, "weight": 1.0}]
    return terms, [], float(np.linalg.norm(mids[other] - demo.positions[k]))


class Evaluator:
    """Returns of parameter vectors of one model on the task (kinematic rollouts: the plan itself)."""

    def __init__(self, model, request: dict, terms, obstacles, reference):
        self.model, self.terms, self.obstacles, self.reference = model, terms, obstacles, reference
        self.request = request
        self.episodes = 0

    def __call__(self, theta) -> float:
        self.episodes += 1
        res = self.model.with_parameters(np.asarray(theta)).plan(PlanRequest.from_wire(dict(self.request)))
        r = Rollout(t=res.t, joint_names=list(self.model.joint_names), positions=res.positions,
                    velocities=res.velocities, efforts=np.zeros_like(res.positions), contacts=[],
                    plan={}, obstacles=self.obstacles, reference=self.reference)
        return math.exp(-cost(self.terms, r, {})[0])


def run_power(ev: Evaluator, theta0, scale, seed: int, exploration: float) -> list[float]:
    p = Power(theta0, scale, exploration=exploration, rollouts=ROLLOUTS, n_best=10, seed=seed)
    while len(p.returns) < EPISODES:
        p.tell([ev(c) for c in p.ask()])
    return p.returns


def run_cma(ev: Evaluator, theta0, scale, seed: int, exploration: float) -> list[float]:
    """Separable CMA-ES (diagonal covariance: 339 weights are too many for a full one in 200 episodes), 10
    candidates per generation, σ = exploration × the same per-parameter scale PoWER explores with."""
    import cma
    es = cma.CMAEvolutionStrategy(np.zeros_like(theta0), exploration,
                                  {"seed": seed + 1, "verbose": -9, "CMA_stds": scale, "maxfevals": EPISODES,
                                   "CMA_diagonal": True, "popsize": 10})
    returns = []
    while len(returns) < EPISODES and not es.stop():
        xs = es.ask()
        R = [ev(theta0 + x) for x in xs]
        returns.extend(R)
        es.tell(xs, [-math.log(max(r, 1e-300)) for r in R])        # CMA-ES minimises the cost
    return returns[:EPISODES]


def to_reach(returns, target: float) -> int:
    best = np.maximum.accumulate(returns)
    hit = np.nonzero(best >= target)[0]
    return int(hit[0]) + 1 if hit.size else EPISODES + 1


def all_epfl_demos() -> list[Demo]:
    """Every EPFL demo (7 tasks, 86 demos), labelled by its file: what seed 000 means by a library."""
    from benches.data import epfl_files
    return [d for path in epfl_files() for d in load_demos(path, label=path.stem)]


def via_point_rows(family: bool = False) -> list[dict]:
    from plugins.learners.dmp import DmpLearner
    from plugins.learners.motion_library import MotionLibraryLearner
    demos = load_demos()
    everything = all_epfl_demos()
    demo = demos[0]
    if family:
        terms, obstacles, offset = family_task(demo, demos)
        tag = f"family via ({100 * offset:.0f} cm)"
    else:
        terms, obstacles = task(demo)
        tag = "new via 5 cm + clearance"
    dmp, _ = DmpLearner().fit([demo], {})
    lib, _ = MotionLibraryLearner().fit(demos, {"d": D})
    big, _ = MotionLibraryLearner().fit(everything, {"d": D})
    request = {"start": demo.positions[0].tolist(), "goal": demo.positions[-1].tolist(), "duration": demo.duration,
               "dt": 0.02}
    reference = dmp.plan(PlanRequest.from_wire(dict(request))).positions
    th_dmp, sc_dmp = dmp.parameters({})
    th_lib, sc_lib = lib.parameters({"d": D, "demo": demo})
    th_big, sc_big = big.parameters({"d": D, "demo": demo})
    methods = {      # name: (model, θ₀, scale, algorithm, the explorations tried)
        f"PoWER, first {D} eigenforces (21 demos, 1 task)": (lib, th_lib, sc_lib, run_power, (0.1, 0.3, 1.0)),
        f"PoWER, first {D} eigenforces ({len(everything)} demos, 7 tasks)": (big, th_big, sc_big, run_power,
                                                                            (0.1, 0.3, 1.0)),
        f"PoWER, DMP weights ({th_dmp.size})": (dmp, th_dmp, sc_dmp, run_power, (0.03, 0.1, 0.3)),
        f"CMA-ES, DMP weights ({th_dmp.size})": (dmp, th_dmp, sc_dmp, run_cma, (0.03, 0.1, 0.3)),
    }
    chosen = {}
    for name, (model, th, sc, run, grid) in methods.items():
        best = None
        for ex in grid:            # each method at the exploration that serves it best (median best return)
            t0 = time.perf_counter()
            curves = [run(Evaluator(model, request, terms, obstacles, reference), th, sc, seed, ex)
                      for seed in range(SEEDS)]
            secs = time.perf_counter() - t0
            score = float(np.median([max(c) for c in curves]))
            if best is None or score > best[0]:
                best = (score, ex, curves, secs)
        chosen[name] = best
    rows = []
    target = [0.95 * max(max(chosen[name][2][i]) for name in methods) for i in range(SEEDS)]
    for name, (model, th, *_rest) in methods.items():
        score, ex, curves, secs = chosen[name]
        reach = [to_reach(c, target[i]) for i, c in enumerate(curves)]
        per = secs / (SEEDS * EPISODES)
        half = [to_reach(c, 0.5) for c in curves]
        rows.append(row(f"refine {tag}: {name}", per, f"episodes to 95 % of the best return (median of {SEEDS} seeds)",
                        per, episodes_median=float(np.median(reach)), episodes_each=",".join(map(str, reach)),
                        to_half_median=float(np.median(half)), to_half_each=",".join(map(str, half)),
                        exploration=ex, best_return_median=score,
                        initial_return=Evaluator(model, request, terms, obstacles, reference)(th)))
    return rows


def mujoco_rows() -> list[dict]:
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return []
    from plugins.robots import preset_factory
    from plugins.simulators.mujoco_world import World, options
    panda = preset_factory("panda")("panda", {})
    world = World(panda, [], options({}))
    q0 = panda.default_values()
    t = np.linspace(0, 2.0, 201)
    s = t / t[-1]
    X = q0 + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * np.r_[0.5, -0.3, 0.4, 0.4, 0.3, -0.3, 0.5, 0.0]
    world.rollout(t, X)
    t0 = time.perf_counter()
    n = 5
    for _ in range(n):
        world.rollout(t, X)
    wall = (time.perf_counter() - t0) / n
    out = [row("mujoco: panda 2 s rollout at 1 kHz", wall, "real time (2 s)", 2.0, real_time_factor=2.0 / wall)]
    out.extend(refine_service_rows())
    return out


def mujoco_task(c):
    """The panda reaches past a ball with low effort, rolled out in MuJoCo (the bench's task): a 2 s DMP reach
    whose hand passes 15 cm under a 5 cm ball, asked to keep 20 cm from it, near the demo, with low torques
    (weighed so the summed cost is ~900: its return exp(−cost) is 0.0 in floating point)."""
    from benches.common import PANDA_ARM, PANDA_DEFAULT
    from plugins.robots import preset_factory
    t = np.linspace(0, 2.0, 201)
    s = t / t[-1]
    X = np.array(PANDA_DEFAULT) + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [0.5, -0.3, 0.4, 0.4, 0.3, -0.3, 0.5])
    panda = preset_factory("panda")("panda", {})
    hand = panda.fk(panda.to_q(PANDA_ARM, X), "panda_link7")[0]
    did = c.call("demos/add", {"robot": "panda", "joint_names": PANDA_ARM, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [did], "params": {"n_bases": 10}})["model"]
    return {"model": model["id"], "simulator": "mujoco", "rollouts": 5, "exploration": 0.2, "seed": 0,
            "request": {"dt": 0.01}, "obstacles": [{"name": "ball", "shape": "sphere", "size": [0.05],
                           "pose": {"position": (hand[100] + [0, 0, 0.15]).tolist(), "orientation": [0, 0, 0, 1]}}],
            "rewards": [{"term": "effort", "scale": 20.0, "weight": 30.0},
                        {"term": "clearance", "frame": "panda_link7", "distance": 0.2, "tolerance": 0.02,
                         "weight": 30.0},
                        {"term": "demo", "tolerance": 0.05, "weight": 15.0},
                        {"term": "contact", "weight": 300.0}]}



def refine_service_rows(episodes: int = 100) -> list[dict]:
    """The MuJoCo task through the service (``refine`` over Zenoh, gate and back-off included): the summed cost
    reached in ``episodes`` with the normalised weights and with PoWER's own, and episodes per second rolled
    out in MuJoCo and kinematically."""
    import tempfile

    from benches.common import loopback_endpoint
    from daemon.client import Client
    from daemon.config import Config
    from daemon.server import Daemon
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-refine-"),
                      rerun={"mode": "off"})
    out = []
    with Daemon(cfg) as d, Client([ep], timeout=600) as c:  # noqa: F841 - the daemon serves the client
        task = mujoco_task(c)
        for weighting, simulator in (("normalized", "mujoco"), ("returns", "mujoco"), ("normalized", "kinematic")):
            t0 = time.perf_counter()
            r = c.call("refine", {**task, "episodes": episodes, "weighting": weighting, "simulator": simulator})
            wall = time.perf_counter() - t0
            out.append(row(f"refine in {simulator}: panda past a ball, low effort, weighting {weighting}",
                           wall / episodes, "seconds per episode (plan + gate + rollout)", wall / episodes,
                           episodes=r["episodes"], episodes_per_s=r["episodes"] / wall,
                           initial_cost=r["initial_cost"], best_cost=r["best_cost"],
                           cost_ratio=r["best_cost"] / r["initial_cost"], unsafe=r["unsafe"],
                           backed_off=r["backed_off"],
                           costs=",".join(f"{k}={v:.3g}" for k, v in r["costs"].items())))
    return out


def rows() -> list[dict]:
    out = []
    if DATA.exists():
        out.extend(via_point_rows())
        out.extend(via_point_rows(family=True))
    else:
        print(f"(refine bench: {DATA} is absent; the EPFL via-point task is skipped)")
    out.extend(mujoco_rows())
    return out


if __name__ == "__main__":
    for r in rows():
        print(r)
