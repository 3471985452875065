"""``motiond timing PLAN|FILE``: a plan's velocity and acceleration against the robot's limits over time, drawn
in the terminal. The values are finite differences of the plan's positions, not the reply's own numbers,
so the chart shows what the robot will be sent."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .calls import client, guarded
from .command import Command
from .files import read_plan_file
from .output import decode

BAR = 20          # characters of a bar at the limit ('|')
OVER = 6          # and at most this many past it ('!' ends a bar past the limit)


def ratios(t, X, names, robot_names, vmax, amax):
    """(velocity ratios (T-1, k), acceleration ratios (T-2, k), the times of each) of the plan (t, X) with joints
    ``names``, by finite differences: |Δx/Δt| over the velocity limit, the change of that velocity over the mean
    Δt over the acceleration limit (a joint without a limit: 0)."""
    t = np.asarray(t, dtype=float)
    X = np.asarray(X, dtype=float).reshape(len(t), -1)
    col = [robot_names.index(n) for n in names]
    v_lim = np.array([np.inf if vmax[c] is None else float(vmax[c]) for c in col])
    a_lim = np.array([np.inf if amax[c] is None else float(amax[c]) for c in col])
    dt = np.diff(t)
    V = np.diff(X, axis=0) / dt[:, None]
    A = np.diff(V, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None]
    return np.abs(V) / v_lim, np.abs(A) / a_lim, 0.5 * (t[1:] + t[:-1]), t[1:-1]


def largest(r: np.ndarray) -> float:
    """The largest finite ratio (0 for none)."""
    return float(np.max(r[np.isfinite(r)], initial=0.0))


def chart(names, rv, ra, tv, ta, t0: float, t1: float, rows: int = 20) -> str:
    """The chart of :func:`ratios`: ``rows`` time slices of [t0, t1], in each the largest velocity and
    acceleration ratio and the joint."""
    if rv.size == 0:
        return "(one point: nothing moves)"
    width = BAR + OVER + 15
    edges = np.linspace(t0, t1, rows + 1)
    lines = [f"{'t [s]':>8}  {'velocity / limit':<{width}}  acceleration / limit"]

    def cell(r, tt, lo, hi):
        sel = (tt >= lo) & (tt <= hi)
        if not sel.any() or not np.isfinite(r[sel]).any():
            return " " * width
        m = np.where(np.isfinite(r[sel]), r[sel], -1.0)
        k, j = np.unravel_index(int(np.argmax(m)), m.shape)
        x = float(m[k, j])
        n = int(round(x * BAR))
        over = x > 1.0 + 1e-9
        bar = ("#" * min(BAR, n)).ljust(BAR) + "|" + (("#" * max(0, min(OVER, n - BAR)) + "!") if over else "")
        return f"{bar:<{BAR + OVER + 2}} {x:5.2f} {names[j][-6:]:>6}"
    for lo, hi in zip(edges[:-1], edges[1:]):
        lines.append(f"{lo:8.3f}  {cell(rv, tv, lo, hi):<{width}}  {cell(ra, ta, lo, hi)}")
    lines.append(f"largest: velocity {largest(rv):.2f} × its limit, acceleration {largest(ra):.2f} × its limit "
                 "('|' marks the limit; '!' a slice past it)")
    return "\n".join(lines)


def timing_arguments(p) -> None:
    p.add_argument("plan", help="a plan id, or FILE (.npz/.csv: t and one column per joint; .json: a plan)")
    p.add_argument("--robot", help="the robot whose limits count (default: the plan's)")
    p.add_argument("--rows", type=int, default=20, help="time slices of the chart (default 20)")


def timing_run(args) -> int:
    """Fetch the plan (or read the file) and the robot's limits, and draw the chart."""
    if not 1 <= args.rows <= 1000:
        print("motiond: --rows: between 1 and 1000", file=sys.stderr)
        return 2
    is_file = Path(args.plan).suffix.lower() in (".json", ".npz", ".csv")
    plan = read_plan_file(args.plan) if is_file else None

    def call():
        with client(args) as c:
            p = plan if plan is not None else c.call("plans/get", {"id": args.plan})
            robot = args.robot or p.get("robot")
            if not robot:
                raise SystemExit("motiond: timing: give --robot ROBOT (the plan names no robot)")
            return p, robot, c.call(f"robots/{robot}/describe", {"fields": ["joint_names", "velocity_limits",
                                                                             "acceleration_limits"]})
    out, code = guarded(call)
    if code:
        return code
    p, robot, desc = out
    p = decode(p)
    names = list(p["joint_names"])
    unknown = [n for n in names if n not in desc["joint_names"]]
    if unknown:
        print(f"motiond: timing: joint(s) {unknown} are not joints of {robot}", file=sys.stderr)
        return 1
    rv, ra, tv, ta = ratios(p["t"], p["positions"], names, desc["joint_names"], desc["velocity_limits"],
                            desc["acceleration_limits"])
    if args.json:
        print(json.dumps({"robot": robot, "velocity_ratio_max": largest(rv), "acceleration_ratio_max": largest(ra)}))
    else:
        t = np.asarray(p["t"], dtype=float)
        print(chart(names, rv, ra, tv, ta, float(t[0]), float(t[-1]), rows=args.rows))
    return 0


COMMANDS = [
    Command("timing", "draw a plan's velocity and acceleration against the robot's limits over time",
            timing_arguments, run=timing_run),
]
