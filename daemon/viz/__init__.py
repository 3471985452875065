"""The viewer: everything the daemon sees and does, in one rerun recording of its own.

The logging itself runs in a child process (``python -m daemon.viz``), the only place
rerun is imported. The daemon side prepares plain data on a thread of its own: FK for
end-effector paths, joint columns for the robot's animation, a model's insides. It then
writes length-prefixed msgpack frames to the child's stdin. rerun's Python-side arrow
conversion therefore never holds the daemon's GIL, so logging does not slow the
services. If the child dies, logging stops and the daemon goes on.

Destinations (config ``[rerun] mode = ...``): ``save`` (default: one file per run,
``<data_dir>/recordings/motiond-<start time>.rrd``, the newest linked as ``<data_dir>/motiond.rrd``;
``keep`` = 10 runs),
``serve`` (gRPC server, ``port``), ``connect`` (``url = "rerun+http://127.0.0.1:9876/proxy"``),
``off``.

Entity tree::

    robots/<robot>/...           the URDF (static; .dae visuals replaced by the link's collision mesh)
    robots/<robot>/joints/<j>    joint transforms that animate it: on demo_time (each demo), plan_time
                                 (each plan: the robot replays the latest plan), wall_time (what each
                                 execution sent, logged when it ends)
    demos/<id>/joints/<joint>    joint curves on the ``demo_time`` timeline (raw/... before smoothing)
    demos/<id>/ee_path           end-effector path (line strip) when the robot is known; pose_path for poses
    plans/<id>/joints/<joint>    joint curves on the ``plan_time`` timeline (upper/lower: ProMP ± std)
    plans/<id>/ee_path, pose_path
    checks/<id>/collisions       points where the gate found collisions, labelled with both geometries
    checks/<id>/verdict          text: ok / the first failure; first_failure on plan_time
    checks/<id>/limits/<joint>   violating samples as points on the joint curve, with the reason (why)
    checks/<id>/links/<geom>     the colliding robot geometries at the first colliding configuration, in red
                                 (meshes, and primitives: the panda's finger boxes)
    scene/<robot>/<obstacle>     the scene's and the config's obstacles where they are, per robot (static,
                                 re-logged on every scene change; removed obstacles are cleared)
    executions/<id>/index        index reached, on wall-clock time
    models/<id>/...              a model's insides on ``model_time`` (learner-defined: phase, forcing term vs
                                 target, basis activations; eigenforces and spectrum; ProMP mean ± std)

The rooms: :mod:`.viewer` (the daemon side), :mod:`.worker` (the logging process), :mod:`.preparer` (events to
plain data), :mod:`.logger` (plain data to rerun), :mod:`.frames` (the pipe), :mod:`.scheduling` (its priority).
"""

from .preparer import displayable_urdf
from .viewer import MAX_VIEW_POINTS, Viewer, thin_plan

__all__ = ["MAX_VIEW_POINTS", "Viewer", "displayable_urdf", "thin_plan"]
