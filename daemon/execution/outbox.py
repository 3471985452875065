"""What leaves for the robot and its observers: command points (and stops) and an execution's progress."""

from __future__ import annotations

import time

from .. import codec
from .state import Execution


def command(d, robot: str, msg: dict) -> None:
    """A command point (or stop) to the robot: on its ``command`` topic for a bridge and for observers, and
    in-process to this daemon's simulator of it (which follows nothing else: daemon/context.py)."""
    key = d.keys.command(robot)
    d.bus.publish(key, codec.pack(msg))
    for listener in list(d.local_commands.get(robot, ())):
        listener(msg, key)


def progress(d, ex: Execution) -> None:
    """``<ns>/executions/<id>``: the state, the index reached and (once it ended) the reason; the viewer too."""
    msg = {"execution": ex.id, "robot": ex.robot, "state": ex.state, "index": max(ex.index, 0),
           "points": int(len(ex.t)), "time": time.time()}
    if ex.reason is not None:
        msg["reason"] = ex.reason
    d.bus.publish(d.keys.execution(ex.id), codec.pack(msg))
    d.viz.execution(msg)
