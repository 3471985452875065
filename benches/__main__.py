"""Run every benchmark and print motiond vs its anchor as ratios (ratio = anchor_s / motiond_s).

    python -m benches          # a table
    python -m benches --json   # one JSON list of {name, motiond_s, anchor, anchor_s, ratio, ...}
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
           "benches.bench_retarget"]


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m benches")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", help="run only modules whose name contains this")
    args = ap.parse_args()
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
    print(f"{'benchmark':<34} {'motiond':>11} {'anchor':>11} {'ratio':>8}  anchor / notes")
    for r in results:
        notes = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                          for k, v in r.items() if k not in ("name", "motiond_s", "anchor", "anchor_s", "ratio"))
        print(f"{r['name']:<34} {r['motiond_s'] * 1e3:9.3f}ms {r['anchor_s'] * 1e3:9.3f}ms {r['ratio']:7.1f}×  "
              f"{r['anchor']}{'; ' + notes if notes else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
