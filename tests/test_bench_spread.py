"""benches/__main__.py: several runs of the benches as each row's spread (issue 46: "with the spread over
runs"), from saved --json outputs of one run or of several."""

import json

from benches.__main__ import as_runs, spread, spread_markdown


def _row(name, ours, anchor, **notes):
    return {"name": name, "motiond_s": ours, "anchor": "the anchor", "anchor_s": anchor, "ratio": anchor / ours,
            **notes}


def test_each_rows_ratio_over_the_runs_is_its_median_and_range_with_the_median_runs_notes(tmp_path):
    runs = [[_row("fit", 1.0, 8.0, k=1), _row("plan", 2.0, 2.0)],
            [_row("fit", 1.0, 10.0, k=2), _row("plan", 4.0, 2.0)],
            [_row("fit", 1.0, 4.0, k=3), _row("only here", 1.0, 3.0)]]
    rows = {r["name"]: r for r in spread(runs)}
    assert [r["name"] for r in spread(runs)] == ["fit", "plan", "only here"]
    fit = rows["fit"]
    assert (fit["ratio"], fit["ratio_min"], fit["ratio_max"], fit["n"]) == (8.0, 4.0, 10.0, 3)
    assert fit["notes"] == "k=1" and fit["anchor_s"] == 8.0
    assert (rows["plan"]["ratio"], rows["plan"]["n"], rows["only here"]["n"]) == (0.75, 2, 1)
    table = spread_markdown(runs)
    assert "| fit | 1e+03 ms | the anchor: 8e+03 ms | 8× | 4× – 10× (3) | k=1 |" in table and table.startswith("3 runs")
    one, several = tmp_path / "one.json", tmp_path / "several.json"
    one.write_text(json.dumps(runs[0]))
    several.write_text(json.dumps(runs[1:]))
    assert len(as_runs(json.loads(one.read_text()))) == 1 and len(as_runs(json.loads(several.read_text()))) == 2


def test_the_targets_say_which_a_run_meets_which_it_misses_and_which_it_did_not_run(tmp_path, capsys):
    from benches import targets
    from benches.__main__ import main
    fit, plan = "dmp_fit_7dof_1000x50", "plan round trip, 601-point panda (p50)"
    runs = [[_row(fit, 1.0, 10.5), _row(plan, 3.0, 2.0, over_anchor=1.5)],
            [_row(fit, 1.0, 9.5), _row(plan, 3.0, 2.0, over_anchor=1.1)]]
    one = targets.markdown(runs[:1])
    assert "| DMP fit ≥ 10× movement_primitives (issue 46) | 10.5× | met |" in one
    assert "| plan round trip ≤ 1.2× gate + info (issue 46) | 1.5× | **missed** |" in one
    assert "| DMP rollout, cold, ≥ 25× movement_primitives (issue 46) | not in this run | — |" in one
    assert one.splitlines()[-1] == "Missed: plan round trip ≤ 1.2× gate + info (issue 46)."
    both = {e["target"].row: e for e in targets.evaluate(runs)}
    assert (both[fit]["met"], both[fit]["median"], both[plan]["met"]) == (1, 10.0, 1)
    table = targets.markdown(runs)
    assert "| DMP fit ≥ 10× movement_primitives (issue 46) | 10× (9.5× – 10.5×) | 1 of 2 runs |" in table
    # every target names a row of the whole run docs/benchmarks.md shows (a renamed row would leave its target
    # silently unread)
    import pathlib
    doc = (pathlib.Path(__file__).parent.parent / "docs" / "benchmarks.md").read_text()
    shown = {line.split(" | ")[0][2:] for line in doc.splitlines() if line.startswith("| ")}
    for tg in targets.TARGETS:
        assert tg.row in shown, tg.row
    saved = tmp_path / "run.json"
    saved.write_text(json.dumps(runs[0]))
    assert main_render(main, saved, capsys).endswith("Missed: plan round trip ≤ 1.2× gate + info (issue 46).\n")


def main_render(main, path, capsys) -> str:
    import sys
    argv = sys.argv
    sys.argv = ["benches", "--render", str(path)]
    try:
        assert main() == 0
    finally:
        sys.argv = argv
    return capsys.readouterr().out
