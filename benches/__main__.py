"""Run every benchmark and print motiond vs its anchor as ratios (ratio = anchor_s / motiond_s).

    python -m benches                  # a table
    python -m benches --json           # one JSON list of {name, motiond_s, anchor, anchor_s, ratio, ...}
    python -m benches --markdown       # a Markdown table (one row a benchmark, its notes in the last column)
    python -m benches --render RUN     # a saved --json run as that table, without running anything
    python -m benches --repeat 3 --only latency --json > runs.json   # three runs (a list of runs)
    python -m benches --render runs.json night.json                  # each row's ratio over the runs: median,
                                                                     # min–max, how many runs

Every table ends with the issues' targets (benches/targets.py): each one's figure, and whether it is met (over
several runs: in how many); the plain table ends with the missed ones.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # BLAS threading made timings swing 10× on these 2-core machines

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402

from benches import targets  # noqa: E402

MODULES = ["benches.bench_dmp", "benches.bench_gate", "benches.bench_recorder", "benches.bench_viz",
           "benches.bench_library", "benches.bench_execution", "benches.bench_load", "benches.bench_refine",
           "benches.bench_fleet", "benches.bench_stop_hold", "benches.bench_starvation",
           "benches.bench_latency", "benches.bench_rhythmic",
           "benches.bench_retarget", "benches.bench_ros2", "benches.bench_watch", "benches.bench_sigterm",
           "benches.bench_handoff", "benches.bench_timing", "benches.bench_peers"]


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m benches")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--markdown", action="store_true", help="print the rows as a Markdown table")
    ap.add_argument("--render", metavar="RUN", nargs="+",
                    help="saved --json runs (files) as a Markdown table, several as each row's spread; runs nothing")
    ap.add_argument("--only", help="run only modules whose name contains this")
    ap.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="run N times: the table gives each row's ratio over the runs (--json: a list of runs)")
    args = ap.parse_args()
    if args.render:
        runs = []
        for path in args.render:
            with open(path) as f:
                runs.extend(as_runs(json.load(f)))
        print(markdown(runs[0]) if len(runs) == 1 else spread_markdown(runs))
        print("\n" + targets.markdown(runs))
        return 0
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)
    runs = []
    for _ in range(max(1, args.repeat)):
        results = []
        for name in MODULES:
            if args.only and args.only not in name:
                continue
            results.extend(importlib.import_module(name).rows())
        runs.append(results)
    if args.json:
        print(json.dumps(runs if len(runs) > 1 else results, indent=1))
        return 0
    if len(runs) > 1 or args.markdown:
        print(spread_markdown(runs) if len(runs) > 1 else markdown(results))
        print("\n" + targets.markdown(runs))
        return 0
    print(f"{'benchmark':<34} {'motiond':>11} {'anchor':>11} {'ratio':>8}  anchor / notes")
    for r in results:
        notes = _notes(r)
        print(f"{r['name']:<34} {r['motiond_s'] * 1e3:9.3f}ms {r['anchor_s'] * 1e3:9.3f}ms {r['ratio']:7.1f}×  "
              f"{r['anchor']}{'; ' + notes if notes else ''}")
    print("\n" + targets.missed_line(runs))
    return 0


ROW_KEYS = ("name", "motiond_s", "anchor", "anchor_s", "ratio")


def _notes(r: dict) -> str:
    """A row's extra fields as ``key=value`` (floats to 3 significant digits)."""
    return ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items() if k not in ROW_KEYS)


def _seconds(s: float) -> str:
    """A time as the README writes it: µs below a millisecond's tenth, ms below 10 s, else s."""
    if s < 1e-4:
        return f"{s * 1e6:.3g} µs"
    if s < 10:
        return f"{s * 1e3:.3g} ms"
    return f"{s:.3g} s"


def markdown(results: list[dict]) -> str:
    """The rows of one run as a Markdown table, each cell from the row itself (the README's table is written
    from such a run, in words that say what each row times)."""
    lines = ["| benchmark | motiond | anchor | ratio | notes |", "|---|---|---|---|---|"]
    for r in results:
        ratio = r["ratio"]
        cells = [r["name"], _seconds(r["motiond_s"]), f"{r['anchor']}: {_seconds(r['anchor_s'])}",
                 f"{ratio:.3g}×" if ratio == ratio and ratio != float("inf") else "—", _notes(r)]
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines)


def as_runs(saved) -> list[list[dict]]:
    """A saved --json output as a list of runs: one run (a list of rows) or several (a list of such lists)."""
    if saved and all(isinstance(r, list) for r in saved):
        return saved
    return [saved]


def spread(runs: list[list[dict]]) -> list[dict]:
    """Each row name's ratios over the runs, in the order of their first appearance: median, min, max, n; the
    median motiond and anchor times; the notes of the run whose ratio is the median's nearest."""
    import statistics
    names, by = [], {}
    for run in runs:
        for r in run:
            if r["name"] not in by:
                names.append(r["name"])
                by[r["name"]] = []
            by[r["name"]].append(r)
    out = []
    for name in names:
        rows = by[name]
        ratios = [r["ratio"] for r in rows if r["ratio"] == r["ratio"] and abs(r["ratio"]) != float("inf")]
        med = statistics.median(ratios) if ratios else float("nan")
        typical = min(rows, key=lambda r: abs(r["ratio"] - med)) if ratios else rows[0]
        out.append({"name": name, "anchor": typical["anchor"], "n": len(rows),
                    "motiond_s": statistics.median(r["motiond_s"] for r in rows),
                    "anchor_s": statistics.median(r["anchor_s"] for r in rows),
                    "ratio": med, "ratio_min": min(ratios, default=float("nan")),
                    "ratio_max": max(ratios, default=float("nan")),
                    "notes": _notes(typical)})
    return out


def spread_markdown(runs: list[list[dict]]) -> str:
    """:func:`spread` as a Markdown table: medians, the ratio's range over the runs, and one run's notes."""
    lines = [f"{len(runs)} runs; each cell the median over the runs that have the row",
             "", "| benchmark | motiond | anchor | ratio | ratio min–max (runs) | notes (the median run) |",
             "|---|---|---|---|---|---|"]

    def x(v):
        return f"{v:.3g}×" if v == v and abs(v) != float("inf") else "—"
    for r in spread(runs):
        cells = [r["name"], _seconds(r["motiond_s"]), f"{r['anchor']}: {_seconds(r['anchor_s'])}", x(r["ratio"]),
                 f"{x(r['ratio_min'])} – {x(r['ratio_max'])} ({r['n']})", r["notes"]]
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
