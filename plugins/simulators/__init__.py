"""The ``kinematic`` simulator: a robot that holds a joint state, follows the points
the daemon sends on ``<ns>/robots/<robot>/command``, and publishes
``<ns>/robots/<robot>/joint_states`` at ``rate`` Hz (default 50, up to 1 kHz).
It is what the daemon executes on when no real robot bridge is present.

It follows the interpolation contract of the protocol (``daemon/safety.py``): each
command point starts a segment from where the simulator is to the point, traversed
in the time between the point and the one before it — along a straight line in joint
space without velocities, along the cubic Hermite curve with them. A point with no
predecessor (a bare ``{names, positions}`` command) is reached along a straight line at
the velocity limits. Joint steps never exceed the velocity limits: when a segment
would, it is slowed down along the same path. ``{stop: true}`` holds the current state.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from daemon import codec, hookimpl


class KinematicSimulator:
    name = "kinematic"

    def __init__(self, daemon, robot: str, rate: float = 50.0):
        self.d = daemon
        self.robot_name = robot
        self.robot = daemon.robots.get(robot)
        self.rate = float(rate)
        self.names = self.robot.joint_names
        self.index = {n: i for i, n in enumerate(self.names)}
        self.q = self.robot.default_values().copy()
        self.v = np.zeros_like(self.q)
        vmax = np.array([j.velocity for j in self.robot.joints])
        self.vmax = np.where(np.isfinite(vmax), vmax, 1.0)
        self.segment = None          # (q0, v0, q1, v1 or None, duration, s)
        self.last_point = None       # (execution, t) of the previous command point
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sim-{robot}", daemon=True)
        self._sub = None

    def start(self) -> None:
        self._sub = self.d.bus.subscribe(self.d.keys.command(self.robot_name), self._on_command)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)

    def state(self) -> dict:
        with self.lock:
            return {"names": list(self.names), "positions": self.q.copy(), "velocities": self.v.copy()}

    def set_state(self, names, positions) -> None:
        with self.lock:
            for n, p in zip(names, positions):
                self.q[self.index[n]] = p
            self.v[:] = 0
            self.segment = None

    def _on_command(self, payload: bytes, key: str) -> None:
        msg = codec.unpack(payload, self.d.cfg.max_payload)
        with self.lock:
            if msg.get("stop"):
                self.segment, self.last_point = None, None
                self.v[:] = 0
                return
            target, vel = self.q.copy(), None
            for n, p in zip(msg.get("names", []), msg.get("positions", [])):
                i = self.index.get(n)
                if i is not None:
                    target[i] = float(p)
            if msg.get("velocities") is not None:
                vel = np.zeros_like(self.q)
                for n, v in zip(msg.get("names", []), msg["velocities"]):
                    i = self.index.get(n)
                    if i is not None:
                        vel[i] = float(v)
            prev, t = self.last_point, msg.get("t")
            if prev is not None and prev[0] == msg.get("execution") and isinstance(t, (int, float)) and t > prev[1]:
                duration = float(t - prev[1])
            else:
                duration = float(np.max(np.abs(target - self.q) / self.vmax)) if len(self.q) else 0.0
                vel = None if prev is None else vel
            self.last_point = (msg.get("execution"), float(t)) if isinstance(t, (int, float)) else None
            self.segment = [self.q.copy(), self.v.copy() if vel is not None else None, target, vel,
                            max(duration, 1e-6), 0.0]

    def _at(self, seg, s: float) -> np.ndarray:
        q0, v0, q1, v1, T, _ = seg
        if v1 is None or v0 is None:
            return q0 + s * (q1 - q0)
        s2, s3 = s * s, s * s * s
        return (2 * s3 - 3 * s2 + 1) * q0 + (s3 - 2 * s2 + s) * T * v0 + (-2 * s3 + 3 * s2) * q1 + (s3 - s2) * T * v1

    def _advance(self, dt: float) -> None:
        seg = self.segment
        if seg is None:
            self.v[:] = 0
            return
        s0 = seg[5]
        s1 = min(1.0, s0 + dt / seg[4])
        q_new = self._at(seg, s1)
        over = float(np.max(np.abs(q_new - self.q) / (self.vmax * dt))) if len(self.q) else 0.0
        if over > 1.0 + 1e-9:        # slow down along the same path, never faster than the limits
            s1 = s0 + (s1 - s0) / over
            q_new = self._at(seg, s1)
        self.v = (q_new - self.q) / dt
        self.q = q_new
        seg[5] = s1
        if s1 >= 1.0:
            self.segment = None

    def _run(self) -> None:
        dt = 1.0 / self.rate
        key = self.d.keys.joint_states(self.robot_name)
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self.lock:
                self._advance(dt)
                msg = {"t": time.time(), "names": self.names, "positions": self.q.tolist(),
                       "velocities": self.v.tolist()}
            try:
                self.d.bus.publish(key, codec.pack(msg))
            except Exception:  # noqa: BLE001 - the bus is closing
                return
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()


@hookimpl
def register_simulators(register):
    register(KinematicSimulator, name="kinematic")
