"""A simulator: it is at once wherever the last command point said (no interpolation, no dynamics)."""
import numpy as np

from daemon import hookimpl
from daemon.simulator import Simulator


class EchoSimulator(Simulator):
    name = "echo"

    def __init__(self, context, robot: str, rate: float = 50.0):
        super().__init__(context, robot, rate)
        self.names = self.robot.joint_names
        self.q = self.robot.default_values()

    def command(self, msg: dict) -> None:          # {execution, t, names, positions, ...} or {stop: true}
        for name, p in zip(msg.get("names") or [], msg.get("positions") or []):
            if name in self.names:
                self.q[self.names.index(name)] = float(p)

    def step(self, dt: float) -> None:
        pass

    def joint_state(self) -> dict:
        return {"names": self.names, "positions": self.q.copy(), "velocities": np.zeros_like(self.q)}

    def set_state(self, names, positions) -> None:
        with self.lock:
            self.command({"names": names, "positions": positions})


@hookimpl
def register_simulators(register):
    register(EchoSimulator, name="echo")
