"""Streaming: an execution's command points sent at their times, watched between them, then its arrival."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from .. import handoff
from .braking import stop_robot
from .options import PROGRESS_S, WATCH_S, lead_of
from .outbox import command, progress
from .state import Execution
from .watching import near

log = logging.getLogger("motiond.executor")


def run(x, ex: Execution) -> None:
    """The execution thread: stream, stop the robot if it was cancelled or aborted, say how it ended. While it
    runs it is a real-time thread (daemon/handoff.py) and the collector leaves what existed before it alone."""
    handoff.motion_started()
    try:
        _run(x, ex)
    finally:
        handoff.release()
        handoff.motion_ended()


def _run(x, ex: Execution) -> None:
    wall_start = time.time()
    try:
        stream(x, ex)                 # (the first progress right after the first point: see stream)
    except Exception as e:  # noqa: BLE001 - the execution ends aborted, never stays "running"
        log.exception("execution %s failed", ex.id)
        ex.abort(f"error in the execution thread: {type(e).__name__}: {e}")
    if ex.cancel.is_set():
        try:
            stop_robot(x.d, ex)
        except Exception:  # noqa: BLE001 - the bus is closing
            log.exception("could not send stop for %s", ex.id)
        ex.state = "aborted"
        ex.reason = ex.reason or "cancelled"
    else:
        ex.state = "done"
    try:
        progress(x.d, ex)
        n = ex.index + 1
        x.d.viz.executed(ex.id, ex.robot, ex.names, wall_start + ex.t[:n], ex.X[:n])
        x.d.emit("execution_" + ex.state, execution=ex.id, robot=ex.robot, index=max(ex.index, 0),
                    **({"reason": ex.reason} if ex.reason else {}))
        x.d.bus.forget(x.d.keys.execution(ex.id))
    except Exception:  # noqa: BLE001 - stopping: the bus may be gone
        log.debug("final progress of %s not sent", ex.id, exc_info=True)


def stream(x, ex: Execution) -> None:
    """Send the points at their plan times (the watch between them), then watch the robot arrive. The first
    progress (``running``) follows the first point; an execution cancelled before it sends only its last."""
    interpolation = "linear" if ex.V is None else "hermite"
    start = ex.started = time.monotonic()
    last_progress = start
    i = 0
    while i < len(ex.t) and not ex.cancel.is_set():
        now = time.monotonic() - start
        due = ex.t[i] - lead_of(x.opts, ex.t, i)       # a little ahead: the follower queues it (options.lead_of)
        if now >= due:
            with ex.lock:                     # a retarget swaps the points after the switch point atomically
                point = {"execution": ex.id, "index": i, "t": float(ex.t[i]), "names": ex.names,
                         "positions": ex.X[i].tolist(), "interpolation": interpolation}
                if ex.V is not None:
                    point["velocities"] = ex.V[i].tolist()
                ex.index = i
            command(x.d, ex.robot, point)
            i += 1
            if i == 1:
                # the robot's first point (where it is, at rest) before the execution's first progress, whose
                # publisher is declared then (0.4–0.5 ms; a ROS 2 controller waited for it: execute → first
                # trajectory 4.6–5.4 ms). The plan's clock moves on by what the progress took: a slow declaration
                # delays the start of the motion, as before, and never makes a later point late
                sent = time.monotonic()
                progress(x.d, ex)
                last_progress = time.monotonic()
                start = ex.started = start + (last_progress - sent)
            elif time.monotonic() - last_progress > PROGRESS_S:
                last_progress = time.monotonic()
                progress(x.d, ex)
            continue
        if handoff.wait(ex.cancel, min(due - now, WATCH_S)):
            break
        reason = x.watch.check(ex, time.monotonic() - start)
        if reason is not None:
            ex.abort(reason)
    # the last point is sent; the robot still moves along the last segment: watch it arrive
    T = len(ex.t)
    settle = (float(ex.t[-1] - ex.t[-2]) if T > 1 else 0.0) + 2 * x.opts["tracking_lag"] + 0.5
    deadline = time.monotonic() + settle
    tol = x.opts["arrival_tolerance"]
    err = math.inf
    while not ex.cancel.is_set():
        q, _ = x.states.latest(ex.robot, ex.names)
        if q is not None:
            err = float(np.nanmax(np.abs(near(ex, q, ex.X[-1]) - ex.X[-1])))
            if err <= tol:
                return
        if time.monotonic() >= deadline:
            ex.abort(f"did not arrive: {err:.3g} from the last point {settle:.2f} s after it was sent "
                     f"(execution.arrival_tolerance = {tol})")
            return
        if handoff.wait(ex.cancel, WATCH_S):
            return
        reason = x.watch.check(ex, time.monotonic() - start)
        if reason is not None:
            ex.abort(reason)
