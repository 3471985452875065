"""The motiond plugin contract — read it like a table of contents.

A plugin is a module (or object) with functions marked ``@hookimpl``; it is found
through the entry-point group ``motiond`` (built-ins use the same door, see
pyproject.toml). Each ``register_*`` hook receives a ``register`` callback:

    from daemon import hookimpl

    @hookimpl
    def register_learners(register):
        register(MyLearner, name="mine")

The host owns the registry and rejects a name registered twice, naming both plugins.
"""

import pluggy

hookspec = pluggy.HookspecMarker("motiond")
hookimpl = pluggy.HookimplMarker("motiond")


# ---- registration: called once while plugins load ----

@hookspec
def register_robots(register):
    """Register robot factories: ``register(factory, name="panda")``.

    ``factory(name: str, config: dict) -> daemon.robot.Robot`` is called lazily, the first time
    the robot is used: ``name`` is the robot's name, ``config`` its table from the motiond TOML
    without ``preset`` (may be empty). See ``daemon/robot.py`` for what a robot provides.
    """


@hookspec
def register_inputs(register):
    """Register demonstration sources: ``register(JointInput, name="joint")``.

    ``cls(context, robot, request)`` with ``topic()``, ``parse(msg)``, ``build(samples, meta)``;
    see ``daemon/input.py``.
    """


@hookspec
def register_learners(register):
    """Register learner classes: ``register(DmpLearner, name="dmp")``.

    A learner has ``fit(demos, params) -> Model``; see ``daemon.learning``.
    """


@hookspec
def register_simulators(register):
    """Register simulator classes: ``register(KinematicSimulator, name="kinematic")``.

    ``cls(context, robot, rate=hz)`` with ``start()``, ``stop()``, ``state()``, ``set_state(names, positions)``;
    it follows ``robots/<robot>/command`` and publishes ``joint_states``. See ``daemon/simulator.py``.
    """


@hookspec
def register_drivers(register):
    """Register robot drivers: ``register(Ros2Driver, name="ros2")``. A driver brings a real robot's joint
    states in and sends it the executor's command points, in that robot stack's own protocol.

    ``cls(context, robot, options)`` for a robot table with ``driver = "<name>"`` (``options``: its
    ``[robots.<robot>.<name>]`` table; a bad key raises ``ConfigError`` naming it), then ``start()``;
    ``stop()`` at shutdown (after the robots were stopped); ``unavailable() -> str | None``: why an execution
    cannot start now (e.g. no controller in the graph), or None. It publishes the robot's joint states with
    ``context.publish(context.keys.joint_states(robot), ...)`` and receives the command points with
    ``context.subscribe(context.keys.command(robot), ...)``, as a simulator does."""


@hookspec
def register_rewards(register):
    """Register reward terms for refinement: ``register(fn, name="upright")``.

    ``fn(term: dict, rollout: daemon.rewards.Rollout) -> float`` returns a cost ≥ 0 of one rollout;
    ``term`` is the request's ``{term: "upright", weight, ...}``. See ``daemon/rewards.py``.
    """


# ---- lifecycle: called by the running daemon ----

@hookspec
def daemon_started(context):
    """The daemon is serving (bus open, store open, services declared).

    ``context`` is this plugin's :class:`daemon.context.PluginContext` (publish, subscribe,
    keys, log, robots). An exception is logged with the plugin's name; the daemon goes on.
    """


@hookspec
def daemon_stopping(context):
    """The daemon is about to stop; the bus is still open (``context`` as in ``daemon_started``)."""
