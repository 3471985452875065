"""Refinement (``python -m benches --only refine``): does exploring in the first eigenforces find new
motions faster (seed 000's claim)? PoWER on a motion library's first d eigenforce weights vs PoWER on the
raw DMP weights vs CMA-ES (``cma``) on the raw DMP weights; same task, same seeds, one run.

Task (the EPFL kinesthetic via-point demonstrations, 3-D end-effector paths of a KUKA LWR, as an
abstract 3-DoF movement rolled out kinematically): the library is built from all 21 demos of
``3D_viapoint_1``; the movement to refine is demo 0, imitated by a DMP and, in the library, by its own
first d eigenforce weights. The refined movement must pass a new via point 5 cm off demo 0 at mid
time and keep 3 cm clearance from a sphere next to its path, staying near the demo. Reported: the
episodes each method needs to reach 95 % of the best return found in that seed (by any method),
median over 10 seeds. Also: a panda reach past an obstacle with low effort, rolled out in MuJoCo,
and MuJoCo's real-time factor for the panda at a 1 kHz control rate.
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
    import cma
    es = cma.CMAEvolutionStrategy(np.zeros_like(theta0), exploration,
                                  {"seed": seed + 1, "verbose": -9, "CMA_stds": scale, "maxfevals": EPISODES})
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


def via_point_rows(family: bool = False) -> list[dict]:
    from plugins.learners.dmp import DmpLearner
    from plugins.learners.motion_library import MotionLibraryLearner
    demos = load_demos()
    demo = demos[0]
    if family:
        terms, obstacles, offset = family_task(demo, demos)
        tag = f"family via ({100 * offset:.0f} cm)"
    else:
        terms, obstacles = task(demo)
        tag = "new via 5 cm + clearance"
    dmp, _ = DmpLearner().fit([demo], {})
    lib, _ = MotionLibraryLearner().fit(demos, {"d": D})
    request = {"start": demo.positions[0].tolist(), "goal": demo.positions[-1].tolist(), "duration": demo.duration,
               "dt": 0.02}
    reference = dmp.plan(PlanRequest.from_wire(dict(request))).positions
    th_dmp, sc_dmp = dmp.parameters({})
    th_lib, sc_lib = lib.parameters({"d": D, "demo": demo})
    methods = {      # name: (model, θ₀, scale, algorithm, the explorations tried)
        f"PoWER, first {D} eigenforces": (lib, th_lib, sc_lib, run_power, (0.1, 0.3, 1.0)),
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
        rows.append(row(f"refine {tag}: {name}", per, f"episodes to 95 % of the best return (median of {SEEDS} seeds)",
                        per, episodes_median=float(np.median(reach)), episodes_each=",".join(map(str, reach)),
                        exploration=ex, best_return_median=score,
                        initial_return=Evaluator(model, request, terms, obstacles, reference)(th)))
    return rows


def mujoco_rows() -> list[dict]:
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return []
    from plugins.robots import preset_factory
    from plugins.simulators.mujoco_sim import World, options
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
    out.append(mujoco_refine_row(panda, world, t, X))
    return out


def mujoco_refine_row(panda, world, t, X) -> dict:
    """The panda reaches past a ball with low effort, rolled out in MuJoCo: PoWER on the DMP's weights."""
    from daemon.safety import Gate
    from plugins.learners.dmp import DmpLearner
    names = panda.joint_names[:7]
    demo = Demo(t=t, positions=X[:, :7], joint_names=names, robot="panda")
    dmp, _ = DmpLearner().fit([demo], {"n_bases": 10})
    P = panda.fk(panda.to_q(names, X[:, :7]), "panda_link7")[0]
    ball = {"name": "ball", "shape": "sphere", "size": [0.05],
            "pose": {"position": (P[100] + [0.0, 0.0, 0.15]).tolist(), "orientation": [0, 0, 0, 1]}}
    from plugins.simulators.mujoco_sim import World, options
    world = World(panda, [ball], options({}))
    gate = Gate(panda, margin=0.01)
    terms = [{"term": "effort", "scale": 20.0}, {"term": "clearance", "frame": "panda_link7", "distance": 0.2,
                                                  "tolerance": 0.02},
             {"term": "demo", "tolerance": 0.05, "weight": 0.5}]
    request = {"dt": 0.01}
    ref = dmp.plan(PlanRequest.from_wire(dict(request))).positions
    full_default = panda.default_values()
    unsafe = [0]

    def ev(theta):
        res = dmp.with_parameters(theta).plan(PlanRequest.from_wire(dict(request)))
        if not gate.check(names, res.t, res.positions, res.velocities, res.accelerations, obstacles=[ball])["ok"]:
            unsafe[0] += 1
            return 0.0
        full = np.tile(full_default, (len(res.t), 1))
        full[:, :7] = res.positions
        V = np.zeros_like(full)
        V[:, :7] = res.velocities
        out = world.rollout(res.t, full, V)
        r = Rollout(t=out["t"], joint_names=names, positions=out["positions"][:, :7],
                    velocities=out["velocities"][:, :7], efforts=out["efforts"], contacts=out["contacts"], plan={},
                    obstacles=[ball], reference=ref, robot=panda)
        return math.exp(-cost(terms, r, {})[0])
    th, sc = dmp.parameters({})
    initial = ev(th)
    t0 = time.perf_counter()
    p = Power(th, sc, exploration=0.05, rollouts=5, n_best=10, seed=0)
    while len(p.returns) < 50:
        p.tell([ev(c) for c in p.ask()])
    per = (time.perf_counter() - t0) / 50
    return row("refine in mujoco: panda past a ball, low effort", per, "seconds per episode (gate + 2 s rollout)", per,
               initial_return=initial, best_return=max(p.returns), episodes=50, unsafe=unsafe[0])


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
