"""The exact check of one measured state: what the watch asks when the tube's bound says a state may be too close.

The tube (:mod:`.tube`) bounds how far a measured configuration may be from a certified sample by lever arms —
an upper bound on the relative motion of every pair of geometries, which a deviation of a few joints at once
overestimates (on the MuJoCo panda 0.011–0.017 rad off the path read as 10–15 mm toward something, and 16 of 30
executions near a ball were stopped while the oracle measured 10–65 mm of clearance). The probe answers the
question itself for that one state: is every collision pair at least margin/2 apart (coal, the gate's geometry:
the robot's hulls, the config's, the scene's and the request's obstacles)? That is the guarantee the tube gives a
measured state, so the watch may take either. It owns its geometry data (built once, when the execution is
admitted): the watch never waits on the gate's lock, which request work holds."""

from __future__ import annotations

import pinocchio as pin


class ClearanceProbe:
    def __init__(self, robot, geom, half_margin: float):
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        self.geom = geom
        self.gdata = pin.GeometryData(geom)
        for req in self.gdata.collisionRequests:
            req.security_margin = half_margin
        self.half_margin = half_margin
        self.calls = 0

    def clear(self, names: list[str], x) -> bool:
        """Whether the configuration ``x`` of joints ``names`` (the others at their defaults, as the gate takes
        them) keeps margin/2 from everything."""
        self.calls += 1
        q = self.robot.to_q(names, x[None, :])[0]
        return not pin.computeCollisions(self.model, self.data, self.geom, self.gdata, q, True)
