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


@hookimpl
def register_simulators(register):
    register(KinematicSimulator, name="kinematic")
