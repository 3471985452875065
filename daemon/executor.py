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
4. refuses a robot still moving faster than ``execution.start_velocity`` (``moving``);
5. checks the whole trajectory — exactly what will be sent, from the measured velocity —
   against the scene, the config's obstacles, the plan's and the request's obstacles; the
   execution is registered for scene changes before that check is final, and a scene
   change that landed during the check is checked again before it starts (one scene
   version per execution, no window);
6. brackets the clearance along the followed curve (``Gate.tube``): how far the measured
   state may be from it and still keep margin/2 from everything.

Points go out on ``<ns>/robots/<robot>/command`` as ``{execution, index, t, names,
positions, velocities?, interpolation}`` with every joint of the robot. A follower
moves between consecutive points along a straight line in joint space
(``interpolation: "linear"``, no velocities) or along the cubic Hermite curve of the two
positions and velocities (``"hermite"``): the curve the gate checked.

While streaming the executor watches the robot: joint states older than
``execution.stale_after`` (0.1 s; the oldest joint counts), a measured position farther
than ``execution.tracking_tolerance`` (0.1 rad) from what was commanded over the last
``execution.tracking_lag`` (0.2 s), or a measured state outside the certified tube stops
the robot and ends the execution ``aborted`` with the reason. So does a scene change
whose obstacles the remaining path would hit, a cancel, stopping the daemon, and an
error in the execution thread. Stopping brakes along the path (:meth:`Executor._brake`:
the rest of the path re-timed within the acceleration limits, then ``{stop: true}``).
``done`` needs arrival within ``execution.arrival_tolerance``. Progress goes out on
``<ns>/executions/<id>``: ``running`` (with the index reached), then ``done`` or
``aborted`` (with ``reason``).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import OrderedDict

import numpy as np

from . import codec
from .codec import as_array
from .errors import BadRequest, Conflict, NotFound, Unsafe
from .safety import TUBE_LEVELS, hermite
from .ik import joint_path
from .learning import PlanRequest
from .store import new_id

