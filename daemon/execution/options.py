"""The ``[execution]`` options and the bounds every room of the execution shares."""

from __future__ import annotations

import logging
import math


log = logging.getLogger("motiond.executor")
MAX_STATE_JOINTS = 256  # joint names of one joint-state message (more: the message is refused and counted)
JUMP_SLACK = 0.02       # [rad | m] a bridged robot's joint may move 2 × its velocity limit × Δt plus this between
CONFLICT_WINDOW = 2.0   # [s] states that jumped this recently (two publishers?) refuse and stop executions
PROGRESS_S = 0.1
RETARGET_CHECK_S = 0.02  # a first retarget's lead for planning, checking and certifying its remainder
RETARGET_SLACK_S = 0.004  # the switch point is at least this much later than the expected work is done
RETARGET_TUBE_S = 0.15  # [s] of a new remainder certified (tube) before the swap; the rest right after it
WATCH_S = 0.01          # the watch runs at least every 10 ms while streaming
KEEP_FINISHED = 64      # finished executions kept for cancel / status queries
MAX_DURATION = 3600.0   # [s] of one execution
MAX_POINTS = 1_000_000  # points of one execution

DEFAULTS = {
    "max_state_age": 0.5,        # [s] the latest joint state must be this recent to start
    "stale_after": 0.1,          # [s] joint states older than this while executing stop the robot
    "start_tolerance": 0.01,     # [rad or m] measured state vs the plan's first point
    "tracking_tolerance": 0.1,   # [rad or m] measured vs commanded while executing
    "tracking_lag": 0.2,         # [s] how far behind the commanded points the robot may be
    "approach_speed": 0.25,      # share of the velocity (and acceleration) limits of an approach segment
    "start_velocity": 0.05,      # [rad/s or m/s] a robot moving faster than this at execute is refused
    "arrival_tolerance": 0.01,   # [rad or m] 'done' only when the robot is this close to the last point
    "lead": 0.02,                # [s] a command point goes out this much before its time (at most 90 % of
                                 #   its segment): a follower queues it, so a late point is no stop-and-go
    "lookahead": 0.0,            # [s] points after the first go out this much earlier still: the motion a
                                 #   follower has queued, so a command stream up to this late never holds the
                                 #   robot; a stop or a retarget takes over only after it (0: off, the default)
}
NON_NEGATIVE = {"lookahead"}     # the keys that may be 0
MAX_LOOKAHEAD = 1.0              # [s] daemon.simulator.Follower.MAX_PENDING points of a 1 kHz plan


def lead_of(opts: dict, t, i: int) -> float:
    """How early point ``i`` of times ``t`` goes out: ``execution.lead`` (at most 90 % of its own segment),
    and from the second point on ``execution.lookahead`` earlier still.

    A follower starts point 1's segment as point 1 arrives and chains the rest after it, so with the lead
    alone each point arrives just as the segment before it ends (a point late by a millisecond left the robot
    holding). Points 2, 3, … going out ``lookahead`` earlier than that is the follower's queue: the slack
    between a point's arrival and the moment it is needed."""
    if i <= 0:
        return 0.0
    return min(opts["lead"], 0.9 * float(t[i] - t[i - 1])) + (opts.get("lookahead", 0.0) if i >= 2 else 0.0)


def follower_lag(opts: dict, t) -> float:
    """How long after its plan time a follower reaches each point: it starts point 1's segment as point 1
    arrives, ``lead_of(1)`` before point 1's time, so it is one first segment minus that behind."""
    return float(t[1] - t[0]) - lead_of(opts, t, 1) if len(t) > 1 else 0.0


def execution_options(opts: dict | None) -> dict:
    """The ``[execution]`` config table with defaults; raises ValueError naming a bad key."""
    out = dict(DEFAULTS)
    for k, v in (opts or {}).items():
        if k not in DEFAULTS:
            raise ValueError(f"execution.{k}: unknown key; known: {sorted(DEFAULTS)}")
        if (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0
                or (v == 0 and k not in NON_NEGATIVE)):
            raise ValueError(f"execution.{k}: expected a {'non-negative' if k in NON_NEGATIVE else 'positive'} "
                             "number")
        out[k] = float(v)
    if out["lookahead"] > MAX_LOOKAHEAD:
        raise ValueError(f"execution.lookahead: at most {MAX_LOOKAHEAD} s (a follower queues at most 1,024 points: "
                         "a second of a 1 kHz plan)")
    if out["approach_speed"] > 1:
        raise ValueError("execution.approach_speed: a share of the limits, 0 < approach_speed ≤ 1")
    return out
