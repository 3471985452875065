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
