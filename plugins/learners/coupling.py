"""Obstacle avoidance coupling term for DMPs (Hoffmann et al. 2009; Pastor et al. 2009).

For a point x moving with velocity ẋ near an obstacle centre o, the steering acceleration is

    a = γ R ẋ φ exp(−β φ) · exp(−max(d − r, 0)/reach)

where φ is the angle between ẋ and (o − x), and R rotates by +90° about (o − x) × ẋ, so
the path turns away from the obstacle. The last factor is Pastor's distance falloff: it
keeps the term local. Here d is the distance to the centre and r the obstacle's radius
(for a box, half its diagonal).

The term depends on the state, so a coupled plan is integrated step by step: a
semi-implicit Euler at ``substep`` seconds. This is slower than the closed-form rollout
used without obstacles. For a joint-space DMP, x is a robot frame's position
(pinocchio FK) and the task-space acceleration maps back through the damped
pseudo-inverse of the frame's position Jacobian.
"""

from __future__ import annotations

import math
import time

import numpy as np

from daemon.codec import as_array
from daemon.errors import BadRequest
from daemon.handoff import checkpoint
from daemon.safety import obstacle_geometry

MIN_SUBSTEP = 1e-4          # [s]
MAX_STEPS = 50_000          # sub-steps of one coupled plan (a few seconds of work at most)
DEADLINE_S = 10.0           # and a deadline, should a loaded machine make them slow
DEFAULTS = {"gamma": 1000.0, "beta": 20.0 / math.pi, "reach": 0.1, "substep": 0.002, "frame": None}


def parse(spec, obstacles: list) -> tuple[dict, np.ndarray, np.ndarray]:
    """``coupling`` request field + obstacles → (params, centres (k, 3), radii (k,))."""
    if spec is True:
        spec = {}
    if not isinstance(spec, dict):
        raise BadRequest("coupling: expected true or {gamma?, beta?, reach?, substep?, frame?}")
    unknown = sorted(set(spec) - set(DEFAULTS))
    if unknown:
        raise BadRequest(f"coupling: unknown field(s) {unknown}; known: {sorted(DEFAULTS)}")
    p = {**DEFAULTS, **spec}
    for k in ("gamma", "beta", "reach", "substep"):
        if not isinstance(p[k], (int, float)) or isinstance(p[k], bool) or not math.isfinite(p[k]) or not p[k] > 0:
            raise BadRequest(f"coupling.{k}: expected a positive number")
    if p["substep"] < MIN_SUBSTEP:
        raise BadRequest(f"coupling.substep: {p['substep']:g} s is below {MIN_SUBSTEP:g} s (each sub-step is a "
                         "Python step: the work of one plan is bounded)")
    centres, radii = [], []
    for i, ob in enumerate(obstacles):
        _, _, M = obstacle_geometry(ob, i)             # shape, size and pose checked, naming the field
        shape = ob.get("shape")
        size = [float(x) for x in (ob["size"] if ob.get("size") is not None else [])]
        if shape == "mesh":
            V = np.asarray(as_array(ob["vertices"], f"obstacles[{i}].vertices", ndim=2, cols=3))
            c = 0.5 * (V.min(axis=0) + V.max(axis=0))
            centres.append(np.asarray(M.translation) + np.asarray(M.rotation) @ c)
            radii.append(float(np.linalg.norm(V - c, axis=1).max()))
            continue
        if shape == "halfspace":
            continue
        pos = (ob.get("pose") or {}).get("position", [0, 0, 0])
        centres.append(as_array(pos, f"obstacles[{i}].pose.position", ndim=1, cols=3))
        radii.append(size[0] if shape in ("sphere", "cylinder") else 0.5 * float(np.linalg.norm(size)))
    if not centres:
        raise BadRequest("coupling: no obstacle to avoid (give sphere, box or cylinder obstacles)")
    return p, np.array(centres), np.array(radii)


def steering(x: np.ndarray, xd: np.ndarray, centres: np.ndarray, radii: np.ndarray, p: dict) -> np.ndarray:
    """The coupling acceleration (3,) at position x, velocity xd, summed over obstacles."""
    speed = float(np.linalg.norm(xd))
    if speed < 1e-9:
        return np.zeros(3)
    rel = centres - x                                             # (k, 3)
    dist = np.linalg.norm(rel, axis=1)
    axis = np.cross(rel, xd)
    an = np.linalg.norm(axis, axis=1)
    cosang = np.clip((rel @ xd) / np.maximum(dist * speed, 1e-300), -1.0, 1.0)
    phi = np.arccos(cosang)
    # R(90° about axis) ẋ = axiŝ × ẋ (ẋ ⟂ axis)
    turn = np.cross(axis / np.maximum(an, 1e-300)[:, None], xd)
    gain = p["gamma"] * phi * np.exp(-p["beta"] * phi) * np.exp(-np.maximum(dist - radii, 0.0) / p["reach"])
    gain = np.where(an > 1e-12, gain, 0.0)
    return (gain[:, None] * turn).sum(axis=0)


def integrate(drive_fn, y0, v0, goal, K: float, tau: float, t0: float, dt: float, t_end: float,
              task, centres, radii, p: dict):
    """Step τ²ÿ = G(s) − K(y − g) − Dτẏ + τ² J⁺ a(x, ẋ) from (y0, v0) at t0; outputs on the dt grid.

    drive_fn(t_array) -> G (len, n); task(y, ẏ) -> (x, ẋ, J) with J (3, n) (identity for positions).
    """
    n_out = int(round((t_end - t0) / dt))
    sub = max(1, int(math.ceil(dt / p["substep"])))
    if n_out * sub > MAX_STEPS:
        raise BadRequest(f"coupling: {n_out * sub} integration steps (duration / substep) exceed {MAX_STEPS}; "
                         "use a larger substep or a shorter plan")
    h = dt / sub
    t_all = t0 + np.arange(n_out * sub + 1) * h
    G = drive_fn(t_all)
    D = 2.0 * math.sqrt(K)
    y, v = np.array(y0, float), np.array(v0, float)
    Y = np.empty((n_out + 1, len(y)))
    V = np.empty_like(Y)
    A = np.empty_like(Y)
    damping = 1e-4
    deadline = time.monotonic() + DEADLINE_S
    for k in range(n_out * sub + 1):
        checkpoint()                  # np.linalg.solve releases the GIL: daemon/handoff.py
        if k % 1000 == 999 and time.monotonic() > deadline:
            raise BadRequest(f"coupling: the coupled plan took longer than {DEADLINE_S:g} s ({k} of {n_out * sub} "
                             "steps); use a larger substep or a shorter plan")
        x, xd, J = task(y, v)
        a_task = steering(x, xd, centres, radii, p)
        if J is None:
            a_c = np.zeros_like(y)
            a_c[:3] = a_task
        else:
            a_c = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(3), a_task)
        acc = (G[k] - K * (y - goal) - D * tau * v) / (tau * tau) + a_c
        if k % sub == 0:
            i = k // sub
            Y[i], V[i], A[i] = y, v, acc
        v = v + h * acc
        y = y + h * v
    return t0 + np.arange(n_out + 1) * dt, Y, V, A
