"""Joint-state sources: the latest measured state of every robot, per joint and with its age, and the
conflicts of two publishers of one robot."""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from .. import codec
from .options import CONFLICT_WINDOW, JUMP_SLACK, MAX_STATE_JOINTS
from .retargeting import log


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
        at = self.conflict_at.get(robot)        # one read of a dict: the watch takes no lock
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
            joints = self._latest.get(robot, {})
            if robot not in self.local and self._jumped(robot, joints, values):
                self.conflicts[robot] = self.conflicts.get(robot, 0) + 1
                self.conflict_at[robot] = now
                if self.conflicts[robot] in (1, 10, 100, 1000):
                    log.warning("joint states of %r jumped beyond its velocity limits (%d times): two publishers on "
                                "its key? executions on it are refused and stopped", robot, self.conflicts[robot])
            if len(joints) + len(values) > MAX_STATE_JOINTS:      # a flood of new names cannot grow the table
                values = {n: v for n, v in values.items() if n in joints}
            # a new table, never one changed in place: the watch reads it without the lock (a state's writer
            # that held the lock while it waited for the GIL held up the command stream behind it)
            self._latest[robot] = {**joints, **values}

    def latest(self, robot: str, names: list[str]) -> tuple[np.ndarray | None, float]:
        """Measured values of ``names`` (NaN for joints never measured) and the age [s] of the oldest measured
        one; (None, inf) if none."""
        q, _, age = self.measured(robot, names)
        return q, age

    def measured(self, robot: str, names: list[str]):
        """(positions, velocities (NaN where not reported), age of the oldest measured joint [s]) of ``names``."""
        entry = self._latest.get(robot)        # one consistent table (replaced whole by _take): no lock
        if not entry:
            return None, None, math.inf
        rows = [entry.get(n) for n in names]
        now = time.monotonic()
        q = np.array([r[0] if r else math.nan for r in rows])
        v = np.array([r[1] if r else math.nan for r in rows])
        ats = [r[2] for r in rows if r]
        return q, v, (now - min(ats)) if ats else math.inf
