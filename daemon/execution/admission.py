"""Admission: the checks before motion. A plan (stored or inline) validated, the robot's measured start state
(fresh, unconflicted, at rest, near the first point or with an approach segment), and the whole trajectory —
exactly what will be sent — through the gate from the measured velocity."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..codec import as_array
from ..errors import BadRequest, Unsafe
from .options import MAX_DURATION, MAX_POINTS


@dataclass
class Motion:
    """What an admitted execution streams: every joint of the robot, plan times from 0."""
    names: list          # the robot's joint names
    t: np.ndarray        # (T,) [s]
    X: np.ndarray        # (T, n) positions
    V: np.ndarray | None
    A: np.ndarray | None
    q: np.ndarray        # the measured start state
    qd: np.ndarray       # its velocity
    start: dict          # how the start was judged (age, distance, approach points, speed)
    n_approach: int      # points of the approach segment in front of the plan


def plan_of(d, msg: dict):
    """The plan an execute names (a stored plan id, refused when its own check failed) or sends inline, and its
    obstacles."""
    plan = msg["plan"]
    if isinstance(plan, str):
        plan_id = plan
        plan = d.store.get_plan(plan_id)
        check = plan.get("check")
        if check is not None and not check.get("ok"):
            ff = check.get("first_failure") or {}
            raise Unsafe(f"plan: {plan_id} failed the safety gate when it was planned ({ff.get('kind')} at index "
                         f"{ff.get('index')}); a plan that failed its check never runs — plan again", report=check)
        return plan, list(plan.get("obstacles") or [])
    if not isinstance(plan, dict):
        raise BadRequest("plan: expected a plan id or an inline plan {joint_names, t, positions}")
    return plan, []


def arrays_of(robot, plan: dict):
    """The plan's joint names, times, positions and (optional) velocities and accelerations, validated."""
    names = plan.get("joint_names")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise BadRequest("plan.joint_names: expected a list of joint names")
    if len(set(names)) != len(names):
        raise BadRequest("plan.joint_names: a joint is named twice")
    robot.columns(names, "plan.joint_names")
    t = as_array(plan.get("t"), "plan.t", ndim=1)
    if t.shape[0] < 1 or (np.diff(t) <= 0).any():
        raise BadRequest("plan.t: expected strictly increasing times")
    if t[-1] - t[0] > MAX_DURATION:
        raise BadRequest(f"plan.t: the plan lasts {t[-1] - t[0]:.4g} s; an execution lasts at most "
                         f"{MAX_DURATION:.0f} s")
    if len(t) > MAX_POINTS:
        raise BadRequest(f"plan.t: {len(t)} points; an execution streams at most {MAX_POINTS}")
    X = as_array(plan.get("positions"), "plan.positions", ndim=2, rows=len(t), cols=len(names))
    V = as_array(plan["velocities"], "plan.velocities", ndim=2, rows=len(t), cols=len(names)) \
        if plan.get("velocities") is not None else None
    A = as_array(plan["accelerations"], "plan.accelerations", ndim=2, rows=len(t), cols=len(names)) \
        if plan.get("accelerations") is not None else None
    robot.in_range(names, X[0], "plan.positions[0]")
    return names, t, X, V, A


def measured_start(x, target: str, robot, names: list[str]):
    """The robot's measured state (q, qd, age) to start from: refused when there is none, it is stale, two
    sources conflict, a joint the plan does not name is unknown, or the robot is still moving."""
    opts = x.opts
    driver = getattr(x.d, "drivers", {}).get(target)
    if driver is not None:
        why = driver.unavailable()
        if why is not None:
            raise Unsafe(f"target: {why}", reason="no_controller")
    sim = x.d.simulators.get(target)
    if sim is not None and getattr(sim, "failed", None):
        raise Unsafe(f"target: the {getattr(sim, 'name', 'simulator')} simulator of {target!r} failed and stopped "
                     f"({sim.failed}); restart the daemon", reason="simulator_failed")
    full = robot.joint_names
    q, qd, age = x.states.measured(target, full)
    key = x.d.keys.joint_states(target)
    dropped = getattr(sim, "malformed", 0) if sim is not None else 0
    garbage = (f"; its {getattr(sim, 'name', 'simulator')} simulator gave {dropped} malformed joint states "
               "(dropped; see the daemon log)") if dropped else ""
    if q is None:
        raise Unsafe(f"target: no joint states from robot {target!r} on {key}"
                     + (garbage or "; is its simulator or bridge running?"), reason="no_state")
    if age > opts["max_state_age"]:
        raise Unsafe(f"target: the latest joint state of {target!r} is {age:.2f} s old "
                     f"(limit execution.max_state_age = {opts['max_state_age']} s){garbage}",
                     reason="stale_state")
    why = x.states.conflict(target)
    if why is not None:
        raise Unsafe(f"target: {why}", reason="conflicting_states")
    unknown = [n for n, v in zip(full, q) if math.isnan(v) and n not in names]
    if unknown:
        raise Unsafe(f"target: joints {unknown} of {target!r} are not in its joint states and the plan does not "
                     "name them: the check cannot know where they are", reason="no_state")
    q = np.where(np.isnan(q), 0.0, q)
    qd = np.where(np.isnan(qd), 0.0, qd)
    moving = np.abs(qd)
    if moving.max(initial=0.0) > opts["start_velocity"]:
        j = int(np.argmax(moving))
        raise Unsafe(f"start: robot {target!r} is moving (joint {full[j]!r} at {qd[j]:.3g}/s; "
                     f"execution.start_velocity = {opts['start_velocity']}); a plan starts from rest — wait "
                     "until it has stopped", reason="moving")
    return q, qd, age


