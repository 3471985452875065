"""One execution's state: its points, its certified tube, how it ends (and a retarget's splice of tubes)."""

from __future__ import annotations

import threading
import time

import numpy as np



def splice(old: dict, new: dict) -> dict:
    """A certified tube of ``old``'s samples before ``new``'s first one, then ``new``'s (a retarget's remainder
    certified from its switch point's segment on; before that the path, and so the old certificate, is the same).
    What the watch reads: t, X, groups, allow, half_margin."""
    cut = int(np.searchsorted(old["t"], new["t"][0]))
    return {"t": np.concatenate([old["t"][:cut], new["t"]]), "X": np.vstack([old["X"][:cut], new["X"]]),
            "groups": new["groups"], "allow": np.vstack([old["allow"][:cut], new["allow"]]),
            "extra": np.concatenate([old["extra"][:cut], new["extra"]]), "half_margin": new["half_margin"]}


class Execution:
    def __init__(self, eid, robot, names, t, X, V, continuous, obstacles, tube=None, amax=None):
        self.id, self.robot, self.names, self.t, self.X, self.V = eid, robot, names, t, X, V
        self.continuous = continuous          # boolean mask of continuous joints
        self.obstacles = obstacles            # the plan's and the request's obstacles (the scene is added)
        self.tube = tube                      # Gate.tube(): how far from each point the robot may be
        self.probe = None                     # Gate.probe(): a measured state checked exactly, when the tube's
        self.probed = 0                       #   bound fails; how many states it found clear
        self.amax = amax                      # acceleration limits per joint (inf: none), for the stop
        self.stop_info: dict | None = None    # how the robot was stopped along its path
        self.started = time.monotonic()       # when streaming began
        self.cancel = threading.Event()
        self.state = "running"
        self.reason: str | None = None
        self.index = -1                       # last point sent
        self.thread = None
        self.stopped = False
        self.lock = threading.Lock()          # guards (t, X, V, tube) against a retarget swapping them
        self.source: dict | None = None       # the stored plan's model and timing (what a retarget replans)
        self.retargets = 0
        self.watched_at: float | None = None   # [s, monotonic] the watch's last tick
        self.resumed_at: float | None = None   # when the loop last resumed after being held up itself
        self.stalled = 0.0                     # [s] how long that hold-up was
        self.brake = None                      # a stop planned ahead (braking.Brake), used if still current

    def abort(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason
        self.cancel.set()
