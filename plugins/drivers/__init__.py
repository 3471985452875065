"""Built-in robot drivers: ``ros2`` (a ros2_control robot over rmw_zenoh, :mod:`plugins.drivers.ros2`)."""

from daemon import hookimpl


@hookimpl
def register_drivers(register):
    from .ros2 import Ros2Driver
    register(Ros2Driver, name="ros2")
