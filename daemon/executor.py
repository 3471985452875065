"""Execution: a checked plan streamed point by point, in real time, from the robot's measured state.

Before streaming, the executor

1. refuses a stored plan whose own check failed when it was planned (``unsafe``);
2. takes the target's latest ``<ns>/robots/<robot>/joint_states`` (refused when there is
   none, or it is older than ``execution.max_state_age``, default 0.5 s);
3. fills the joints the plan does not name with their measured values, unwraps
   continuous joints next to the measured state, and compares the plan's first point
   with the measured state: farther than ``execution.start_tolerance`` (0.01 rad) is
   refused, or with ``approach: true`` a quintic approach segment from the measured
   state is prepended (at ``execution.approach_speed`` × the velocity limits);
4. checks the whole trajectory — exactly what will be sent — against the scene, the
   config's obstacles, the plan's and the request's obstacles.

Points go out on ``<ns>/robots/<robot>/command`` as ``{execution, index, t, names,
positions, velocities?, interpolation}`` with every joint of the robot. A follower
moves between consecutive points along a straight line in joint space
(``interpolation: "linear"``, no velocities) or along the cubic Hermite curve of the two
positions and velocities (``"hermite"``): the curve the gate checked.

While streaming the executor watches the robot: joint states older than
``execution.stale_after`` (0.1 s), or a measured position farther than
``execution.tracking_tolerance`` (0.1 rad) from what was commanded over the last
``execution.tracking_lag`` (0.2 s), sends ``{stop: true}`` and ends the execution
``aborted`` with the reason. So does a scene change whose obstacles the remaining path
would hit, a cancel, stopping the daemon, and an error in the execution thread.
Progress goes out on ``<ns>/executions/<id>``: ``running`` (with the index reached),
then ``done`` or ``aborted`` (with ``reason``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict

import numpy as np

from . import codec
from .codec import as_array
from .errors import BadRequest, Conflict, NotFound, Unsafe
from .store import new_id

log = logging.getLogger("motiond.executor")
PROGRESS_S = 0.1
WATCH_S = 0.01          # the watch runs at least every 10 ms while streaming
KEEP_FINISHED = 64      # finished executions kept for cancel / status queries
MAX_DURATION = 3600.0   # [s] of one execution
MAX_POINTS = 1_000_000  # points of one execution

DEFAULTS = {
    "max_state_age": 0.5,        # [s] the latest joint state must be this recent to start
    "stale_after": 0.1,          # [s] joint states older than this while executing stop the robot
    "start_tolerance": 0.01,     # [rad or m] measured state vs the plan's first point
    "tracking_tolerance": 0.1,   # [rad or m] measured vs commanded while executing
    "tracking_lag": 0.2,         # [s] how far behind the commanded points the robot may be
    "approach_speed": 0.25,      # share of the velocity (and acceleration) limits of an approach segment
}


def execution_options(opts: dict | None) -> dict:
    """The ``[execution]`` config table with defaults; raises ValueError naming a bad key."""
    out = dict(DEFAULTS)
    for k, v in (opts or {}).items():
        if k not in DEFAULTS:
            raise ValueError(f"execution.{k}: unknown key; known: {sorted(DEFAULTS)}")
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"execution.{k}: expected a positive number")
        out[k] = float(v)
    if out["approach_speed"] > 1:
        raise ValueError("execution.approach_speed: a share of the limits, 0 < approach_speed ≤ 1")
    return out


class JointStates:
    """The latest measured joint values of every known robot, from ``<ns>/robots/*/joint_states``.

    One subscriber for all robots, declared at start-up, so the state is there when the
    first execute arrives. Updating costs a msgpack decode and a dict update per message
    (a 1 kHz stream per robot is fine)."""

    def __init__(self, bus, keys, known: list[str], max_payload: int):
        self.keys, self.known, self.max_payload = keys, set(known), max_payload
        self._latest: dict[str, tuple[dict, float]] = {}
        self._lock = threading.Lock()
        self.bad = 0
        self.received = 0
        self.sub = bus.subscribe(keys.joint_states("*"), self._on)

    def _on(self, payload: bytes, key: str) -> None:
        robot = self.keys.chunk(key, 1)
        if robot not in self.known:
            return
        try:
            msg = codec.unpack(payload, self.max_payload)
            names, pos = msg.get("names"), msg.get("positions")
            if not (isinstance(names, list) and isinstance(pos, list) and len(names) == len(pos)
                    and all(isinstance(n, str) for n in names)):
                raise ValueError("names/positions")
            values = {n: float(p) for n, p in zip(names, pos)}
            if not all(math.isfinite(v) for v in values.values()):
                raise ValueError("non-finite position")
        except Exception:  # noqa: BLE001 - a bad message is counted, never trusted
            self.bad += 1
            return
        now = time.monotonic()
        with self._lock:
            self.received += 1
            prev = self._latest.get(robot)
            if prev is not None:
                prev[0].update(values)
                self._latest[robot] = (prev[0], now)
            else:
                self._latest[robot] = (values, now)

    def latest(self, robot: str, names: list[str]) -> tuple[np.ndarray | None, float]:
        """Measured values of ``names`` (NaN for joints never measured) and the age [s]; (None, inf) if none."""
        with self._lock:
            entry = self._latest.get(robot)
            if entry is None:
                return None, math.inf
            values, at = entry
            q = np.array([values.get(n, math.nan) for n in names])
        return q, time.monotonic() - at


class Execution:
    def __init__(self, eid, robot, names, t, X, V, continuous, obstacles):
        self.id, self.robot, self.names, self.t, self.X, self.V = eid, robot, names, t, X, V
        self.continuous = continuous          # boolean mask of continuous joints
        self.obstacles = obstacles            # the plan's and the request's obstacles (the scene is added)
        self.cancel = threading.Event()
        self.state = "running"
        self.reason: str | None = None
        self.index = -1                       # last point sent
        self.thread = None
        self.stopped = False

    def abort(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason
        self.cancel.set()


class Executor:
    def __init__(self, daemon):
        self.d = daemon
        self.opts = execution_options(daemon.cfg.execution)
        self.executions: OrderedDict[str, Execution] = OrderedDict()
        self._lock = threading.Lock()
        self.states = JointStates(daemon.bus, daemon.keys, daemon.robots.names(), daemon.cfg.max_payload)

    # ---- the request ----
    def execute(self, msg: dict) -> dict:
        plan, plan_obstacles = msg["plan"], []
        if isinstance(plan, str):
            plan_id = plan
            plan = self.d.store.get_plan(plan_id)
            check = plan.get("check")
            if check is not None and not check.get("ok"):
                ff = check.get("first_failure") or {}
                raise Unsafe(f"plan: {plan_id} failed the safety gate when it was planned ({ff.get('kind')} at index "
                             f"{ff.get('index')}); a plan that failed its check never runs — plan again", report=check)
            plan_obstacles = list(plan.get("obstacles") or [])
        elif not isinstance(plan, dict):
            raise BadRequest("plan: expected a plan id or an inline plan {joint_names, t, positions}")
        target = msg["target"]
        approach = msg.get("approach", False)
        robot = self.d.robots.get(target, "target")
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

        # the measured state
        full = robot.joint_names
        q, age = self.states.latest(target, full)
        key = self.d.keys.joint_states(target)
        if q is None:
            raise Unsafe(f"target: no joint states from robot {target!r} on {key}; is its simulator or bridge running?",
                         reason="no_state")
        if age > self.opts["max_state_age"]:
            raise Unsafe(f"target: the latest joint state of {target!r} is {age:.2f} s old "
                         f"(limit execution.max_state_age = {self.opts['max_state_age']} s)", reason="stale_state")
        cols = [full.index(n) for n in names]
        unknown = [n for n, v in zip(full, q) if math.isnan(v) and n not in names]
        if unknown:
            raise Unsafe(f"target: joints {unknown} of {target!r} are not in its joint states and the plan does not "
                         "name them: the check cannot know where they are", reason="no_state")
        q = np.where(np.isnan(q), 0.0, q)

        # the full trajectory: unnamed joints held where they are measured, continuous joints unwrapped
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
        if dist.max() > self.opts["start_tolerance"]:
            worst = full[int(np.argmax(dist))]
            if not approach:
                raise Unsafe(f"start: robot {target!r} is {dist.max():.4g} from the plan's first point at joint "
                             f"{worst!r} (execution.start_tolerance = {self.opts['start_tolerance']}); move it there "
                             "first, or send approach: true for a checked approach segment", reason="start_mismatch")
            tf, Xf, Vf, Af, n_approach = self._approach(robot, q, tf, Xf, Vf, Af)

        report = self.d.check_trajectory(target, full, tf, Xf, Vf, Af, plan_obstacles + list(msg.get("obstacles") or []))
        report["start"] = {"age": float(age), "distance": float(dist.max()), "approach": int(n_approach)}
        if not report["ok"]:
            ff = report["first_failure"]
            raise Unsafe(f"plan: refused by the safety gate ({ff['kind']} at index {ff['index']}, t = {ff['time']:.3f} s)",
                         report=report)
        continuous = np.array([j.kind == "continuous" for j in robot.joints])
        with self._lock:
            for e in self.executions.values():
                if e.robot == target and e.state == "running":
                    raise Conflict(f"target: robot {target!r} is executing {e.id}; cancel it first")
            ex = Execution(new_id("e"), target, full, tf, Xf, Vf, continuous,
                           plan_obstacles + list(msg.get("obstacles") or []))
            self.executions[ex.id] = ex
            self._release_finished()
        if isinstance(msg["plan"], str):
            self.d.store.keep_plan(msg["plan"])          # executed plans outlive the retention policy
        ex.thread = threading.Thread(target=self._run, args=(ex,), name=f"exec-{ex.id}", daemon=True)
        ex.thread.start()
        return {"execution": ex.id, "state": "running", "points": int(len(tf)), "duration": float(tf[-1]),
                "check": report}

    def _approach(self, robot, q, t, X, V, A):
        """Prepend a quintic (rest-to-rest) segment from the measured state q to the plan's first point."""
        delta = X[0] - q
        speed = self.opts["approach_speed"]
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

    # ---- streaming and watching ----
    def _progress(self, ex: Execution) -> None:
        msg = {"execution": ex.id, "robot": ex.robot, "state": ex.state, "index": max(ex.index, 0),
               "points": int(len(ex.t)), "time": time.time()}
        if ex.reason is not None:
            msg["reason"] = ex.reason
        self.d.bus.publish(self.d.keys.execution(ex.id), codec.pack(msg))
        self.d.viz.execution(msg)

    def _stop_robot(self, ex: Execution) -> None:
        if not ex.stopped:
            ex.stopped = True
            self.d.bus.publish(self.d.keys.command(ex.robot), codec.pack({"execution": ex.id, "stop": True}))

    def _run(self, ex: Execution) -> None:
        wall_start = time.time()
        try:
            self._progress(ex)
            self._stream(ex)
        except Exception as e:  # noqa: BLE001 - the execution ends aborted, never stays "running"
            log.exception("execution %s failed", ex.id)
            ex.abort(f"error in the execution thread: {type(e).__name__}: {e}")
        if ex.cancel.is_set():
            try:
                self._stop_robot(ex)
            except Exception:  # noqa: BLE001 - the bus is closing
                log.exception("could not send stop for %s", ex.id)
            ex.state = "aborted"
            ex.reason = ex.reason or "cancelled"
        else:
            ex.state = "done"
        try:
            self._progress(ex)
            n = ex.index + 1
            self.d.viz.executed(ex.id, ex.robot, ex.names, wall_start + ex.t[:n], ex.X[:n])
            self.d.emit("execution_" + ex.state, execution=ex.id, robot=ex.robot, index=max(ex.index, 0),
                        **({"reason": ex.reason} if ex.reason else {}))
            self.d.bus.forget(self.d.keys.execution(ex.id))
        except Exception:  # noqa: BLE001 - stopping: the bus may be gone
            log.debug("final progress of %s not sent", ex.id, exc_info=True)

    def _stream(self, ex: Execution) -> None:
        key = self.d.keys.command(ex.robot)
        interpolation = "linear" if ex.V is None else "hermite"
        start = time.monotonic()
        last_progress = start
        i, T = 0, len(ex.t)
        while i < T and not ex.cancel.is_set():
            now = time.monotonic() - start
            if now >= ex.t[i]:
                point = {"execution": ex.id, "index": i, "t": float(ex.t[i]), "names": ex.names,
                         "positions": ex.X[i].tolist(), "interpolation": interpolation}
                if ex.V is not None:
                    point["velocities"] = ex.V[i].tolist()
                self.d.bus.publish(key, codec.pack(point))
                ex.index = i
                i += 1
                if time.monotonic() - last_progress > PROGRESS_S:
                    last_progress = time.monotonic()
                    self._progress(ex)
                continue
            if ex.cancel.wait(min(ex.t[i] - now, WATCH_S)):
                break
            reason = self._watch(ex, time.monotonic() - start)
            if reason is not None:
                ex.abort(reason)
        # the last point is sent; the robot still moves along the last segment: watch it arrive
        settle = (float(ex.t[-1] - ex.t[-2]) if T > 1 else 0.0) + 2 * self.opts["tracking_lag"] + 0.5
        deadline = time.monotonic() + settle
        while not ex.cancel.is_set() and time.monotonic() < deadline:
            q, _ = self.states.latest(ex.robot, ex.names)
            if q is not None and np.nanmax(np.abs(self._near(ex, q, ex.X[-1]) - ex.X[-1])) <= self.opts["start_tolerance"]:
                return
            if ex.cancel.wait(WATCH_S):
                return
            reason = self._watch(ex, time.monotonic() - start)
            if reason is not None:
                ex.abort(reason)

    @staticmethod
    def _near(ex: Execution, q: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Measured values with continuous joints moved by whole turns next to ``ref``."""
        if not ex.continuous.any():
            return q
        return np.where(ex.continuous, ref + np.remainder(q - ref + np.pi, 2 * np.pi) - np.pi, q)

    def _watch(self, ex: Execution, now: float) -> str | None:
        """Why the robot must stop now (stale joint states, tracking error), or None."""
        q, age = self.states.latest(ex.robot, ex.names)
        if q is None or age > self.opts["stale_after"]:
            return (f"joint states of {ex.robot!r} went stale: the last one is {age * 1000:.0f} ms old "
                    f"(execution.stale_after = {self.opts['stale_after'] * 1000:.0f} ms)")
        # a follower is one segment behind the last point sent, plus its lag: the box of the commanded
        # points from the one before the point current at (now - lag) up to the last one sent
        hi_i = max(ex.index, 0)
        lo_i = max(0, int(np.searchsorted(ex.t, now - self.opts["tracking_lag"], side="right")) - 2)
        lo_i = min(lo_i, hi_i)
        window = ex.X[lo_i:hi_i + 1]
        lo, hi = window.min(axis=0), window.max(axis=0)
        q = self._near(ex, q, 0.5 * (lo + hi))     # a bridge may report continuous joints wrapped
        q = np.where(np.isnan(q), 0.5 * (lo + hi), q)
        err = np.maximum(np.maximum(lo - q, q - hi), 0.0)
        if err.max() > self.opts["tracking_tolerance"]:
            j = int(np.argmax(err))
            return (f"tracking error: joint {ex.names[j]!r} is {err[j]:.3g} from the commanded motion "
                    f"(execution.tracking_tolerance = {self.opts['tracking_tolerance']})")
        return None

    # ---- the scene changed ----
    def on_scene_change(self, version: int, changed: list[str]) -> None:
        """Re-check the remaining points of every running execution; stop the robots they would now take into
        an obstacle (synchronously, before the scene service replies)."""
        for ex in list(self.executions.values()):
            if ex.state != "running" or ex.cancel.is_set():
                continue
            first = max(ex.index - 1, 0)
            sl = slice(first, None)
            try:
                report = self.d.check_trajectory(ex.robot, ex.names, ex.t[sl], ex.X[sl],
                                                 None if ex.V is None else ex.V[sl], None, ex.obstacles)
            except Exception as e:  # noqa: BLE001 - when in doubt, stop
                ex.abort(f"scene changed (version {version}) and the remaining path could not be checked: {e}")
                self._stop_robot(ex)
                continue
            if report["collision_count"]:
                c = report["collisions"][0] if report["collisions"] else {}
                ex.abort(f"scene changed (version {version}): the remaining path collides ({c.get('a')} with "
                         f"{c.get('b')} at t = {c.get('time', 0.0):.3f} s)")
                self._stop_robot(ex)

    # ---- cancel, status, shutdown ----
    def _release_finished(self) -> None:
        """Keep the last KEEP_FINISHED finished executions (caller holds the lock)."""
        done = [k for k, e in self.executions.items() if e.state != "running"]
        for k in done[: max(0, len(done) - KEEP_FINISHED)]:
            del self.executions[k]

    def cancel(self, msg: dict, key: str) -> dict:
        eid = self.d.keys.chunk(key, 1)
        ex = self.executions.get(eid)
        if ex is None:
            raise NotFound(f"execution {eid!r} does not exist (or finished long ago)")
        if ex.state == "running":
            ex.abort("cancelled")
        if ex.thread is not None:
            ex.thread.join(timeout=2)
        return {"execution": ex.id, "state": ex.state, "index": max(ex.index, 0)}

    def stop_all(self) -> None:
        """Stop every robot first (SIGTERM during an execution)."""
        for ex in list(self.executions.values()):
            if ex.state == "running":
                ex.abort("the daemon is stopping")
        for ex in list(self.executions.values()):
            if ex.thread is not None:
                ex.thread.join(timeout=2)
