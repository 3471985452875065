"""The targets the issues set for the benches, read from the rows of a run: each one's figure and whether it is met.

    python -m benches --render RUN [RUN ...]     # the rows, then the targets (over several runs: how many met)

A target names its row, the figure it reads (the ratio, motiond's time, or one of the row's notes), a bound and the
issue that set it. A run without the row (``--only``) leaves the target out of its count, and says so.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass


@dataclass(frozen=True)
class Target:
    row: str                 # the row's name
    field: str               # "ratio", "motiond_s" or a note of the row
    at_least: bool           # the figure must be ≥ bound (else ≤)
    bound: float
    what: str                # the target in words, with the issue that set it
    unit: str = "×"          # how the figure is written: "×", "ms" (a field in seconds shown in ms), or a note's own
    scale: float = 1.0       # figure shown = value × scale

    def value(self, row: dict) -> float | None:
        v = row.get(self.field)
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    def met(self, v: float) -> bool:
        return v >= self.bound if self.at_least else v <= self.bound

    def show(self, v: float) -> str:
        return f"{v * self.scale:.3g}{'' if self.unit in ('×', '') else ' '}{self.unit}"


def _ms(row: str, bound_s: float, what: str) -> Target:
    return Target(row, "motiond_s", False, bound_s, what, "ms", 1e3)


LATENCY = "round trip, 601-point panda (p50)"
TARGETS = (
    Target("dmp_fit_7dof_1000x50", "ratio", True, 10, "DMP fit ≥ 10× movement_primitives (issue 46)"),
    Target("dmp_rollout_1000_steps", "ratio", True, 25, "DMP rollout, cold, ≥ 25× movement_primitives (issue 46)"),
    Target(f"plan {LATENCY}", "over_anchor", False, 1.2, "plan round trip ≤ 1.2× gate + info (issue 46)"),
    Target(f"check {LATENCY}", "over_anchor", False, 1.1, "check round trip, typed arrays, ≤ 1.1× gate + info "
           "(issue 46)"),
    Target(f"check, nested lists {LATENCY}", "over_anchor", False, 1.1, "check round trip, nested lists, ≤ 1.1× "
           "gate + info (issue 46)"),
    Target("gate_600pt_panda_same_hulls", "ratio", True, 5, "gate like for like, panda, ≥ 5× (issue 25; issue 46: "
           "keep it)"),
    Target("gate_600pt_tiago_same_hulls", "ratio", True, 30, "gate like for like, tiago, ≥ 30× (issue 25)"),
    _ms("gate_600pt_panda_20_obstacles", 3e-3, "gate among 20 obstacles ≤ 3 ms (issue 25)"),
    Target("ik_warm_600_poses_panda", "poses_per_s", True, 20000, "warm IK ≥ 20,000 poses/s (issue 25)", "poses/s"),
    _ms("library_build_1000_demos", 1.0, "motion library build from 1000 demos < 1 s (issues 25, 46)"),
    Target("ros2_joint_state_latency_p50", "added_ms", False, 1.0, "ROS 2 joint state to motiond ≤ 1 ms over a "
           "plain subscriber (issue 42)", "ms"),
    _ms("ros2_execute_to_first_trajectory", 5e-3, "execute → first JointTrajectory ≤ 5 ms (issue 42)"),
    Target("bag_import_joint_states", "ten_minutes_s", False, 10.0, "a ten-minute 1 kHz bag imported in ≤ 10 s "
           "(issue 42)", "s"),
    _ms("SIGTERM under load: to exit", 1.0, "SIGTERM under load to exit ≤ 1 s (its bench's bound)"),
    Target("watch: executions stopped without need (MuJoCo campaign)", "false_abort_rate", False, 0.0,
           "the watch stops no execution without need: its false-abort rate 0 (issue 41)", ""),
    Target("retarget a running DMP: request → first new command point (p50)", "ratio", True, 1.0,
           "retarget ≤ 2 command periods + the gate (its bench's bound)"),
    Target("plan with timing demo (stretched to the limits), a 601-point panda plan asked too fast (p50)",
           "over_anchor", False, 1.2, "a plan timed to the limits ≤ 1.2× the same plan exact (issue 43)"),
)


def evaluate(runs: list[list[dict]]) -> list[dict]:
    """Each target over the runs that have its row: the figures, the median, and in how many runs it is met."""
    out = []
    for tg in TARGETS:
        values = [v for run in runs for r in run if r["name"] == tg.row and (v := tg.value(r)) is not None]
        out.append({"target": tg, "values": values, "median": statistics.median(values) if values else None,
                    "met": sum(tg.met(v) for v in values), "runs": len(runs)})
    return out


def markdown(runs: list[list[dict]]) -> str:
    """The targets as a Markdown table: each one's figure (over several runs: median and range) and whether it is
    met; then :func:`missed_line`."""
    several = len(runs) > 1
    lines = ["| target | figure | met |", "|---|---|---|"]
    for e in evaluate(runs):
        tg, vals = e["target"], e["values"]
        if not vals:
            lines.append(f"| {tg.what} | not in this run | — |")
            continue
        fig = tg.show(e["median"])
        if several and min(vals) != max(vals):
            fig += f" ({tg.show(min(vals))} – {tg.show(max(vals))})"
        verdict = (f"{e['met']} of {len(vals)} runs" if several else "met" if e["met"] else "**missed**")
        lines.append(f"| {tg.what} | {fig} | {verdict} |")
    return "\n".join([*lines, "", missed_line(runs)])


def missed_line(runs: list[list[dict]]) -> str:
    """The targets missed in the run (over several: in at least one of them), in a line."""
    missed = [e["target"].what for e in evaluate(runs) if e["met"] < len(e["values"])]
    return ("Missed in at least one run: " if len(runs) > 1 else "Missed: ") + ("; ".join(missed) or "none") + "."
