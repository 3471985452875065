"""Execution: a checked plan streamed point by point, in real time, from the robot's measured state.

Before streaming, the executor

1. refuses a stored plan whose own check failed when it was planned (``unsafe``);
2. takes the target's latest ``<ns>/robots/<robot>/joint_states`` (refused when there is
   none, or it is older than ``execution.max_state_age``, default 0.5 s);
3. fills the joints the plan does not name with their measured values, unwraps
   continuous joints next to the measured state, and compares the plan's first point
   with the measured state: farther than ``execution.start_tolerance`` (0.01 rad) is
   refused, or with ``approach: true`` a quintic approach segment from the measured
   state is prepended (at ``execution.approach_speed`` × the velocity limits);
4. refuses a robot still moving faster than ``execution.start_velocity`` (``moving``);
5. checks the whole trajectory — exactly what will be sent, from the measured velocity —
   against the scene, the config's obstacles, the plan's and the request's obstacles; the
   execution is registered for scene changes before that check is final, and a scene
   change that landed during the check is checked again before it starts (one scene
   version per execution, no window);
6. brackets the clearance along the followed curve (``Gate.tube``): how far the measured
   state may be from it and still keep margin/2 from everything.

Points go out on ``<ns>/robots/<robot>/command`` as ``{execution, index, t, names,
positions, velocities?, interpolation}`` with every joint of the robot. A follower
moves between consecutive points along a straight line in joint space
(``interpolation: "linear"``, no velocities) or along the cubic Hermite curve of the two
positions and velocities (``"hermite"``): the curve the gate checked.

While streaming the executor watches the robot: joint states older than
``execution.stale_after`` (0.1 s; the oldest joint counts), a measured position farther
than ``execution.tracking_tolerance`` (0.1 rad) from what was commanded over the last
``execution.tracking_lag`` (0.2 s), or a measured state outside the certified tube stops
the robot and ends the execution ``aborted`` with the reason. So does a scene change
whose obstacles the remaining path would hit, a cancel, stopping the daemon, and an
error in the execution thread. Stopping brakes along the path (:func:`.braking.brake`:
from the last point sent on, the rest of the path re-timed within the acceleration limits, then
``{stop: true}``).
``done`` needs arrival within ``execution.arrival_tolerance``. Progress goes out on
``<ns>/executions/<id>``: ``running`` (with the index reached), then ``done`` or
``aborted`` (with ``reason``).

The rooms: :mod:`.executor` (the service's door), :mod:`.admission` (the checks before motion),
:mod:`.streaming` (command points at their times), :mod:`.watching` (measured states against the tube, the scene's
re-check), :mod:`.braking` (stopping along the path), :mod:`.retargeting` (goal changes), :mod:`.joint_states`
(the measured states and their sources), :mod:`.outbox` (what is sent), :mod:`.state` (one execution),
:mod:`.options` (the ``[execution]`` table and the bounds).
"""

from .executor import Executor
from .options import DEFAULTS, execution_options

__all__ = ["DEFAULTS", "Executor", "execution_options"]
