"""A robot: a two-link planar arm from its own URDF (next to this file), with its collision model."""
from pathlib import Path

import pinocchio as pin

from daemon import hookimpl
from daemon.robot import Robot

URDF = Path(__file__).with_name("planar.urdf")


def planar(name: str, config: dict) -> Robot:
    model, collision, _visual = pin.buildModelsFromUrdf(str(URDF))
    collision.addAllCollisionPairs()
    for a, b in [("base_0", "upper_0"), ("upper_0", "fore_0")]:      # neighbours always touch
        collision.removeCollisionPair(pin.CollisionPair(collision.getGeometryId(a), collision.getGeometryId(b)))
    return Robot(name, model, collision, end_effector="tip", urdf=URDF, has_srdf=True,
                 default_acceleration=float(config.get("acceleration", 10.0)),
                 description="two-link planar arm (motiond examples)")


@hookimpl
def register_robots(register):
    register(planar, name="planar")
