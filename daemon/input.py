"""The input contract: a source of demonstrations (a topic's messages → samples → a demo).

``record/start {robot, input, ...}`` makes one input object per session,
``cls(context, robot, request)``: ``context`` is a :class:`daemon.context.PluginContext`,
``robot`` the robot's name, ``request`` the ``record/start`` message (its ``source``,
``frame``, ...). Raise ``BadRequest`` naming the field for a request it cannot serve.

Then the recorder subscribes to ``topic()`` and calls ``parse(msg)`` on every message
(in the bus's thread: keep it cheap; raise to reject a message — it is counted in
``rejected``, never fatal). Samples are stored as they arrive (msgpack: plain lists,
numbers, strings), so a crash loses none. At ``record/stop`` (or on recovery after a
crash) ``build(samples, meta)`` turns them into a demo::

    {"t": (T,) [s], strictly increasing after sorting,
     "joint_names": [k names of the robot's joints],
     "positions": (T, k) [rad | m],
     "unreachable": [...],   # optional: samples that could not be used, reported in meta
     "pose_path": {...}}     # optional: the 6-D path a pose input followed

The recorder smooths, checks and stores the demo; ``meta`` holds the session's
``robot``, ``input``, ``label``, ``topic`` and ``started``.
"""

from __future__ import annotations


class Input:
    """Base class of an input (optional: any class with these methods works)."""

    name = "input"

    def __init__(self, context, robot: str, request: dict):
        self.context, self.robot = context, robot

    def topic(self) -> str:
        """The Zenoh key to record from (e.g. ``context.keys.pose(source)``)."""
        raise NotImplementedError

    def parse(self, msg: dict) -> dict:
        """One message → one sample (msgpack-able dict); raise to reject the message."""
        raise NotImplementedError

    def build(self, samples: list[dict], meta: dict) -> dict:
        """All samples of the session → ``{t, joint_names, positions, ...}`` (see the module docstring)."""
        raise NotImplementedError
