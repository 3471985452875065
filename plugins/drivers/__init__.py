"""Built-in robot drivers: ``ros2`` (a ros2_control robot over rmw_zenoh, :mod:`plugins.drivers.ros2`) and
``ros2_publish`` (a robot's joint states on a ROS 2 graph, for RViz: a mirror that commands nothing)."""

from daemon import hookimpl


@hookimpl
def register_drivers(register):
    from .ros2 import Ros2Driver, Ros2StatePublisher
    register(Ros2Driver, name="ros2")
    register(Ros2StatePublisher, name="ros2_publish")
