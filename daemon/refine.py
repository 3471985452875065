"""Refinement: a learned primitive improved from how it does, by PoWER (Kober & Peters 2009).

A model that can be refined offers ``parameters(options) -> (θ₀, scale)`` and
``with_parameters(θ) -> Model``: the ``dmp`` its forcing-term weights, the
``motion_library`` the first ``d`` eigenforce weights of a movement (seed 000's claim:
exploring there "accelerates the discovery of new motions"). Each iteration PoWER draws
``rollouts`` candidates ``θ + ε``, ``ε ~ N(0, diag(σ²))`` with ``σ = exploration · scale``,
and moves to the weighted mean of the best ``n_best`` episodes so far:

    θ ← θ + Σᵢ (θᵢ − θ) wᵢ / Σᵢ wᵢ          (importance sampling over the best episodes)

``weighting: returns`` is PoWER's own, wᵢ = Rᵢ. The default, ``normalized``, weighs by the returns'
logarithms rescaled over the episodes weighted (PI²'s normalisation, Theodorou et al. 2010):
wᵢ = exp(−h (cᵢ − c_min) / (c_max − c_min)), cᵢ = −log Rᵢ, h = 10. Its update does not depend on the
cost's scale: with ``exp(−cost)`` returns of 1e-14 (an effort term in newton-metres) the plain
weights are 1e-14 apart from each other and the update follows noise.

Every candidate is planned, checked at the door and passed through the safety gate
first; an unsafe one gets R = 0 and is never rolled out. A safe one is rolled out in a
simulator (``kinematic``: the commanded path; ``mujoco``: physics, contacts, effort) or,
in ask/tell mode, wherever the client likes. Its return is ``exp(−cost / temperature)``
with the declarative cost of ``daemon/rewards.py``. The result is a new model (its parent
named) planning the best episode's parameters, and the learning curve.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from .errors import BadRequest
from .learning import PlanRequest
from .rewards import Rollout, check_terms, cost, obstacle_shapes

MAX_EPISODES = 5000
MAX_ROLLOUTS = 64
MAX_SESSIONS = 16
BACKOFF = (0.5, 0.25, 0.1)    # a refused candidate is tried again this far along its exploration step
SESSION_IDLE_S = 600.0          # an ask/tell session nobody told or stopped for this long is closed
MAX_CANDIDATE_VALUES = 2_000_000  # plan values (points × joints × rollouts) one reply of candidates may hold


ELITENESS = 10.0                # h of the normalised weights: the worst of the n_best gets e^-10 of the best's


def normalized_weights(log_returns: np.ndarray) -> np.ndarray:
    """exp(−h (c − c_min) / (c_max − c_min)) with c = −log R over the episodes given (−inf: R = 0 → 0)."""
    s = np.asarray(log_returns, dtype=float)
    w = np.zeros(s.shape)
    ok = np.isfinite(s)
    if not ok.any():
        return w
    hi, lo = s[ok].max(), s[ok].min()
    w[ok] = np.exp(-ELITENESS * (hi - s[ok]) / (hi - lo)) if hi > lo else 1.0
    return w


def power_update(theta: np.ndarray, samples: np.ndarray, returns: np.ndarray, n_best: int,
                 log_returns: np.ndarray | None = None) -> np.ndarray:
    """PoWER's update: θ + Σ (θᵢ − θ) wᵢ / Σ wᵢ over the ``n_best`` episodes of highest return; wᵢ = Rᵢ, or
    with ``log_returns`` (log Rᵢ, which do not underflow) the normalised weights of those."""
    returns = np.asarray(returns, dtype=float)
    if log_returns is None:
        order = np.argsort(-returns, kind="stable")[:n_best]
        R = returns[order]
    else:
        log_returns = np.asarray(log_returns, dtype=float)
        order = np.argsort(-log_returns, kind="stable")[:n_best]
        R = normalized_weights(log_returns[order])
    if not R.sum() > 0:
        return np.array(theta, dtype=float, copy=True)
    return theta + (R[:, None] * (np.asarray(samples)[order] - theta)).sum(axis=0) / R.sum()


class Power:
    """PoWER as ask/tell: ``ask()`` → candidates (rollouts, P); ``tell(returns)``."""

    def __init__(self, theta0, scale, exploration: float = 0.1, rollouts: int = 5, n_best: int = 10,
                 decay: float = 1.0, seed: int = 0, weighting: str = "normalized"):
        if weighting not in ("normalized", "returns"):
            raise BadRequest(f"weighting: expected 'normalized' or 'returns', got {weighting!r}")
        self.weighting = weighting
        self.theta = np.array(theta0, dtype=float)
        self.sigma = exploration * np.asarray(scale, dtype=float)
        self.rollouts, self.n_best, self.decay = rollouts, n_best, decay
        self.rng = np.random.default_rng(seed)
        self.samples: list[np.ndarray] = []
        self.returns: list[float] = []
        self.log_returns: list[float] = []   # log R, from the cost itself where the daemon rolled out (no underflow)
        self.pending: np.ndarray | None = None

    def ask(self) -> np.ndarray:
        if self.pending is None:
            eps = self.rng.standard_normal((self.rollouts, self.theta.size)) * self.sigma
            self.pending = self.theta + eps
        return self.pending

    def tell(self, returns, log_returns=None) -> None:
        """The candidates' returns (≥ 0); ``log_returns`` their logarithms where known exactly (−cost/T)."""
        if self.pending is None:
            raise BadRequest("returns: no candidates are waiting for returns (ask first)")
        R = np.asarray(returns, dtype=float)
        if R.shape != (len(self.pending),):
            raise BadRequest(f"returns: expected {len(self.pending)} returns, one per candidate, got {R.shape}")
        if not np.all(np.isfinite(R)) or (R < 0).any():
            raise BadRequest("returns: expected finite returns ≥ 0 (PoWER weights episodes by their return)")
        if log_returns is None:
            with np.errstate(divide="ignore"):
                log_returns = np.log(R)
        self.samples.extend(self.pending)
        self.returns.extend(R.tolist())
        self.log_returns.extend(np.asarray(log_returns, dtype=float).tolist())
        self.pending = None
        self.theta = power_update(self.theta, np.array(self.samples), np.array(self.returns), self.n_best,
                                  np.array(self.log_returns) if self.weighting == "normalized" else None)
        self.sigma = self.sigma * self.decay

    def best(self) -> tuple[np.ndarray, float]:
        if not self.returns:
            return self.theta, math.nan
        i = int(np.argmax(self.log_returns))       # ties of underflowed returns told apart
        return self.samples[i], self.returns[i]