log = logging.getLogger("motiond.executor")
MAX_STATE_JOINTS = 256  # joint names of one joint-state message (more: the message is refused and counted)
JUMP_SLACK = 0.02       # [rad | m] a bridged robot's joint may move 2 × its velocity limit × Δt plus this between
CONFLICT_WINDOW = 2.0   # [s] states that jumped this recently (two publishers?) refuse and stop executions
PROGRESS_S = 0.1
RETARGET_CHECK_S = 0.02  # a first retarget's lead for planning, checking and certifying its remainder
RETARGET_SLACK_S = 0.004  # the switch point is at least this much later than the expected work is done
RETARGET_TUBE_S = 0.15  # [s] of a new remainder certified (tube) before the swap; the rest right after it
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
    "start_velocity": 0.05,      # [rad/s or m/s] a robot moving faster than this at execute is refused
    "arrival_tolerance": 0.01,   # [rad or m] 'done' only when the robot is this close to the last point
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
    first execute arrives. Every joint keeps its own time of arrival: the age of a state is
    that of the oldest joint asked for, so a publisher of one finger joint cannot keep an
    arm's state fresh. Updating costs a msgpack decode and a dict update per message
    (a 1 kHz stream per robot is fine)."""

    def __init__(self, bus, keys, known: list[str], max_payload: int, limits_of=None):
        self.keys, self.known, self.max_payload = keys, set(known), max_payload
        # robot -> joint -> (velocity limit, continuous): what a bridged robot's consecutive states may differ by,
        # looked up (limits_of(robot)) at its first state
        self.limits: dict = {}
        self._limits_of = limits_of
        self.conflicts: dict[str, int] = {}    # states of a bridged robot that jumped beyond what it can move
        self.conflict_at: dict[str, float] = {}
        self._latest: dict[str, dict[str, tuple[float, float, float]]] = {}   # robot -> joint -> (q, v, at)
        self._lock = threading.Lock()
        self.bad = 0
        self.received = 0
        self.local: set[str] = set()           # robots whose state comes in-process (a simulator of this daemon)
        self.foreign: dict[str, int] = {}      # joint states other sessions published for a local robot
        self.sub = bus.subscribe(keys.joint_states("*"), self._on, remote_only=True)

    def feed(self, robot: str, msg: dict) -> None:
        """A joint state from this daemon's own simulator of ``robot``: from now on the only source of its state."""
        self.local.add(robot)
        self._take(robot, msg)

    def sources(self) -> list[dict]:
        """Where each robot's state comes from, and how many foreign messages were ignored."""
        with self._lock:
            robots = sorted(set(self._latest) | self.local | set(self.foreign))
            return [{"robot": r, "source": "simulator" if r in self.local else "bus",
                     "foreign": int(self.foreign.get(r, 0)), "conflicts": int(self.conflicts.get(r, 0))}
                    for r in robots]

    def conflict(self, robot: str, since: float | None = None) -> str | None:
        """Why ``robot``'s bridged state cannot be trusted now (its states jumped within CONFLICT_WINDOW, or
        since ``since``), or None."""
        with self._lock:
            at = self.conflict_at.get(robot)
        if at is None or (since is not None and at < since) or time.monotonic() - at > CONFLICT_WINDOW:
            return None
        return (f"joint states of {robot!r} jumped further than the robot can move between two messages "
                f"({self.conflicts.get(robot, 0)} times; two publishers on {self.keys.joint_states(robot)}?)")

    def _jumped(self, robot: str, joints: dict, values: dict) -> bool:
        """Whether a bridged robot's new state is further from its last than its velocity limits allow."""
        lim = self.limits.get(robot, {})
        if not lim:
            return False
        for n, (q, _, at) in values.items():
            old = joints.get(n)
            if old is None or n not in lim:
                continue
            vmax, continuous = lim[n]
            d = q - old[0]
            if continuous:
                d = (d + math.pi) % (2 * math.pi) - math.pi
            if abs(d) > 2 * vmax * (at - old[2]) + JUMP_SLACK:
                return True
        return False

    def _on(self, payload: bytes, key: str) -> None:
        robot = self.keys.chunk(key, 1)
        if robot not in self.known:
            return
        if robot in self.local:                # simulated here: a state from the bus is somebody else's
            with self._lock:
                self.foreign[robot] = self.foreign.get(robot, 0) + 1
                first = self.foreign[robot] == 1
            if first:
                log.warning("joint states for %r from another session on %s are ignored: its state comes from this "
                            "daemon's simulator (counted in info.joint_state_sources)", robot, key)
            return
        try:
            msg = codec.unpack(payload, self.max_payload)
        except Exception:  # noqa: BLE001 - a bad message is counted, never trusted
            self.bad += 1
            return
        self._take(robot, msg)

    def _take(self, robot: str, msg) -> None:
        try:
            names, pos, vel = msg.get("names"), msg.get("positions"), msg.get("velocities")
            pos = pos.tolist() if isinstance(pos, np.ndarray) else pos
            vel = vel.tolist() if isinstance(vel, np.ndarray) else vel
            names = list(names) if isinstance(names, tuple) else names
            if not (isinstance(names, list) and isinstance(pos, list) and len(names) == len(pos)
                    and len(names) <= MAX_STATE_JOINTS and all(isinstance(n, str) for n in names)):
                raise ValueError("names/positions")
            if not (isinstance(vel, list) and len(vel) == len(names)):
                vel = [math.nan] * len(names)
            now = time.monotonic()
            values = {n: (float(p), float(v) if isinstance(v, (int, float)) else math.nan, now)
                      for n, p, v in zip(names, pos, vel)}
            if not all(math.isfinite(v[0]) for v in values.values()):
                raise ValueError("non-finite position")
        except Exception:  # noqa: BLE001 - a bad message is counted, never trusted
            self.bad += 1
            return
        if robot not in self.local and robot not in self.limits and self._limits_of is not None:
            self.limits[robot] = self._limits_of(robot)
        with self._lock:
            self.received += 1
            joints = self._latest.setdefault(robot, {})
            if robot not in self.local and self._jumped(robot, joints, values):
                self.conflicts[robot] = self.conflicts.get(robot, 0) + 1
                self.conflict_at[robot] = now
                if self.conflicts[robot] in (1, 10, 100, 1000):
                    log.warning("joint states of %r jumped beyond its velocity limits (%d times): two publishers on "
                                "its key? executions on it are refused and stopped", robot, self.conflicts[robot])
            if len(joints) + len(values) > MAX_STATE_JOINTS:      # a flood of new names cannot grow the table
                values = {n: v for n, v in values.items() if n in joints}
            joints.update(values)

    def latest(self, robot: str, names: list[str]) -> tuple[np.ndarray | None, float]:
        """Measured values of ``names`` (NaN for joints never measured) and the age [s] of the oldest measured
        one; (None, inf) if none."""
        q, _, age = self.measured(robot, names)
        return q, age

    def measured(self, robot: str, names: list[str]):
        """(positions, velocities (NaN where not reported), age of the oldest measured joint [s]) of ``names``."""
        with self._lock:
            entry = self._latest.get(robot)
            if not entry:
                return None, None, math.inf
            rows = [entry.get(n) for n in names]
        now = time.monotonic()
        q = np.array([r[0] if r else math.nan for r in rows])
        v = np.array([r[1] if r else math.nan for r in rows])
        ats = [r[2] for r in rows if r]
        return q, v, (now - min(ats)) if ats else math.inf


def splice(old: dict, new: dict) -> dict:
    """A certified tube of ``old``'s samples before ``new``'s first one, then ``new``'s (a retarget's remainder
    certified from its switch point's segment on; before that the path, and so the old certificate, is the same).
    What the watch reads: t, X, groups, allow, half_margin."""
    cut = int(np.searchsorted(old["t"], new["t"][0]))
    return {"t": np.concatenate([old["t"][:cut], new["t"]]), "X": np.vstack([old["X"][:cut], new["X"]]),
            "groups": new["groups"], "allow": np.vstack([old["allow"][:cut], new["allow"]]),
            "extra": np.concatenate([old["extra"][:cut], new["extra"]]), "half_margin": new["half_margin"]}


