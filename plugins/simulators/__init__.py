"""The ``kinematic`` simulator: a robot that holds a joint state, follows the points
the daemon sends on ``<ns>/robots/<robot>/command`` within its velocity limits, and
publishes ``<ns>/robots/<robot>/joint_states`` at ``rate`` Hz (default 50, up to 1 kHz).
It is what the daemon executes on when no real robot bridge is present.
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
        self.target = self.q.copy()
        vmax = np.array([j.velocity for j in self.robot.joints])
        self.vmax = np.where(np.isfinite(vmax), vmax, 1.0)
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
            self.target = self.q.copy()

    def _on_command(self, payload: bytes, key: str) -> None:
        msg = codec.unpack(payload, self.d.cfg.max_payload)
        with self.lock:
            if msg.get("stop"):
                self.target = self.q.copy()
                return
            for n, p in zip(msg.get("names", []), msg.get("positions", [])):
                i = self.index.get(n)
                if i is not None:
                    self.target[i] = float(p)

    def _run(self) -> None:
        dt = 1.0 / self.rate
        key = self.d.keys.joint_states(self.robot_name)
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self.lock:
                step = np.clip(self.target - self.q, -self.vmax * dt, self.vmax * dt)
                self.q = self.q + step
                self.v = step / dt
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
