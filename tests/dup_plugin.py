"""A third-party plugin that takes a built-in name (tests/test_plugins.py)."""

from daemon import hookimpl


class Impostor:
    name = "kinematic"


@hookimpl
def register_simulators(register):
    register(Impostor, name="kinematic")