class Execution:
    def __init__(self, eid, robot, names, t, X, V, continuous, obstacles, tube=None, amax=None):
        self.id, self.robot, self.names, self.t, self.X, self.V = eid, robot, names, t, X, V
        self.continuous = continuous          # boolean mask of continuous joints
        self.obstacles = obstacles            # the plan's and the request's obstacles (the scene is added)
        self.tube = tube                      # Gate.tube(): how far from each point the robot may be
        self.amax = amax                      # acceleration limits per joint (inf: none), for the stop
        self.stop_info: dict | None = None    # how the robot was stopped along its path
        self.started = time.monotonic()       # when streaming began
        self.cancel = threading.Event()
        self.state = "running"
        self.reason: str | None = None
        self.index = -1                       # last point sent
        self.thread = None
        self.stopped = False
        self.lock = threading.Lock()          # guards (t, X, V, tube) against a retarget swapping them
        self.source: dict | None = None       # the stored plan's model and timing (what a retarget replans)
        self.retargets = 0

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
        # what a retarget's work took the last times, per kind: a pose remainder's IK made it 5–8× a joint one's
        # (85 ms against 12 ms), and a joint retarget's estimate before a pose one put three switch points too near
        self._retarget_cost = {False: RETARGET_CHECK_S, True: RETARGET_CHECK_S}
        self._tubes: queue.SimpleQueue = queue.SimpleQueue()   # swapped-in remainders whose tube is to finish
        self._tube_thread: threading.Thread | None = None
        self.states = JointStates(daemon.bus, daemon.keys, daemon.robots.names(), daemon.cfg.max_payload,
                                  limits_of=self._limits)

    def _limits(self, name: str) -> dict:
        """joint -> (velocity limit, continuous) of robot ``name``'s joints with a finite velocity limit."""
        try:
            robot = self.d.robots.get(name)
        except Exception:  # noqa: BLE001 - a robot that cannot load is refused where it is used
            return {}
        return {j.name: (j.velocity, j.kind == "continuous") for j in robot.joints if math.isfinite(j.velocity)}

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

        sim = self.d.simulators.get(target)
        if sim is not None and getattr(sim, "failed", None):
            raise Unsafe(f"target: the {getattr(sim, 'name', 'simulator')} simulator of {target!r} failed and stopped "
                         f"({sim.failed}); restart the daemon", reason="simulator_failed")
        # the measured state
        full = robot.joint_names
        q, qd, age = self.states.measured(target, full)
        key = self.d.keys.joint_states(target)
        dropped = getattr(sim, "malformed", 0) if sim is not None else 0
        garbage = (f"; its {getattr(sim, 'name', 'simulator')} simulator gave {dropped} malformed joint states "
                   "(dropped; see the daemon log)") if dropped else ""
        if q is None:
            raise Unsafe(f"target: no joint states from robot {target!r} on {key}"
                         + (garbage or "; is its simulator or bridge running?"), reason="no_state")
        if age > self.opts["max_state_age"]:
            raise Unsafe(f"target: the latest joint state of {target!r} is {age:.2f} s old "
                         f"(limit execution.max_state_age = {self.opts['max_state_age']} s){garbage}",
                         reason="stale_state")
        why = self.states.conflict(target)
        if why is not None:
            raise Unsafe(f"target: {why}", reason="conflicting_states")
        cols = [full.index(n) for n in names]
        unknown = [n for n, v in zip(full, q) if math.isnan(v) and n not in names]
        if unknown:
            raise Unsafe(f"target: joints {unknown} of {target!r} are not in its joint states and the plan does not "
                         "name them: the check cannot know where they are", reason="no_state")
        q = np.where(np.isnan(q), 0.0, q)
        qd = np.where(np.isnan(qd), 0.0, qd)
        moving = np.abs(qd)
        if moving.max(initial=0.0) > self.opts["start_velocity"]:
            j = int(np.argmax(moving))
            raise Unsafe(f"start: robot {target!r} is moving (joint {full[j]!r} at {qd[j]:.3g}/s; "
                         f"execution.start_velocity = {self.opts['start_velocity']}); a plan starts from rest — wait "
                         "until it has stopped", reason="moving")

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

        obstacles = plan_obstacles + list(msg.get("obstacles") or [])
        start = {"age": float(age), "distance": float(dist.max()), "approach": int(n_approach),
                 "speed": float(moving.max(initial=0.0))}
        report = self._checked(target, full, tf, Xf, Vf, Af, obstacles, qd, start)
        continuous = np.array([j.kind == "continuous" for j in robot.joints])
        amax = np.array([j.acceleration for j in robot.joints])
        ex = Execution(new_id("e"), target, full, tf, Xf, Vf, continuous, obstacles, amax=amax)
        if isinstance(msg["plan"], str) and plan.get("model") and len(t) > 1:
            # a stored plan of a model: a retarget replans its remainder from the model's phase
            ex.source = {"plan": msg["plan"], "model": plan["model"], "names": list(names), "cols": cols,
                         "t0": float(t[0]),
                         "dt": float(t[1] - t[0]), "duration": float(t[-1]), "origin": X[0].tolist(),
                         "first": int(n_approach), "space": "joint"}
            if isinstance(plan.get("poses"), dict):
                # a pose-space plan (cartesian_dmp): its DMP runs on the frame's pose; IK gave the joints
                P0 = as_array(plan["poses"]["positions"], "poses.positions", ndim=2, cols=3)[0]
                O0 = as_array(plan["poses"]["orientations"], "poses.orientations", ndim=2, cols=4)[0]
                ex.source.update(space="pose", frame=plan["poses"]["frame"],
                                 origin={"position": P0.tolist(), "orientation": O0.tolist()})
        with self._lock:
            for e in self.executions.values():
                if e.robot == target and e.state == "running":
                    raise Conflict(f"target: robot {target!r} is executing {e.id}; cancel it first")
            # registered before its check is final: from here on every scene change re-checks it
            self.executions[ex.id] = ex
            self._release_finished()
        try:
            # one scene version per execution: a change that landed while it was being checked (and so before
            # it was registered for scene changes) is checked now; later ones reach on_scene_change
            while report["scene_version"] != self.d.scene.version:
                report = self._checked(target, full, tf, Xf, Vf, Af, obstacles, qd, start, again=report["scene_version"])
            ex.tube = self.d.robots.gate(target).tube(full, tf, Xf, Vf, self.d.gate_obstacles(target, obstacles)[1])
            if ex.cancel.is_set():
                raise Unsafe(f"plan: {ex.reason}", report=report)
        except Exception:
            with self._lock:
                self.executions.pop(ex.id, None)
            raise
        if isinstance(msg["plan"], str):
            self.d.store.keep_plan(msg["plan"])          # executed plans outlive the retention policy
        ex.thread = threading.Thread(target=self._run, args=(ex,), name=f"exec-{ex.id}", daemon=True)
        ex.thread.start()
        if ex.source is not None:
            self._follow_goals(ex)
        return {"execution": ex.id, "state": "running", "points": int(len(tf)), "duration": float(tf[-1]),
                "check": report}

    def _checked(self, target, names, t, X, V, A, obstacles, qd, start: dict, again: int | None = None) -> dict:
        """The gate's report with the measured ``start``, raising Unsafe when it fails (``again``: the scene version
        a first check used)."""
        report = self.d.check_trajectory(target, names, t, X, V, A, obstacles, start_velocity=qd)
        report["start"] = start
        if not report["ok"]:
            ff = report["first_failure"]
            why = "" if again is None else (f" after the scene changed while it was being checked (version {again} → "
                                            f"{report['scene_version']})")
            raise Unsafe(f"plan: refused by the safety gate{why} ({ff['kind']} at index {ff['index']}, "
                         f"t = {ff['time']:.3f} s)", report=report)
        return report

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
        """Bring the robot to rest: along its own checked path within its acceleration limits when it was
        moving along one (:meth:`_brake`), then ``{stop: true}`` (hold where you are)."""
        if ex.stopped:
            return
        ex.stopped = True
        key = self.d.keys.command(ex.robot)
        try:
            if ex.index >= 0 and ex.index < len(ex.t) - 1:
                self._brake(ex, key)
        finally:
            self._command(ex.robot, {"execution": ex.id, "stop": True})

    def _command(self, robot: str, msg: dict) -> None:
        """A command point (or stop) to the robot: on its ``command`` topic for a bridge and for observers, and
        in-process to this daemon's simulator of it (which follows nothing else: daemon/context.py)."""
        key = self.d.keys.command(robot)
        self.d.bus.publish(key, codec.pack(msg))
        for listener in list(self.d.local_commands.get(robot, ())):
            listener(msg, key)

    def stopping(self, ex: Execution, p0: float):
        """The stop along the path from plan time ``p0`` at full speed: the time-scaling ṗ = 1 − r·τ, with r
        the largest deceleration that keeps every joint within its acceleration limit given the path's own
        velocities and accelerations from p0 on (q̈ = a(p) ṗ² − v(p) r). Returns (r, stop time [s],
        plan time reached when at rest)."""
        i0 = int(np.searchsorted(ex.t, p0, side="right")) - 1
        i0 = max(0, min(i0, len(ex.t) - 2))
        dt = np.diff(ex.t[i0:])[:, None]
        dX = np.diff(ex.X[i0:], axis=0)
        v = np.abs(dX / dt).max(axis=0) if ex.V is None else \
            np.maximum(np.abs(ex.V[i0:]).max(axis=0), np.abs(dX / dt).max(axis=0))
        chord = dX / dt
        a = np.abs(np.diff(chord, axis=0) / dt[1:]).max(axis=0) if len(dt) > 1 else np.zeros_like(v)
        amax = ex.amax if ex.amax is not None else np.full(v.shape, np.inf)
        fin = np.isfinite(amax) & (v > 1e-9)
        if fin.any():
            head = np.maximum(amax[fin] - a[fin], 0.25 * amax[fin])       # what the path leaves of each limit
            r = float(np.min(head / v[fin]))
        else:
            r = 5.0                                                        # no limits: at rest in 0.2 s
        r = max(r, 1.0 / max(10.0, float(ex.t[-1])))                       # never slower than the plan itself
        return r, 1.0 / r, min(float(ex.t[-1]), p0 + 0.5 / r)

    def path(self, ex: Execution, p: np.ndarray):
        """Positions and velocities of the followed path (the interpolation contract) at plan times p."""
        t = ex.t
        i = np.clip(np.searchsorted(t, p, side="right") - 1, 0, len(t) - 2)
        dt = (t[i + 1] - t[i])[:, None]
        s = ((p - t[i])[:, None] / dt).clip(0, 1)
        X0, X1 = ex.X[i], ex.X[i + 1]
        if ex.V is None:
            return X0 + s * (X1 - X0), (X1 - X0) / dt
        V0, V1 = ex.V[i], ex.V[i + 1]
        s2 = s * s                      # positions: the gate's own curve; velocities: its derivative / Δt
        dX = (6 * s2 - 6 * s) * (X0 - X1) + (3 * s2 - 4 * s + 1) * dt * V0 + (3 * s2 - 2 * s) * dt * V1
        return hermite(X0, V0, X1, V1, dt, s), dX / dt

    def _brake(self, ex: Execution, key: str) -> None:
        """Stream the rest of the path slowed down to rest: command points on the same path (sampled from the
        interpolation the gate checked), so stopping never leaves the certified tube.

        A follower is one segment behind the last point it was sent: its reference is now at plan time
        p0 = elapsed − Δt of the segment it is on. Each brake point is the path at the time-scaled
        p(τ + h), sent at τ, reached over h (its ``t`` is h after the previous point's)."""
        i = ex.index
        now = time.monotonic() - ex.started
        p0 = float(ex.t[0]) if i == 0 else float(np.clip(now - (ex.t[i] - ex.t[i - 1]), ex.t[i - 1], ex.t[i]))
        r, T, _ = self.stopping(ex, p0)
        h = min(0.01, T / 4)
        taus = np.arange(1, int(math.ceil(T / h)) + 1) * h
        taus[-1] = min(taus[-1], T)
        p = np.minimum(p0 + taus - 0.5 * r * taus ** 2, float(ex.t[-1]))
        sdot = np.maximum(1.0 - r * taus, 0.0)
        X, dX = self.path(ex, p)
        V = dX * sdot[:, None]
        if ex.V is None:      # linear: a corner of the path is sent as a point of its own, so no corner is cut
            corners = ex.t[(ex.t > p0) & (ex.t < p[-1])]
            if corners.size:
                tau_c = (1 - np.sqrt(np.maximum(1 - 2 * r * (corners - p0), 0))) / r
                taus = np.concatenate([taus, tau_c])
                order = np.argsort(taus, kind="stable")
                taus = taus[order]
                X = np.vstack([X, ex.X[np.searchsorted(ex.t, corners)]])[order]
        interpolation = "linear" if ex.V is None else "hermite"
        t0 = time.monotonic()
        for k, tau in enumerate(taus):
            delay = (taus[k - 1] if k else 0.0) - (time.monotonic() - t0)
            if delay > 0:
                time.sleep(delay)
            point = {"execution": ex.id, "index": i, "t": float(ex.t[i]) + float(tau), "names": ex.names,
                     "positions": X[k].tolist(), "interpolation": interpolation, "stopping": True}
            if ex.V is not None:
                point["velocities"] = V[k].tolist()
            self._command(ex.robot, point)
        # the robot reaches the last point one step after it is sent; then one more joint state shows it at rest
        time.sleep(max(0.0, float(taus[-1]) + h + 0.03 - (time.monotonic() - t0)))
        ex.stop_info = {"from": p0, "to": float(p[-1]), "seconds": float(T), "deceleration": float(r)}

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
        start = ex.started = time.monotonic()
        last_progress = start
        i = 0
        while i < len(ex.t) and not ex.cancel.is_set():
            now = time.monotonic() - start
            if now >= ex.t[i]:
                with ex.lock:                     # a retarget swaps the points after the switch point atomically
                    point = {"execution": ex.id, "index": i, "t": float(ex.t[i]), "names": ex.names,
                             "positions": ex.X[i].tolist(), "interpolation": interpolation}
                    if ex.V is not None:
                        point["velocities"] = ex.V[i].tolist()
                    ex.index = i
                self._command(ex.robot, point)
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
        T = len(ex.t)
        settle = (float(ex.t[-1] - ex.t[-2]) if T > 1 else 0.0) + 2 * self.opts["tracking_lag"] + 0.5
        deadline = time.monotonic() + settle
        tol = self.opts["arrival_tolerance"]
        err = math.inf
        while not ex.cancel.is_set():
            q, _ = self.states.latest(ex.robot, ex.names)
            if q is not None:
                err = float(np.nanmax(np.abs(self._near(ex, q, ex.X[-1]) - ex.X[-1])))
                if err <= tol:
                    return
            if time.monotonic() >= deadline:
                ex.abort(f"did not arrive: {err:.3g} from the last point {settle:.2f} s after it was sent "
                         f"(execution.arrival_tolerance = {tol})")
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
        """Why the robot must stop now (stale joint states, tracking error, leaving the certified tube), or None."""
        q, age = self.states.latest(ex.robot, ex.names)
        if q is None or age > self.opts["stale_after"]:
            return (f"joint states of {ex.robot!r} went stale: the last one is {age * 1000:.0f} ms old "
                    f"(execution.stale_after = {self.opts['stale_after'] * 1000:.0f} ms)")
        why = self.states.conflict(ex.robot, since=ex.started)
        if why is not None:
            return why
        # a follower is one segment behind the last point sent, plus its lag: the commanded points from the
        # one before the point current at (now - lag) up to the last one sent
        with ex.lock:
            t_all, X_all, tube = ex.t, ex.X, ex.tube
        hi_i = max(ex.index, 0)
        lo_i = max(0, int(np.searchsorted(t_all, now - self.opts["tracking_lag"], side="right")) - 2)
        lo_i = min(lo_i, hi_i)
        window = X_all[lo_i:hi_i + 1]
        lo, hi = window.min(axis=0), window.max(axis=0)
        q = self._near(ex, q, 0.5 * (lo + hi))     # a bridge may report continuous joints wrapped
        q = np.where(np.isnan(q), 0.5 * (lo + hi), q)
        err = np.maximum(np.maximum(lo - q, q - hi), 0.0)
        if err.max() > self.opts["tracking_tolerance"]:
            j = int(np.argmax(err))
            return (f"tracking error: joint {ex.names[j]!r} is {err[j]:.3g} from the commanded motion "
                    f"(execution.tracking_tolerance = {self.opts['tracking_tolerance']})")
        return self._outside_tube(tube, t_all, q, lo_i, hi_i)

    @staticmethod
    def _outside_tube(tube, t_all, q: np.ndarray, lo_i: int, hi_i: int) -> str | None:
        """Why the measured state may be closer than margin/2 to something, or None: it must be certified by
        at least one sample of the followed curve between the window's points (``Gate.tube``)."""
        if tube is None:
            return None
        if t_all[hi_i] > tube["t"][-1] + 1e-9:
            # a retarget's remainder is certified RETARGET_TUBE_S ahead at first, the rest right after its swap
            return (f"left the certified tube: it ends at t = {tube['t'][-1]:.3f} s and the last point sent is at "
                    f"t = {t_all[hi_i]:.3f} s (the new remainder's tube was not finished in time)")
        a, b = np.searchsorted(tube["t"], [t_all[lo_i], t_all[hi_i]])
        b = max(b + 1, a + 1)
        moved = np.abs(q[None, :] - tube["X"][a:b]) @ tube["groups"]         # (w, G) relative motion bounds
        allow = tube["allow"][a:b]
        slack = (allow - moved).min(axis=1)
        best = int(np.argmax(slack))
        if slack[best] >= 0:
            return None
        g = int(np.argmin(allow[best] - moved[best]))
        return (f"left the certified tube: the measured state may have moved {moved[best, g] * 1000:.1f} mm "
                f"toward something from the nearest certified configuration (t = {tube['t'][a + best]:.3f} s), "
                f"whose clearance allows {allow[best, g] * 1000:.1f} mm before margin/2 = "
                f"{tube['half_margin'] * 1000:.1f} mm")

    # ---- the scene changed ----
    def on_scene_change(self, version: int, changed: list[str]) -> None:
        """Re-check the remaining points of every running execution; stop the robots they would now take into
        an obstacle (synchronously, before the scene service replies), and narrow the tube of the others to
        the new clearances."""
        for ex in list(self.executions.values()):
            if ex.state != "running" or ex.cancel.is_set():
                continue
            first = max(ex.index - 1, 0)
            sl = slice(first, None)
            try:
                report = self.d.check_trajectory(ex.robot, ex.names, ex.t[sl], ex.X[sl],
                                                 None if ex.V is None else ex.V[sl], None, ex.obstacles)
                if not report["collision_count"]:
                    ex.tube = self.d.robots.gate(ex.robot).tube(ex.names, ex.t, ex.X, ex.V,
                                                               self.d.gate_obstacles(ex.robot, ex.obstacles)[1])
            except Exception as e:  # noqa: BLE001 - when in doubt, stop
                ex.abort(f"scene changed (version {version}) and the remaining path could not be checked: {e}")
                continue
            if report["collision_count"]:
                c = report["collisions"][0] if report["collisions"] else {}
                hit_at = float(c.get("time", math.inf))
                p0 = float(ex.t[max(ex.index, 0)])
                _, _, p_end = self.stopping(ex, p0)
                within = " — within the stopping distance" if hit_at <= p_end else ""
                ex.abort(f"scene changed (version {version}): the remaining path collides ({c.get('a')} with "
                         f"{c.get('b')} at t = {hit_at:.3f} s){within}; stopping along the path by t = {p_end:.3f} s")

    # ---- cancel, status, shutdown ----
    def _release_finished(self) -> None:
        """Keep the last KEEP_FINISHED finished executions (caller holds the lock)."""
        done = [k for k, e in self.executions.items() if e.state != "running"]
        for k in done[: max(0, len(done) - KEEP_FINISHED)]:
            del self.executions[k]

    # ---- a new goal while it runs ----
    def _refused(self, ex, msg: dict, said: str, why: str, reason: str, report: dict | None = None) -> dict:
        """A retarget's remainder refused: the old motion goes on (or, with ``stop_if_refused``, stops with
        ``reason``); an event and the reply say why."""
        stop = bool(msg.get("stop_if_refused", False))
        if stop:
            ex.abort(f"{reason}; stop_if_refused")
        self.d.emit("execution_retarget_refused", execution=ex.id, robot=ex.robot, why=why)
        out = {"execution": ex.id, "switched": False, "why": said, "state": "aborting" if stop else "running"}
        if report is not None:
            out["check"] = report
        return out

    def _pose_joints(self, robot: str, src: dict, result, x_k: np.ndarray, v_k: np.ndarray):
        """The joints of a pose-space remainder: warm-started IK along its poses from the joints at the switch
        point (as a pose plan gets them), the first point exactly the switch point's position and velocity.
        Returns (positions, velocities, indices of the poses out of reach)."""
        poses = result.extra["poses"]
        solver = self.d.robots.ik(robot, src["frame"])
        seed = solver.robot.to_q(solver.joint_names, x_k[None, :])[0]
        Xi, Vi, ok = joint_path(solver, result.t, poses["positions"], poses["orientations"], seed)
        Xi[0], Vi[0] = x_k, v_k
        return Xi, Vi, np.nonzero(~ok)[0].tolist()

    def retarget(self, msg: dict, key: str) -> dict:
        """``executions/<id>/retarget {goal, stop_if_refused?}``: the running DMP continues from its phase toward
        ``goal``. The remainder from a switch point the daemon's expected work (plus a quarter) ahead is planned
        from the planned state there (position and velocity continuous), the whole new path is checked by the
        gate against the scene, the limits and between its points, its tube's first RETARGET_TUBE_S is built, and
        it is swapped in before the streamer reaches the switch point (the rest of the tube right after); a
        remainder the gate refuses leaves the old one running (or stops it, with ``stop_if_refused``)."""
        t_req = time.monotonic()
        eid = self.d.keys.chunk(key, 1)
        ex = self.executions.get(eid)
        if ex is None:
            raise NotFound(f"execution {eid!r} does not exist (or finished long ago)")
        if ex.state != "running" or ex.cancel.is_set():
            state = "stopping" if ex.state == "running" else ex.state
            raise Conflict(f"execution {eid!r} is {state}" + (f" ({ex.reason})" if ex.reason else "")
                           + "; only a running execution can be retargeted")
        src = ex.source
        if src is None:
            raise BadRequest("execution: its plan was sent inline; a retarget replans a stored plan of a model "
                             "(execute {plan: <plan id>})")
        model, summary = self.d.services.model(src["model"])
        if not getattr(model, "retargetable", False):
            raise BadRequest(f"execution: a {summary['learner']} model cannot continue from its phase toward a new "
                             "goal (dmp and cartesian_dmp models can)")
        pose = src.get("space") == "pose"
        if pose:
            goal = msg.get("goal")
            if not isinstance(goal, dict) or not goal or set(goal) - {"position", "orientation"}:
                raise BadRequest("goal: a cartesian_dmp execution takes a pose {position: [x, y, z], "
                                 "orientation: [x, y, z, w]} (either part may be left out)")
            goal = {k: as_array(v, f"goal.{k}", ndim=1, cols=3 if k == "position" else 4).tolist()
                    for k, v in goal.items()}
        else:
            goal = as_array(msg.get("goal"), "goal", ndim=1, cols=len(src["names"]))
        robot = self.d.robots.get(ex.robot)
        # the switch point: the first command point after what planning, checking and certifying the remainder
        # took the last time (a fresh daemon assumes RETARGET_CHECK_S), with a quarter of it (≥ 4 ms) to spare
        cost = self._retarget_cost[pose]
        lead = cost + max(0.25 * cost, RETARGET_SLACK_S)
        for _attempt in range(3):
            t_work = time.monotonic()
            now = time.monotonic() - ex.started
            with ex.lock:
                t_all, X_all, V_all, tube_all = ex.t, ex.X, ex.V, ex.tube
            k = max(int(np.searchsorted(t_all, now + lead)), src["first"], max(ex.index, 0) + 1)
            if k >= len(t_all) - 1:
                raise Conflict("goal: the movement ends before a new remainder could start; plan a new movement")
            cols = src["cols"]
            tau_k = src["t0"] + float(t_all[k] - t_all[src["first"]])
            if tau_k >= src["duration"] - src["dt"] / 2:
                raise Conflict("goal: the movement is past its duration (arriving); plan a new movement")
            v_k = V_all[k, cols] if V_all is not None else np.zeros(len(cols))
            if pose:
                # the pose DMP continues from the frame's planned pose and twist at the switch point
                p_k, o_k, lin_k, ang_k = robot.frame_state(src["names"], X_all[k, cols], v_k, src["frame"])
                start = {"position": p_k.tolist(), "orientation": o_k.tolist()}
                start_velocity = [*lin_k.tolist(), *ang_k.tolist()]
            else:
                start, start_velocity = X_all[k, cols].tolist(), v_k.tolist()
            req = PlanRequest.from_wire({"goal": goal if pose else goal.tolist(), "start": start, "dt": src["dt"],
                                         "start_velocity": start_velocity, "t0": tau_k,
                                         "duration": src["duration"], "origin": src["origin"]})
            with self.d.services.blame(summary["learner"], "plan"):
                result = model.plan(req)
            self.d.services.check_result(result, model, summary["learner"])
            n = len(result.t)
            Xr = np.tile(X_all[k], (n, 1))
            Vr = np.zeros_like(Xr)
            if pose:
                Xi, Vi, unreachable = self._pose_joints(ex.robot, src, result, X_all[k, cols], v_k)
                if unreachable:
                    why = (f"pose {unreachable[0]} of the new remainder (t = {float(t_all[k] + result.t[unreachable[0]] - result.t[0]):.3f} s "
                           f"of the execution) is out of reach of {src['frame']!r}")
                    return self._refused(ex, msg, f"refused: {why}", why, f"retarget refused: {why}")
                Xr[:, cols], Vr[:, cols] = Xi, Vi
            else:
                Xr[:, cols] = result.positions
                Vr[:, cols] = result.velocities
            t_new = np.concatenate([t_all[:k], t_all[k] + (result.t - result.t[0])])
            X_new = np.vstack([X_all[:k], Xr])
            V_new = np.vstack([V_all[:k] if V_all is not None else np.zeros((k, Xr.shape[1])), Vr])
            X_new = robot.unwrap(ex.names, X_new, near=X_all[k])
            j0 = max(ex.index, 0)
            obstacles = ex.obstacles
            # from the last point sent on: velocity and acceleration limits between the points come from the
            # interpolation the robot follows (Hermite with these velocities), as for any checked plan
            report = self.d.check_trajectory(ex.robot, ex.names, t_new[j0:] - t_new[j0], X_new[j0:], V_new[j0:],
                                             None, obstacles, start_velocity=V_new[j0])
            if not report["ok"]:
                ff = report["first_failure"]
                why = f"{ff['kind']} at t = {float(t_new[j0] + ff['time']):.3f} s of the execution"
                return self._refused(ex, msg, f"refused by the safety gate: {why}", why,
                                     f"retarget refused by the safety gate ({why})", report)
            # certified from where the watch may still look (the tracking lag back from the last point sent) on;
            # the executed past needs no tube. Before the swap, from the switch point's segment to RETARGET_TUBE_S
            # past it, the old tube's samples before it kept (the path is the same there); the rest right after
            # the swap (_finish_tube), long before the streamer gets there
            s0 = max(0, int(np.searchsorted(t_new, t_new[j0] - self.opts["tracking_lag"])) - 3)
            s1 = min(len(t_new), int(np.searchsorted(t_new, t_new[k] + RETARGET_TUBE_S)) + 2)
            near = k - 1 if tube_all is not None and tube_all["t"][-1] >= t_all[k - 1] else s0
            if near == s0:
                levels, spans = TUBE_LEVELS, True
            else:
                # a short stretch that starts where the old path was certified: each sample on its own, from the
                # widest level the old tube had around the switch point down (most pass at the first)
                i = int(np.searchsorted(tube_all["t"], t_all[k]))
                e_star = float(tube_all["extra"][max(i - 4, 0):i + 4].max(initial=0.0))
                levels, spans = tuple(e for e in TUBE_LEVELS if e <= e_star) or TUBE_LEVELS[:1], False
            tube = self.d.robots.gate(ex.robot).tube(ex.names, t_new[near:s1], X_new[near:s1], V_new[near:s1],
                                                     self.d.gate_obstacles(ex.robot, obstacles)[1], levels,
                                                     moving_start=near > 0, spans=spans)
            work = time.monotonic() - t_work
            self._retarget_cost[pose] = 0.5 * self._retarget_cost[pose] + 0.5 * work
            with ex.lock:
                # a scene change after the check would have been judged against the old remainder, and another
                # retarget's swap meanwhile changed the path this one continues: plan and check again
                fresh = report["scene_version"] == self.d.scene.version and ex.X is X_all
                if fresh and near != s0:
                    fresh = (ex.tube is not None and ex.tube["t"][-1] >= t_all[k - 1]
                             and ex.tube["groups"].shape == tube["groups"].shape)
                    tube = splice(ex.tube, tube) if fresh else tube
                if ex.index < k and ex.state == "running" and fresh:
                    ex.t, ex.X, ex.V, ex.tube = t_new, X_new, V_new, tube
                    ex.retargets += 1
                    swapped = True
                else:
                    swapped = False
            if swapped:
                if s1 < len(t_new):
                    self._later(ex, s0, report["scene_version"])
                latency = float(ex.started + t_new[k] - t_req)
                self.d.emit("execution_retargeted", execution=ex.id, robot=ex.robot, index=k, t=float(t_new[k]),
                            goal=goal if pose else goal.tolist())
                self.d.viz.retarget(ex.id, ex.robot, ex.names, t_all, X_all, t_new, X_new, k)
                return {"execution": ex.id, "switched": True, "index": int(k), "t": float(t_new[k]),
                        "latency": latency, "work": work, "points": int(len(t_new)), "duration": float(t_new[-1]),
                        "check": report, "state": "running"}
            if ex.state != "running":
                raise Conflict(f"execution {eid!r} ended while the new remainder was checked")
            if fresh:                 # the work took longer than the lead: switch later, past what it took
                lead = max(2 * lead, work + max(0.25 * work, RETARGET_SLACK_S))
                self._retarget_cost[pose] = max(self._retarget_cost[pose], work)
        raise Conflict("goal: the streamer passed the switch point three times while the remainder was checked; "
                       "send the goal again")

    def _later(self, ex: Execution, s0: int, version: int) -> None:
        """Finish a remainder's tube on the executor's tube thread (starting a thread on the reply path waits
        for it to run: ~3 ms under load)."""
        self._tubes.put((ex, s0, version))
        with self._lock:
            if self._tube_thread is None:
                def work() -> None:
                    while True:
                        job = self._tubes.get()
                        if job is None:
                            return
                        self._finish_tube(*job)
                self._tube_thread = threading.Thread(target=work, name="motiond-tubes", daemon=True)
                self._tube_thread.start()

    def _finish_tube(self, ex: Execution, s0: int, version: int) -> None:
        """The certified tube of a swapped-in remainder from sample ``s0`` to its end (the swap certified its
        first RETARGET_TUBE_S). It replaces the partial one unless another retarget swapped again; a scene change
        meanwhile certifies it again against the new scene. A failure stops the robot."""
        with ex.lock:
            t_mine, X_mine, V_mine = ex.t, ex.X, ex.V
        try:
            while ex.state == "running" and ex.X is X_mine:
                t, X, V = t_mine[s0:], X_mine[s0:], None if V_mine is None else V_mine[s0:]
                tube = self.d.robots.gate(ex.robot).tube(ex.names, t, X, V,
                                                         self.d.gate_obstacles(ex.robot, ex.obstacles)[1],
                                                         moving_start=s0 > 0)
                with ex.lock:
                    if ex.X is not X_mine:
                        return
                    if self.d.scene.version == version:
                        ex.tube = tube
                        return
                version = self.d.scene.version
        except Exception as e:  # noqa: BLE001 - when in doubt, stop
            log.exception("the tube of %s's new remainder", ex.id)
            ex.abort(f"the certified tube of the new remainder could not be built: {type(e).__name__}: {e}")

    def _follow_goals(self, ex: Execution) -> None:
        """``<ns>/executions/<id>/goal`` (a topic, ``{goal}``, e.g. a tracked target at up to 50 Hz): each new goal
        retargets the execution; goals that arrive while one is being switched to are coalesced (the latest
        wins). Refusals and errors are events (``execution_retarget_refused``), never a stop."""
        key = self.d.keys.execution(ex.id) + "/goal"
        latest: dict = {}
        wake = threading.Event()

        def on_goal(payload: bytes, k: str) -> None:
            try:
                msg = codec.unpack(payload, 1 << 16)
            except Exception:  # noqa: BLE001 - not a goal message
                return
            if isinstance(msg, dict) and "goal" in msg:
                latest["msg"] = msg
                wake.set()
        sub = self.d.bus.subscribe(key, on_goal, direct=True)

        def follow() -> None:
            try:
                while ex.state == "running" and not ex.cancel.is_set():
                    if not wake.wait(0.05):
                        continue
                    wake.clear()
                    msg = latest.pop("msg", None)
                    if msg is None:
                        continue
                    try:
                        self.retarget({"goal": msg["goal"]}, self.d.keys.execution(ex.id) + "/retarget")
                    except Exception as e:  # noqa: BLE001 - a bad goal on a topic: said, the motion goes on
                        self.d.emit("execution_retarget_refused", execution=ex.id, robot=ex.robot,
                                    why=f"{type(e).__name__}: {getattr(e, 'message', e)}")
            finally:
                try:
                    self.d.bus.unsubscribe(sub)
                except Exception:  # noqa: BLE001 - the bus is closing
                    pass
        threading.Thread(target=follow, name=f"goals-{ex.id}", daemon=True).start()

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
        self._tubes.put(None)
        for ex in list(self.executions.values()):
            if ex.state == "running":
                ex.abort("the daemon is stopping")
        for ex in list(self.executions.values()):
            if ex.thread is not None:
                ex.thread.join(timeout=2)
