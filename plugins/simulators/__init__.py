"""The ``kinematic`` simulator: a robot that is exactly where its command path says.

It holds a joint state, follows the points the daemon sends on
``<ns>/robots/<robot>/command`` under the interpolation contract (straight lines
without velocities, cubic Hermite curves with them; slowed down along the same path
rather than exceed a velocity limit), and publishes ``<ns>/robots/<robot>/joint_states``
at ``rate`` Hz (default 50, up to 1 kHz). Nothing has mass and nothing touches: it is
what the daemon executes on when no real robot or physics simulator is present.
See ``daemon/simulator.py`` for the contract.
"""

from __future__ import annotations

import numpy as np

from daemon import hookimpl
from daemon.simulator import Follower, Simulator


class KinematicSimulator(Simulator):
    name = "kinematic"

    def __init__(self, context, robot: str, rate: float = 50.0):
        super().__init__(context, robot, rate)
        self.names = self.robot.joint_names
        self.follower = Follower(self.names, self.robot.default_values(),
                                 np.array([j.velocity for j in self.robot.joints]))

    def command(self, msg: dict) -> None:
        self.follower.command(msg)

    def step(self, dt: float) -> None:
        self.follower.advance(dt)

    def joint_state(self) -> dict:
        f = self.follower
        return {"names": self.names, "positions": f.q.copy(), "velocities": f.v.copy()}

    def set_state(self, names, positions) -> None:
        with self.lock:
            self.follower.hold(names, positions)

    def rollout(self, names: list[str], t, X, V=None, start=None, obstacles: list | None = None,
                settle: float = 0.0) -> dict:
        """A plan as this simulator would follow it, at once and without topics: exactly the command
        points (the interpolation between them is the gate's business); no contacts, no efforts."""
        X = np.asarray(X, dtype=float)
        t = np.asarray(t, dtype=float)
        V = np.gradient(X, t, axis=0) if V is None and len(t) > 1 else (np.zeros_like(X) if V is None else V)
        return {"names": list(names), "t": t, "positions": X, "velocities": np.asarray(V, dtype=float),
                "efforts": np.zeros_like(X), "contacts": []}


def _mujoco(context, robot: str, rate: float = 50.0):
    """MuJoCo is imported only when a robot is simulated with it."""
    from .mujoco_sim import MujocoSimulator
    return MujocoSimulator(context, robot, rate)


@hookimpl
def register_simulators(register):
    register(KinematicSimulator, name="kinematic")
    register(_mujoco, name="mujoco")
