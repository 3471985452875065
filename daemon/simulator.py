"""The simulator contract: a robot in software that follows commands and reports its joint states.

``--simulate panda:<kind>`` (or ``simulate = ["panda:<kind>"]`` in the TOML) makes
``cls(context, robot, rate=<Hz>)`` with a :class:`daemon.context.PluginContext` and the
robot's name, then calls ``start()``; ``stop()`` at shutdown. In between a simulator

* follows the command points the executor publishes on ``<ns>/robots/<robot>/command``:
  ``{execution, t [s from the start], names, positions [rad|m], velocities?, interpolation, replace?}``,
  or ``{stop: true}`` (hold where you are). It moves from where it is to each point in
  the time since the point before it (a point that arrives before the segment it follows has ended waits for
  it: points go out ``execution.lead`` early; ``replace: true`` starts at once from where it is), along the
  **interpolation contract**: a straight
  line in joint space without velocities (``linear``), the cubic Hermite curve through
  both positions and velocities with them (``hermite``). That curve is what the safety
  gate checked; a simulator that cuts corners leaves the checked path.
* publishes ``{t [s, wall clock], names, positions, velocities, efforts?}`` on
  ``<ns>/robots/<robot>/joint_states`` at ``rate`` Hz. The executor watches these:
  states older than 0.1 s or a tracking error over 0.1 rad stop the execution.
* offers ``state()`` → ``{names, positions, velocities}`` and ``set_state(names, positions)``
  (teleport, at rest), used by tests and the demo.

:class:`Simulator` does the loop, the subscription and the publishing; a subclass writes
``step(dt)`` (advance the world by the dt seconds that passed since the last step: about 1/rate, at most
``MAX_STEP`` periods) and uses :class:`Follower` for the path. A state is stamped with the moment it holds.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from . import handoff


class Follower:
    """The reference a robot follows under the interpolation contract, one command point at a time.

    ``command(msg)`` starts a segment from the current reference to the point; ``advance(dt)``
    moves the reference along it (never faster than ``vmax`` per joint: a segment that would be
    is slowed down along the same path) and returns (q, v). A point with no predecessor of the
    same execution (a bare ``{names, positions}``) is reached along a straight line at ``vmax``.

    A point of the same execution that arrives while a segment is still being followed waits for it
    to end (at most ``MAX_PENDING`` wait), and its segment then starts from the end of that one, in
    the same step: the executor sends the points ahead of their time (``execution.lead`` and
    ``execution.lookahead``), so a command stream a few milliseconds late no longer leaves the robot
    holding still between two segments (stop-and-go: MuJoCo's panda reached 7× its acceleration limits
    on 20 of 20 reaches).
    """

    MAX_PENDING = 1024     # points queued behind the segment being followed (execution.lookahead of 1 kHz points)

    def __init__(self, names: list[str], q0: np.ndarray, vmax: np.ndarray):
        self.names = list(names)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.q = np.array(q0, dtype=float)
        self.v = np.zeros_like(self.q)
        vmax = np.asarray(vmax, dtype=float)
        self.vmax = np.where(np.isfinite(vmax) & (vmax > 0), vmax, 1.0)
        self.segment = None          # [q0, v0, q1, v1 or None, duration, s]
        self.last_point = None       # (execution, t) of the last command point received
        self.pending: list = []      # (q1, v1 or None, duration) of points waiting for the segment to end
        self.starved = 0             # points of an execution that came after the segment before had ended: the
                                     #   reference held still between them (stop-and-go; a late command stream)

    @property
    def moving(self) -> bool:
        return self.segment is not None

    def hold(self, names=None, positions=None) -> None:
        """Stop where the reference is (or jump to ``positions`` of ``names``), at rest."""
        for n, p in zip(names or [], positions or []):
            self.q[self.index[n]] = p
        self.v[:] = 0
        self.segment, self.last_point = None, None
        self.pending = []

    def command(self, msg: dict) -> None:
        if msg.get("stop"):
            self.hold()
            return
        target, vel = self.q.copy(), None
        names = msg.get("names") or []
        positions = msg.get("positions")
        for n, p in zip(names, [] if positions is None else positions):
            i = self.index.get(n)
            if i is not None:
                target[i] = float(p)
        if msg.get("velocities") is not None:
            vel = np.zeros_like(self.q)
            for n, v in zip(names, msg["velocities"]):
                i = self.index.get(n)
                if i is not None:
                    vel[i] = float(v)
        prev, t = self.last_point, msg.get("t")
        follows = (prev is not None and prev[0] == msg.get("execution") and isinstance(t, (int, float))
                   and t > prev[1])
        self.last_point = (msg.get("execution"), float(t)) if isinstance(t, (int, float)) else None
        if follows:
            duration = float(t - prev[1])
            if self.segment is None and not msg.get("replace"):
                self.starved += 1
            if msg.get("replace"):         # a brake from where the reference is: it takes over at once
                self.pending = []
            elif self.segment is not None and len(self.pending) < self.MAX_PENDING:
                self.pending.append((target, vel, max(duration, 1e-6)))     # after the segment being followed
                return
        else:
            duration = float(np.max(np.abs(target - self.q) / self.vmax)) if len(self.q) else 0.0
            vel = None if prev is None else vel
            self.pending = []
        self.segment = [self.q.copy(), self.v.copy() if vel is not None else None, target, vel,
                        max(duration, 1e-6), 0.0]

    def _next(self, seg) -> None:
        """The next pending point's segment, from the end of ``seg`` (its end velocity: continuous)."""
        q1, v1, T = self.pending.pop(0)
        end_v = seg[3] if seg[3] is not None else None
        self.segment = [seg[2].copy(), None if v1 is None or end_v is None else end_v.copy(), q1, v1, T, 0.0]

    @staticmethod
    def _at(seg, s: float) -> np.ndarray:
        q0, v0, q1, v1, T, _ = seg
        if v1 is None or v0 is None:
            return q0 + s * (q1 - q0)
        s2, s3 = s * s, s * s * s
        return (2 * s3 - 3 * s2 + 1) * q0 + (s3 - 2 * s2 + s) * T * v0 + (-2 * s3 + 3 * s2) * q1 + (s3 - s2) * T * v1

    def advance(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        seg = self.segment
        if seg is None:
            self.v[:] = 0
            return self.q, self.v
        left, q_new = dt, self.q
        while True:
            s0 = seg[5]
            s1 = min(1.0, s0 + left / seg[4])
            q_new = self._at(seg, s1)
            over = float(np.max(np.abs(q_new - self.q) / (self.vmax * dt))) if len(self.q) else 0.0
            if over > 1.0 + 1e-9:        # slow down along the same path, never faster than the limits
                s1 = s0 + (s1 - s0) / over
                q_new = self._at(seg, s1)
                left = 0.0
            else:
                left -= (s1 - s0) * seg[4]
            seg[5] = s1
            if s1 < 1.0:
                break
            if not self.pending:
                self.segment = None
                break
            self._next(seg)                # the next point waited for this segment: it takes the rest of the step
            seg = self.segment
            if left <= 1e-12:
                break
        self.v = (q_new - self.q) / dt
        self.q = q_new
        return self.q, self.v

    def advance_many(self, dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` calls of :meth:`advance` at once: the references and their velocities after each step, (n, k)
        each, bit for bit what the calls return (the phase accumulates as they add it up). Vectorised while
        the segment keeps within the limits at its own pace (a rollout's case) and no point waits for it;
        step by step otherwise."""
        seg = self.segment
        if seg is None or n < 1:
            return np.tile(self.q, (max(n, 0), 1)), np.zeros((max(n, 0), len(self.q)))
        if self.pending:
            out = [tuple(x.copy() for x in self.advance(dt)) for _ in range(n)]
            return np.array([q for q, _ in out]), np.array([v for _, v in out])
        steps = np.full(n + 1, dt / seg[4])
        steps[0] = seg[5]
        s = np.minimum(np.cumsum(steps)[1:], 1.0)[:, None]
        Q = self._at(seg, s)                 # the same operations on a column of phases as on one
        D = np.diff(Q, axis=0, prepend=self.q[None])
        if len(self.q) and float((np.abs(D) / (self.vmax * dt)).max()) > 1.0 + 1e-9:
            out = [tuple(x.copy() for x in self.advance(dt)) for _ in range(n)]
            return np.array([q for q, _ in out]), np.array([v for _, v in out])
        V = D / dt
        self.q, self.v = Q[-1].copy(), V[-1].copy()
        seg[5] = float(s[-1, 0])
        if seg[5] >= 1.0:
            self.segment = None
        return Q, V


def malformed_state(s) -> str | None:
    """Why a simulator's ``joint_state()`` cannot be published, or None: a dict with ``names`` (strings) and
    ``positions`` / ``velocities`` (``efforts`` optional) of finite numbers, one per name."""
    if not isinstance(s, dict):
        return f"expected a dict, got {type(s).__name__}"
    names = s.get("names")
    if not isinstance(names, (list, tuple)) or not names or not all(isinstance(n, str) for n in names):
        return "names: expected a non-empty list of joint names"
    for field in ("positions", "velocities", "efforts"):
        if field not in s or (field == "efforts" and s[field] is None):
            if field == "efforts":
                continue
            return f"{field}: missing"
        try:
            v = np.asarray(s[field], dtype=float)
        except (TypeError, ValueError):
            return f"{field}: not numbers"
        if v.shape != (len(names),):
            return f"{field}: {v.shape[0] if v.ndim == 1 else v.shape} values for {len(names)} names"
        if not np.all(np.isfinite(v)):
            return f"{field}: not finite"
    return None


MAX_STEP = 5        # the most periods one step of the loop moves the robot by


class Simulator:
    """Base class: a thread that calls ``step(dt)`` at ``rate`` Hz and publishes ``joint_state()``.

    Subclasses implement ``command(msg)`` (a command point arrived), ``step(dt)`` and
    ``joint_state()`` → ``{names, positions, velocities, efforts?}`` (lists or arrays), and
    may override ``state``/``set_state``. All four run under ``self.lock``.
    """

    name = "simulator"

    def __init__(self, context, robot: str, rate: float = 50.0):
        self.context = context
        self.robot_name = robot
        self.robot = context.robot(robot)
        self.rate = float(rate)
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sim-{robot}", daemon=True)
        self._sub = None
        self.failed: str | None = None     # why the loop stopped, if a step raised (info, execute say so)
        self.malformed = 0                 # joint states dropped because they were not {names, positions, velocities}
        self._warned = -math.inf

    # ---- what a subclass writes ----
    def command(self, msg: dict) -> None:
        raise NotImplementedError

    def step(self, dt: float) -> None:
        raise NotImplementedError

    def joint_state(self) -> dict:
        raise NotImplementedError

    def set_state(self, names, positions) -> None:
        raise NotImplementedError

    def state(self) -> dict:
        with self.lock:
            s = self.joint_state()
        return {"names": list(s["names"]), "positions": np.array(s["positions"], dtype=float),
                "velocities": np.array(s["velocities"], dtype=float)}

    # ---- the loop ----
    def start(self) -> None:
        self._sub = self.context.subscribe(self.context.keys.command(self.robot_name), self._on_command)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        if self._sub is not None:
            try:
                self.context.unsubscribe(self._sub)
            except Exception:  # noqa: BLE001 - the bus is closing
                pass
            self._sub = None

    def _on_command(self, msg: dict, key: str) -> None:
        with self.lock:
            self.command(msg)

    def _run(self) -> None:
        try:
            self._steps()
        finally:
            handoff.release()

    def _steps(self) -> None:
        dt = 1.0 / self.rate
        key = self.context.keys.joint_states(self.robot_name)
        next_t = time.monotonic()
        last = time.time()
        while not self._stop.is_set():
            try:
                with self.lock:
                    # the robot moves by the time that passed (a stall of up to MAX_STEP periods is caught up; a
                    # longer one loses the rest): a loop held up by the machine, then woken early for the next
                    # period, published a full period's motion a few milliseconds after the last stamp — twice
                    # the velocity limit by the stamps — and fell behind the clock whenever it was late. The
                    # motion and its stamp come from one reading of the clock: a thread preempted between a
                    # monotonic reading and a wall-clock one stamped 10 ms of motion 8 ms after the last state
                    # (1.23 x the velocity limit by the stamps, beside four busy test workers). A wall clock set
                    # back moves nothing for a step; set forward, at most MAX_STEP periods.
                    stamp = time.time()
                    self.step(min(max(stamp - last, 0.0), MAX_STEP * dt))
                    last = stamp
                    s = self.joint_state()
            except Exception as e:  # noqa: BLE001 - a simulator that fails is marked failed, once, by name
                self.failed = f"{type(e).__name__}: {e}"
                self.context.log.exception("simulator %r of robot %r failed and stopped", self.name, self.robot_name)
                return
            why = malformed_state(s)
            if why is not None:              # dropped, never published as-is: a rate-limited warning names it
                self.malformed += 1
                now = time.monotonic()
                if now - self._warned > 10.0:
                    self._warned = now
                    self.context.log.warning("simulator %r of robot %r gave a malformed joint state (%s); dropped "
                                             "(%d so far)", self.name, self.robot_name, why, self.malformed)
                msg = None
            else:
                msg = {"t": stamp, **{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in s.items()}}
            try:
                if msg is not None:
                    self.context.publish(key, msg)
            except Exception:  # noqa: BLE001 - the bus is closing
                return
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                handoff.wait(self._stop, delay)      # request work hands it the GIL on time
            else:
                next_t = time.monotonic()
