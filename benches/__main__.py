"""Run every benchmark and print motiond vs its anchor as ratios (ratio = anchor_s / motiond_s).

    python -m benches                  # a table
    python -m benches --json           # one JSON list of {name, motiond_s, anchor, anchor_s, ratio, ...}
    python -m benches --markdown       # a Markdown table (one row a benchmark, its notes in the last column)
    python -m benches --render RUN     # a saved --json run as that table, without running anything
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # BLAS threading made timings swing 10× on these 2-core machines

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402

MODULES = ["benches.bench_dmp", "benches.bench_gate", "benches.bench_recorder", "benches.bench_viz",
           "benches.bench_library", "benches.bench_execution", "benches.bench_load", "benches.bench_refine",
           "benches.bench_fleet", "benches.bench_stop_hold", "benches.bench_starvation",
           "benches.bench_latency", "benches.bench_rhythmic",
           "benches.bench_retarget", "benches.bench_ros2", "benches.bench_watch", "benches.bench_sigterm",
           "benches.bench_handoff", "benches.bench_timing"]


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m benches")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--markdown", action="store_true", help="print the rows as a Markdown table")
    ap.add_argument("--render", metavar="RUN", help="a saved --json run (a file) as a Markdown table; runs nothing")
    ap.add_argument("--only", help="run only modules whose name contains this")
    args = ap.parse_args()
    if args.render:
        with open(args.render) as f:
            print(markdown(json.load(f)))
        return 0
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)
    results = []
    for name in MODULES:
        if args.only and args.only not in name:
            continue
        results.extend(importlib.import_module(name).rows())
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    if args.markdown:
        print(markdown(results))
        return 0
    print(f"{'benchmark':<34} {'motiond':>11} {'anchor':>11} {'ratio':>8}  anchor / notes")
    for r in results:
        notes = _notes(r)
        print(f"{r['name']:<34} {r['motiond_s'] * 1e3:9.3f}ms {r['anchor_s'] * 1e3:9.3f}ms {r['ratio']:7.1f}×  "
              f"{r['anchor']}{'; ' + notes if notes else ''}")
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


if __name__ == "__main__":
    sys.exit(main())