def motion_of(x, target: str, robot, names, t, X, V, A, approach: bool) -> Motion:
    """The full trajectory from the measured state: unnamed joints held where they are measured, continuous
    joints unwrapped, an approach segment in front when asked for and needed."""
    q, qd, age = measured_start(x, target, robot, names)
    full = robot.joint_names
    cols = [full.index(n) for n in names]
    Xf = np.tile(q, (len(t), 1))
    Xf[:, cols] = X
    Xf = robot.unwrap(full, Xf, near=q)
    Vf = Af = None
    if V is not None:
        Vf = np.zeros_like(Xf)
        Vf[:, cols] = V
    if A is not None:
        Af = np.zeros_like(Xf)
        Af[:, cols] = A
    tf = t - t[0]
    dist = np.abs(Xf[0] - q)
    n_approach = 0
    if dist.max() > x.opts["start_tolerance"]:
        worst = full[int(np.argmax(dist))]
        if not approach:
            raise Unsafe(f"start: robot {target!r} is {dist.max():.4g} from the plan's first point at joint "
                         f"{worst!r} (execution.start_tolerance = {x.opts['start_tolerance']}); move it there "
                         "first, or send approach: true for a checked approach segment", reason="start_mismatch")
        tf, Xf, Vf, Af, n_approach = approach_segment(x.opts, robot, q, tf, Xf, Vf, Af)
    start = {"age": float(age), "distance": float(dist.max()), "approach": int(n_approach),
             "speed": float(np.abs(qd).max(initial=0.0))}
    return Motion(full, tf, Xf, Vf, Af, q, qd, start, n_approach)


def approach_segment(opts: dict, robot, q, t, X, V, A):
    """Prepend a quintic (rest-to-rest) segment from the measured state q to the plan's first point."""
    delta = X[0] - q
    speed = opts["approach_speed"]
    vmax = np.array([j.velocity if math.isfinite(j.velocity) else 1.0 for j in robot.joints]) * speed
    amax = np.array([j.acceleration if math.isfinite(j.acceleration) else 10.0 for j in robot.joints]) * speed
    # quintic time scaling: peak velocity 1.875 Δ/T, peak acceleration 5.774 Δ/T²
    T = max(0.1, float(np.max(1.875 * np.abs(delta) / vmax)), float(np.sqrt(np.max(5.774 * np.abs(delta) / amax))))
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.02
    n = max(2, int(math.ceil(T / min(dt, 0.02))))
    s = np.linspace(0, 1, n + 1)[:-1, None]
    Xa = q + delta * (10 * s**3 - 15 * s**4 + 6 * s**5)
    Va = delta * (30 * s**2 - 60 * s**3 + 30 * s**4) / T
    Aa = delta * (60 * s - 180 * s**2 + 120 * s**3) / T**2
    ta = s[:, 0] * T
    out_V = np.vstack([Va, V]) if V is not None else None
    out_A = np.vstack([Aa, A]) if A is not None else None
    return np.concatenate([ta, t + T]), np.vstack([Xa, X]), out_V, out_A, n


def checked(d, target, m: Motion, obstacles, again: int | None = None) -> dict:
    """The gate's report with the measured start, raising Unsafe when it fails (``again``: the scene version
    a first check used)."""
    report = d.check_trajectory(target, m.names, m.t, m.X, m.V, m.A, obstacles, start_velocity=m.qd,
                                measured_start=m.q)
    report["start"] = m.start
    if not report["ok"]:
        ff = report["first_failure"]
        why = "" if again is None else (f" after the scene changed while it was being checked (version {again} → "
                                        f"{report['scene_version']})")
        raise Unsafe(f"plan: refused by the safety gate{why} ({ff['kind']} at index {ff['index']}, "
                     f"t = {ff['time']:.3f} s)", report=report)
    return report


def retarget_source(msg: dict, plan: dict, names, cols, t, X, n_approach: int) -> dict | None:
    """What a retarget replans: a stored plan of a model (its model, timing and origin), else None."""
    if not (isinstance(msg["plan"], str) and plan.get("model") and len(t) > 1):
        return None
    source = {"plan": msg["plan"], "model": plan["model"], "names": list(names), "cols": cols,
              "t0": float(t[0]), "dt": float(t[1] - t[0]), "duration": float(t[-1]), "origin": X[0].tolist(),
              "first": int(n_approach), "space": "joint"}
    if isinstance(plan.get("poses"), dict):
        # a pose-space plan (cartesian_dmp): its DMP runs on the frame's pose; IK gave the joints
        P0 = as_array(plan["poses"]["positions"], "poses.positions", ndim=2, cols=3)[0]
        O0 = as_array(plan["poses"]["orientations"], "poses.orientations", ndim=2, cols=4)[0]
        source.update(space="pose", frame=plan["poses"]["frame"],
                      origin={"position": P0.tolist(), "orientation": O0.tolist()})
    return source
