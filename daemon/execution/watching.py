"""Watching: the measured state against what was commanded and the certified tube (stale and conflicting
sources included), and the remaining path against a changed scene."""

from __future__ import annotations

import math
import time

import numpy as np

from .braking import plan_brake
from .options import WATCH_S, follower_lag
from .state import Execution

#: the watch runs every WATCH_S; a tick later than this means the loop itself was held up
STALL_S = 5 * WATCH_S


def near(ex: Execution, q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Measured values with continuous joints moved by whole turns next to ``ref``."""
    if not ex.continuous.any():
        return q
    return np.where(ex.continuous, ref + np.remainder(q - ref + np.pi, 2 * np.pi) - np.pi, q)


class Watch:
    """Why a running execution's robot must stop now, judged on the joint states ``states`` with ``opts``."""

    def __init__(self, states, opts: dict):
        self.states, self.opts = states, opts

    def check(self, ex: Execution, now: float) -> str | None:
        """Why the robot must stop now (stale joint states, tracking error, leaving the certified tube), or None.

        Judged on the loop's own clock too: when the watch itself ran late (the process was held up — the GIL,
        the machine), the states that did not arrive meanwhile were this daemon's silence, not the robot's. So
        only the time since the loop resumed counts toward staleness, and for the tracking lag plus that
        hold-up the window of commanded points reaches that much further back (the robot, or this daemon's
        simulator of it, fell behind while nothing was sent). The tube is the same checked path's: a measured
        state certified by any of its samples keeps margin/2."""
        mono = time.monotonic()
        if ex.watched_at is not None and mono - ex.watched_at > STALL_S:
            held = mono - ex.watched_at
            # hold-ups close together add up: the robot (or this daemon's simulator of it) fell behind by each
            recent = (ex.resumed_at is not None
                      and ex.watched_at - ex.resumed_at < self.opts["tracking_lag"] + ex.stalled)
            ex.resumed_at, ex.stalled = mono, (ex.stalled + held if recent else held)
        ex.watched_at = mono
        q, age = self.states.latest(ex.robot, ex.names)
        if q is not None and ex.resumed_at is not None:
            age = min(age, mono - ex.resumed_at)
        if q is None or age > self.opts["stale_after"]:
            return (f"joint states of {ex.robot!r} went stale: the last one is {age * 1000:.0f} ms old "
                    f"(execution.stale_after = {self.opts['stale_after'] * 1000:.0f} ms)")
        why = self.states.conflict(ex.robot, since=ex.started)
        if why is not None:
            return why
        # a follower is one segment behind the last point sent, plus its lag: the commanded points from the
        # one before the point current at (now - lag) up to the last one sent
        with ex.lock:
            t_all, X_all, tube = ex.t, ex.X, ex.tube
        hi_i = max(ex.index, 0)
        lag = self.opts["tracking_lag"]
        if ex.resumed_at is not None and mono - ex.resumed_at < lag + ex.stalled:
            lag += ex.stalled
        lo_i = max(0, int(np.searchsorted(t_all, now - lag, side="right")) - 2)
        lo_i = min(lo_i, hi_i)
        window = X_all[lo_i:hi_i + 1]
        lo, hi = window.min(axis=0), window.max(axis=0)
        q = near(ex, q, 0.5 * (lo + hi))     # a bridge may report continuous joints wrapped
        q = np.where(np.isnan(q), 0.5 * (lo + hi), q)
        err = np.maximum(np.maximum(lo - q, q - hi), 0.0)
        if err.max() > self.opts["tracking_tolerance"]:
            j = int(np.argmax(err))
            return (f"tracking error: joint {ex.names[j]!r} is {err[j]:.3g} from the commanded motion "
                    f"(execution.tracking_tolerance = {self.opts['tracking_tolerance']})")
        why = outside_tube(tube, t_all, q, lo_i, hi_i)
        probe = ex.probe
        if why is not None and probe is not None:
            # the tube's lever-arm bound is an upper bound: the state itself, checked exactly (daemon/safety/probe)
            if probe.clear(ex.names, q):
                ex.probed += 1
                return None
            why += f"; checked exactly, the state is within margin/2 = {probe.half_margin * 1000:.1f} mm of something"
        return why


def outside_tube(tube, t_all, q: np.ndarray, lo_i: int, hi_i: int) -> str | None:
    """Why the measured state may be closer than margin/2 to something, or None: it must be certified by
    at least one sample of the followed curve between the window's points (``Gate.tube``)."""
    if tube is None:
        return None
    if t_all[hi_i] > tube["t"][-1] + 1e-9:
        # a retarget's remainder is certified RETARGET_TUBE_S ahead at first, the rest right after its swap
        return (f"left the certified tube: it ends at t = {tube['t'][-1]:.3f} s and the last point sent is at "
                f"t = {t_all[hi_i]:.3f} s (the new remainder's tube was not finished in time)")
    a, b = np.searchsorted(tube["t"], [t_all[lo_i], t_all[hi_i]])
    b = max(b + 1, a + 1)
    moved = np.abs(q[None, :] - tube["X"][a:b]) @ tube["groups"]         # (w, G) relative motion bounds
    allow = tube["allow"][a:b]
    slack = (allow - moved).min(axis=1)
    best = int(np.argmax(slack))
    if slack[best] >= 0:
        return None
    g = int(np.argmin(allow[best] - moved[best]))
    return (f"left the certified tube: the measured state may have moved {moved[best, g] * 1000:.1f} mm "
            f"toward something from the nearest certified configuration (t = {tube['t'][a + best]:.3f} s), "
            f"whose clearance allows {allow[best, g] * 1000:.1f} mm before margin/2 = "
            f"{tube['half_margin'] * 1000:.1f} mm")


# ---- the scene changed ----
def scene_changed(d, executions, version: int) -> None:
    """Re-check the remaining points of every running execution; stop the robots they would now take into
    an obstacle (synchronously, before the scene service replies), and narrow the tube of the others to
    the new clearances."""
    for ex in list(executions):
        if ex.state != "running" or ex.cancel.is_set():
            continue
        # from the segment the follower is on: the points sent ahead of it (execution.lookahead) are re-checked
        # too, so a collision within what is committed is found and said
        lag = follower_lag(d.executor.opts, ex.t) if hasattr(d, "executor") else 0.0
        p_now = time.monotonic() - ex.started - lag
        first = max(0, min(int(np.searchsorted(ex.t, p_now, side="right")) - 2, ex.index - 1))
        sl = slice(first, None)
        try:
            report = d.check_trajectory(ex.robot, ex.names, ex.t[sl], ex.X[sl],
                                             None if ex.V is None else ex.V[sl], None, ex.obstacles)
            if not report["collision_count"]:
                around = d.gate_obstacles(ex.robot, ex.obstacles)[1]
                ex.tube = d.robots.gate(ex.robot).tube(ex.names, ex.t, ex.X, ex.V, around)
                ex.probe = d.robots.gate(ex.robot).probe(around)
        except Exception as e:  # noqa: BLE001 - when in doubt, stop
            ex.abort(f"scene changed (version {version}) and the remaining path could not be checked: {e}")
            continue
        if report["collision_count"]:
            c = report["collisions"][0] if report["collisions"] else {}
            hit_at = float(c.get("time", math.inf))
            ex.brake = plan_brake(ex)          # the brake that follows, planned once
            p_end = ex.brake.p_end
            within = " — within the stopping distance" if hit_at <= p_end else ""
            ex.abort(f"scene changed (version {version}): the remaining path collides ({c.get('a')} with "
                     f"{c.get('b')} at t = {hit_at:.3f} s){within}; stopping along the path by t = {p_end:.3f} s")
