"""Declarative rewards for refinement: weighted cost terms, no code over the network.

A reward is a list of terms ``[{term, weight = 1, ...}]``; each term is a cost ≥ 0 of one
rollout, and the return of the rollout is ``R = exp(−Σ weight · cost / temperature)`` ∈ (0, 1]
(PoWER needs returns ≥ 0; an unsafe candidate, never rolled out, gets R = 0).

Built-in terms (distances in [m] for a ``frame``, else in the units of the joints):

* ``via {t, point, frame?, tolerance = 0.01}``: pass ``point`` at time ``t`` [s]:
  ``(|x(t) − point| / tolerance)²``. With ``frame`` (a robot's), x is that frame's position
  (3,); without, x is the joint vector (n,).
* ``goal {point, frame?, tolerance = 0.01}``: the same at the end of the rollout.
* ``clearance {distance, frame?, tolerance = 0.01}``: keep the point (``frame``'s position, or
  the 3 DoFs themselves for an abstract 3-DoF movement) at least ``distance`` from every
  obstacle (the scene and the request's ``obstacles``): ``(max(0, distance − d_min) / tolerance)²``.
* ``demo {demo?, tolerance = 0.01}``: stay close to the demonstration (a demo id) or, without
  one, to the movement refinement started from: mean ``(|x − x_demo| / tolerance)²`` over the
  rollout, in normalised time.
* ``jerk {scale = 1}``: mean squared jerk of the measured joints / scale².
* ``effort {scale = 10}``: mean squared effort [N·m] / scale² (MuJoCo; 0 for kinematic rollouts).
* ``contact {force = 10}``: per contact with an obstacle, 1 + its normal force / ``force`` [N].

A plugin adds a term with ``register_rewards``: ``register(fn, name="mine")`` where
``fn(term: dict, rollout: Rollout) -> float ≥ 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import coal
import numpy as np

from .codec import as_array
from .errors import BadRequest

MAX_TERMS = 32
MAX_COST = 1e300


@dataclass
class Rollout:
    """What a cost term sees. t (N,) [s]; positions / velocities / efforts (N, n) measured, in the order of
    ``joint_names``; ``plan`` the commanded trajectory (dict); ``contacts`` [{t, a, b, depth, force, obstacle}];
    ``frame_positions(frame) -> (N, 3)``; ``obstacles`` the static obstacles (wire form); ``reference``
    (N, n) the movement refinement started from, sampled at t."""

    t: np.ndarray
    joint_names: list
    positions: np.ndarray
    velocities: np.ndarray
    efforts: np.ndarray
    contacts: list
    plan: dict
    obstacles: list = field(default_factory=list)
    reference: np.ndarray | None = None
    robot: object = None
    demos: dict = field(default_factory=dict)
    shapes: list | None = None         # the obstacles as coal shapes, when the caller has them built already
    _fk: dict = field(default_factory=dict)

    def frame_positions(self, frame: str | None, fld: str) -> np.ndarray:
        if frame is None:
            return self.positions
        if self.robot is None:
            raise BadRequest(f"{fld}.frame: the model has no robot; give the point in its degrees of freedom")
        if frame not in self._fk:
            Q = self.robot.to_q(self.joint_names, self.positions)
            self._fk[frame] = self.robot.fk(Q, frame)[0]
        return self._fk[frame]


def _point(term, key, fld, dim):
    return as_array(term.get(key), f"{fld}.{key}", ndim=1, cols=dim)


def _tol(term, fld, default=0.01, key="tolerance"):
    v = term.get(key, default)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or not 1e-9 <= v <= 1e9:
        raise BadRequest(f"{fld}.{key}: expected a positive number from 1e-9 to 1e9")
    return float(v)


def _at(t: np.ndarray, X: np.ndarray, when: float) -> np.ndarray:
    return np.array([np.interp(when, t, X[:, j]) for j in range(X.shape[1])])


def via(term, r: Rollout, fld):
    X = r.frame_positions(term.get("frame"), fld)
    when = term.get("t")
    if not isinstance(when, (int, float)) or isinstance(when, bool) or not math.isfinite(when):
        raise BadRequest(f"{fld}.t: expected the time [s] of the via point")
    p = _point(term, "point", fld, X.shape[1])
    return float(np.sum((_at(r.t, X, float(when)) - p) ** 2)) / _tol(term, fld) ** 2


def goal(term, r: Rollout, fld):
    X = r.frame_positions(term.get("frame"), fld)
    p = _point(term, "point", fld, X.shape[1])
    return float(np.sum((X[-1] - p) ** 2)) / _tol(term, fld) ** 2


def clearance(term, r: Rollout, fld):
    X = r.frame_positions(term.get("frame"), fld)
    if X.shape[1] != 3:
        raise BadRequest(f"{fld}.frame: clearance needs a point in space: a robot frame, or a 3-DoF movement")
    want = _tol(term, fld, None, "distance") if "distance" in term else None
    if want is None:
        raise BadRequest(f"{fld}.distance: required (the clearance to keep, in m)")
    shapes = r.shapes if r.shapes is not None else obstacle_shapes(r.obstacles, r.robot)
    d = min_distance(X, shapes)
    return max(0.0, want - d) ** 2 / _tol(term, fld) ** 2


def obstacle_shapes(obstacles: list, robot=None) -> list:
    """The obstacles (wire form) as (coal geometry, placement) pairs, for ``min_distance``."""
    from .safety import obstacle_geometry
    out = []
    for i, ob in enumerate(obstacles):
        _, geom, M = obstacle_geometry(ob, i, robot)
        out.append((geom, coal.Transform3s(M.rotation, M.translation)))
    return out


def min_distance(X: np.ndarray, shapes: list) -> float:
    """The smallest distance [m] from the points X (N, 3) to the obstacle shapes (negative inside)."""
    best = math.inf
    point, at = coal.Sphere(1e-9), coal.Transform3s()
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    for geom, T2 in shapes:
        for x in X[:: max(1, len(X) // 400)]:       # ≤ 400 samples per obstacle
            res.clear()
            at.setTranslation(x)
            best = min(best, coal.distance(point, at, geom, T2, req, res))
    return best


def demo(term, r: Rollout, fld):
    ref = r.reference
    if term.get("demo") is not None:
        ref = r.demos.get(term["demo"])
        if ref is None:
            raise BadRequest(f"{fld}.demo: unknown demo {term['demo']!r}")
    if ref is None or ref.shape[1] != r.positions.shape[1]:
        raise BadRequest(f"{fld}.demo: the demo's joints do not match the model's")
    u = np.linspace(0, 1, len(r.t))
    uu = np.linspace(0, 1, len(ref))
    R = np.stack([np.interp(u, uu, ref[:, j]) for j in range(ref.shape[1])], axis=1)
    return float(np.mean(np.sum((r.positions - R) ** 2, axis=1))) / _tol(term, fld) ** 2


def jerk(term, r: Rollout, fld):
    if len(r.t) < 4:
        return 0.0
    J = np.gradient(np.gradient(r.velocities, r.t, axis=0), r.t, axis=0)
    return float(np.mean(np.sum(J ** 2, axis=1))) / _tol(term, fld, 1.0, "scale") ** 2


def effort(term, r: Rollout, fld):
    return float(np.mean(np.sum(r.efforts ** 2, axis=1))) / _tol(term, fld, 10.0, "scale") ** 2


def contact(term, r: Rollout, fld):
    f = _tol(term, fld, 10.0, "force")
    return float(sum(1.0 + c["force"] / f for c in r.contacts if c.get("obstacle")))


BUILTIN = {"via": via, "goal": goal, "clearance": clearance, "demo": demo, "jerk": jerk, "effort": effort,
           "contact": contact}


def check_terms(terms, plugins: dict) -> list[dict]:
    """The reward terms, shape-checked (a term's own fields are checked when it is evaluated)."""
    if not isinstance(terms, list) or not terms:
        raise BadRequest("rewards: expected a non-empty list of terms [{term, weight, ...}]")
    if len(terms) > MAX_TERMS:
        raise BadRequest(f"rewards: at most {MAX_TERMS} terms, got {len(terms)}")
    out = []
    for i, term in enumerate(terms):
        fld = f"rewards[{i}]"
        if not isinstance(term, dict):
            raise BadRequest(f"{fld}: expected {{term, weight, ...}}")
        name = term.get("term")
        if name not in BUILTIN and name not in plugins:
            raise BadRequest(f"{fld}.term: {name!r} is not one of {sorted(BUILTIN) + sorted(plugins)}")
        w = term.get("weight", 1.0)
        if not isinstance(w, (int, float)) or isinstance(w, bool) or not math.isfinite(w) or not 0 <= w <= 1e9:
            raise BadRequest(f"{fld}.weight: expected a number from 0 to 1e9")
        out.append({**term, "weight": float(w)})
    return out


def cost(terms: list[dict], rollout: Rollout, plugins: dict) -> tuple[float, dict]:
    """Σ weight · cost and each term's cost (named ``<i>:<term>``)."""
    total, parts = 0.0, {}
    for i, term in enumerate(terms):
        fld = f"rewards[{i}]"
        fn = BUILTIN.get(term["term"])
        if fn is not None:
            c = fn(term, rollout, fld)
        else:
            try:
                c = float(plugins[term["term"]](term, rollout))
            except BadRequest:
                raise
            except Exception as e:  # noqa: BLE001 - a plugin's reward failed: name it
                raise BadRequest(f"{fld}: reward term {term['term']!r} failed: {type(e).__name__}: {e}") from None
            if not math.isfinite(c) or c < 0:
                raise BadRequest(f"{fld}: reward term {term['term']!r} returned {c!r}; a cost must be ≥ 0")
        c = min(float(c), MAX_COST) if c == c else MAX_COST       # an overflow is a very bad rollout, not a NaN
        parts[f"{i}:{term['term']}"] = c
        total = min(total + float(term.get("weight", 1.0)) * c, MAX_COST)
    return total, parts