def _num(msg, key, default, lo, hi, integer=False):
    v = msg.get(key, default)
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if not ok or isinstance(v, bool) or not math.isfinite(v) or not lo <= v <= hi:
        kind = "an integer" if integer else "a number"
        raise BadRequest(f"{key}: expected {kind} from {lo} to {hi}, got {v!r}")
    return v


class Session:
    """One refinement: the model, the plan request every candidate uses, the reward, where it is rolled out."""

    def __init__(self, services, msg: dict):
        self.id = None
        self.lock = threading.Lock()
        self.d = services.d
        self.services = services
        summary, data = services.store.get_model(msg["model"]) if msg.get("model") else (None, None)
        if summary is None:
            _, summary = services.model(None)
            summary, data = services.store.get_model(summary["id"])
        self.parent = summary
        learner = services.learner(summary["learner"])
        self.model = learner.load(data)                     # a private copy: parameters() may keep state
        if not hasattr(self.model, "parameters") or not hasattr(self.model, "with_parameters"):
            raise BadRequest(f"model: {summary['learner']} models cannot be refined (dmp and motion_library can)")
        self.robot_name = self.model.robot
        self.robot = self.d.robots.get(self.robot_name) if self.robot_name else None
        # a joint model is refined on its joints; a pose model on the robot's joints through IK (its frame's
        # chain), or without a robot on its positions (x, y, z)
        if self.model.space == "joint":
            self.names = list(self.model.joint_names)
        elif self.robot is not None:
            self.names = list(self.d.robots.ik(self.robot_name, self.model.frame).joint_names)
        else:
            self.names = ["x", "y", "z"]
        request = msg.get("request") or {}
        if not isinstance(request, dict):
            raise BadRequest("request: expected a plan request {start?, goal?, duration?, dt?}")
        for key in ("model", "check", "coupling", "observed", "weights", "name", "label", "robot", "via_points",
                    "fields"):
            if key in request:
                raise BadRequest(f"request.{key}: not allowed here (refinement plans every candidate itself; "
                                 "a motion library's label goes at the top level)")
        self.request = dict(request)
        req_obstacles = self.request.pop("obstacles", None)
        if req_obstacles is not None and not isinstance(req_obstacles, list):
            raise BadRequest("request.obstacles: expected a list of obstacles")
        # a plan request's obstacles are part of what every candidate is checked against, as at the top level
        self.obstacles = list(msg.get("obstacles") or []) + list(req_obstacles or [])
        self.plugin_rewards = {n: self.d.host.get("rewards", n) for n in self.d.host.names("rewards")}
        self.terms = check_terms(msg.get("rewards"), self.plugin_rewards)
        self.temperature = float(_num(msg, "temperature", 1.0, 1e-9, 1e9))
        options = {"d": msg.get("d"), "label": msg.get("label"),
                   "demo": services.demo(msg["demo"]) if msg.get("demo") is not None else None}
        with services.blame(summary["learner"], "parameters"):
            theta0, scale = self.model.parameters(options)
        self.theta0 = theta0
        self.power = Power(theta0, scale, exploration=float(_num(msg, "exploration", 0.1, 0.0, 100.0)),
                           rollouts=int(_num(msg, "rollouts", 5, 1, MAX_ROLLOUTS, True)),
                           n_best=int(_num(msg, "n_best", 10, 1, 10_000, True)),
                           decay=float(_num(msg, "decay", 1.0, 0.5, 1.0)),
                           seed=int(_num(msg, "seed", 0, 0, 2**32 - 1, True)),
                           weighting=msg.get("weighting", "normalized"))
        self.simulator = msg.get("simulator", "kinematic")
        self.sim = self._simulator(self.simulator)
        self.demos = {}
        for term in self.terms:
            if term["term"] == "demo" and term.get("demo") is not None:
                demo = services.demo(term["demo"])
                cols = [demo.joint_names.index(n) for n in self.names if n in demo.joint_names]
                if len(cols) != len(self.names):
                    raise BadRequest(f"rewards: demo {term['demo']} has joints {demo.joint_names}, not {self.names}")
                self.demos[term["demo"]] = demo.positions[:, cols]
        self._shapes = None
        self.first = self.candidate(theta0)          # the movement refinement starts from
        if self.first["plan"] is None:
            raise BadRequest(f"model: the movement to refine does not plan: {self.first['why']}")
        self.reference = self.first["plan"]["positions"]
        values = int(np.size(self.reference)) * self.power.rollouts
        if values > MAX_CANDIDATE_VALUES:
            raise BadRequest(f"rollouts: {self.power.rollouts} candidates of {len(self.reference)} points × "
                             f"{self.reference.shape[1]} joints are {values} values per reply; at most "
                             f"{MAX_CANDIDATE_VALUES} (fewer rollouts, a larger request.dt or a shorter duration)")
        self.candidates: list[dict] = []
        self.unsafe = 0
        self.backed_off = 0                  # candidates the gate refused that ran with a shorter exploration step
        self.created = self.used = time.monotonic()

    def _simulator(self, kind):
        if kind == "kinematic" or self.robot is None:
            if kind not in ("kinematic", None):
                raise BadRequest(f"simulator: {kind!r} needs a robot; this model has none (use kinematic)")
            return None
        running = self.d.simulators.get(self.robot_name)
        if running is not None and getattr(running, "name", None) == kind and hasattr(running, "rollout"):
            return running
        return self.services.rollout_simulator(kind, self.robot_name)

    # ---- one candidate ----
    def candidate(self, theta: np.ndarray) -> dict:
        """Plan θ, check it at the door and at the gate. {theta, plan | None, safe, why, check}."""
        with self.services.blame(self.parent["learner"], "with_parameters"):
            model = self.model.with_parameters(theta)
        req = PlanRequest.from_wire({**self.request, "check": False})
        try:
            with self.services.blame(self.parent["learner"], "plan"):
                result = model.plan(req)
            if not all(np.all(np.isfinite(getattr(result, f, np.nan)))
                       for f in ("t", "positions", "velocities", "accelerations")):
                # exploration, not the learner: weights far enough out overflow the integration
                return {"theta": theta, "plan": None, "safe": False, "check": None,
                        "why": "the candidate's plan is not finite (exploration too wide?)"}
            self.services.check_result(result, model, self.parent["learner"])
        except BadRequest as e:
            return {"theta": theta, "plan": None, "safe": False, "why": e.message, "check": None}
        plan = {"joint_names": self.names, "t": result.t, "positions": result.positions,
                "velocities": result.velocities, "accelerations": result.accelerations}
        if "poses" in result.extra and self.robot is not None:       # the pose path to joints, by IK
            unreachable = self.services._pose_plan(model, plan, result, self.request)
            if unreachable:
                return {"theta": theta, "plan": None, "safe": False, "check": None,
                        "why": f"IK cannot reach {len(unreachable)} pose(s) of the path (first: index {unreachable[0]})"}
        report = None
        if self.robot is not None:
            report = self.d.check_trajectory(self.robot_name, self.names, plan["t"], plan["positions"],
                                             plan["velocities"], plan["accelerations"], self.obstacles)
        safe = report is None or bool(report["ok"])
        why = None if safe else f"unsafe: {report['first_failure']}"
        return {"theta": theta, "plan": plan, "safe": safe, "why": why, "check": report, "model": model}

    def _job(self, cand: dict) -> dict:
        """A candidate as a simulator rollout of all the robot's joints (the others held at their defaults)."""
        plan = cand["plan"]
        t, X, V = plan["t"], plan["positions"], plan["velocities"]
        all_names = self.robot.joint_names
        full = np.tile(self.robot.default_values(), (len(t), 1))
        fullV = np.zeros_like(full)
        cols = [all_names.index(n) for n in self.names]
        full[:, cols], fullV[:, cols] = X, V
        return {"t": t, "X": full, "V": fullV}

    def rollout(self, cand: dict, out: dict | None = None) -> Rollout:
        """The candidate's rollout (``out``: the simulator's, when it already ran, e.g. in a batch)."""
        plan = cand["plan"]
        t, X, V = plan["t"], plan["positions"], plan["velocities"]
        obstacles, shapes = self._obstacles()
        if self.sim is None:
            return Rollout(t=t, joint_names=self.names, positions=X, velocities=V, efforts=np.zeros_like(X),
                           contacts=[], plan=plan, obstacles=obstacles, reference=self.reference, robot=self.robot,
                           demos=self.demos, shapes=shapes)
        all_names = self.robot.joint_names
        if out is None:
            job = self._job(cand)
            out = self.sim.rollout(all_names, job["t"], job["X"], job["V"], obstacles=self.obstacles or None)
        cols = [all_names.index(n) for n in self.names]
        P = np.asarray(out["positions"])[:, cols]
        Vm = np.asarray(out["velocities"])[:, cols]
        return Rollout(t=np.asarray(out["t"]), joint_names=self.names, positions=P, velocities=Vm,
                       efforts=np.asarray(out["efforts"]), contacts=out["contacts"], plan=plan, obstacles=obstacles,
                       reference=self.reference, robot=self.robot, demos=self.demos, shapes=shapes)

    def _obstacles(self) -> tuple[list, list | None]:
        """The static obstacles (config + scene) and the request's, and — built once per scene version, only
        when a clearance term needs them — their coal shapes."""
        version, static = self.d.static_obstacles(self.robot_name) if self.robot is not None else (0, [])
        obstacles = static + self.obstacles
        if not any(t["term"] == "clearance" for t in self.terms):
            return obstacles, None
        if self._shapes is None or self._shapes[0] != version:
            self._shapes = (version, obstacle_shapes(obstacles, self.robot))
        return obstacles, self._shapes[1]

    def evaluate(self, cand: dict, out: dict | None = None) -> tuple[float, dict, float]:
        """(return, each term's cost, log return = −cost / temperature) of a safe candidate (its rollout's cost),
        or (0, why, −inf) for an unsafe one (never rolled out)."""
        if not cand["safe"]:
            return 0.0, {"unsafe": cand["why"]}, -math.inf
        c, parts = cost(self.terms, self.rollout(cand, out), self.plugin_rewards)
        return math.exp(-c / self.temperature), parts, -c / self.temperature

    def run(self, cands: list[dict]) -> None:
        """Evaluate the candidates here and learn from them (the built-in loop). A simulator that rolls out a
        batch side by side (MuJoCo's worker processes) gets the safe ones at once."""
        outs: dict = {}
        safe = [i for i, c in enumerate(cands) if c["safe"]]
        if self.sim is not None and hasattr(self.sim, "rollout_many") and len(safe) > 1:
            batch = self.sim.rollout_many(self.robot.joint_names, [self._job(cands[i]) for i in safe],
                                          obstacles=self.obstacles or None)
            outs = dict(zip(safe, batch))
        evals = [self.evaluate(c, outs.get(i)) for i, c in enumerate(cands)]
        self.tell([e[0] for e in evals], [e[2] for e in evals])

    # ---- ask / tell ----
    def ask(self) -> list[dict]:
        if not self.candidates:
            thetas = self.power.ask()
            self.candidates = [self._within_limits(thetas, i) for i in range(len(thetas))]
        elif self.candidates[0].get("compact"):       # asked again before a tell: the same θ, planned again
            self.candidates = [self.candidate(c["theta"]) for c in self.candidates]
        return self.candidates

    def compact(self) -> None:
        """Between requests an ask/tell session keeps of its candidates only what tell needs — θ, safe, why —
        not their plans and models (16 sessions at the largest candidate reply took RSS 284 → 1,060 MB: each
        held three 2 M-value arrays and a model per candidate). :meth:`ask` plans them again if asked twice."""
        self.candidates = [{"theta": c["theta"], "safe": c["safe"], "why": c["why"], "compact": True}
                           for c in self.candidates]
        self.first.pop("model", None)

    def held_bytes(self) -> int:
        """The numpy bytes this session holds (its candidates, the reference, PoWER's state)."""
        arrays = [self.reference, self.theta0, self.power.theta]
        for c in self.candidates:
            arrays.append(c["theta"])
            for v in (c.get("plan") or {}).values():
                if isinstance(v, np.ndarray):
                    arrays.append(v)
        return int(sum(a.nbytes for a in arrays if isinstance(a, np.ndarray)))

    def _within_limits(self, thetas: np.ndarray, i: int) -> dict:
        """Candidate i, or — when the gate refuses it — the same exploration direction at BACKOFF of its size
        (exploration shaped by what the robot can do: a step too fast for its limits or into an obstacle is
        tried shorter, not thrown away). The θ actually planned is what PoWER is told about."""
        cand = self.candidate(thetas[i])
        mean = self.power.theta
        for shrink in BACKOFF:
            if cand["safe"]:
                break
            theta = mean + shrink * (thetas[i] - mean)
            shorter = self.candidate(theta)
            if shorter["safe"]:
                thetas[i] = theta
                self.backed_off += 1
                cand = shorter
        return cand

    def tell(self, returns, log_returns=None) -> None:
        R = np.asarray(returns, dtype=float)
        if R.shape == (len(self.candidates),):          # an unsafe candidate's return is 0 whatever is told
            R = np.where([c["safe"] for c in self.candidates], R, 0.0)
        self.power.tell(R, log_returns)
        self.unsafe += sum(not c["safe"] for c in self.candidates)
        self.candidates = []

    @property
    def episodes(self) -> int:
        return len(self.power.returns)
