"""Hold drift of the MuJoCo controller: random in-limit configurations held at rest for 2 s (shared by the bench
and the test)."""

from __future__ import annotations

import numpy as np


def free_configurations(robot, n: int, seed: int = 0, margin: float = 0.0) -> np.ndarray:
    """``n`` random interface configurations within the limits and free of self-collision (the gate's pairs)."""
    import pinocchio as pin
    gd = pin.GeometryData(robot.geom)
    for req in gd.collisionRequests:
        req.security_margin = margin
    data = robot.model.createData()
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in robot.joints])
    hi = np.array([j.upper for j in robot.joints])
    out = []
    while len(out) < n:
        x = lo + rng.random(len(lo)) * (hi - lo)
        if not pin.computeCollisions(robot.model, data, robot.geom, gd, robot.to_q(robot.joint_names, x[None])[0], True):
            out.append(x)
    return np.array(out)


def hold_drift(world, configs: np.ndarray, seconds: float = 2.0) -> np.ndarray:
    """Largest joint drift [rad] of each configuration held at rest by the world's controller for ``seconds``."""
    steps = int(round(seconds / world.model.opt.timestep))
    zero = np.zeros(len(world.names))
    out = np.empty(len(configs))
    for i, x in enumerate(configs):
        d = world.new_data(x)
        worst = 0.0
        for _ in range(steps):
            world.control_step(d, x, zero)
            worst = max(worst, float(np.abs(d.qpos[world.qadr] - x).max()))
        out[i] = worst
    return out
