"""The files the commands read and write: demos (.csv, .npz), trajectories (.json, .npz, .csv), models (.mpk,
.json) and plans (.npz, .csv, .json). Every problem is one line naming the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .output import decode, jsonable


def read_demo_file(path: str, time_column: str | None = None, dt: float | None = None) -> dict:
    """A demo from ``.npz`` (t, positions, joint_names?, label?) or ``.csv`` (header row, a time column ``t`` or
    ``time``, one column per joint; or no time column and ``dt``). Every problem is one line naming the file,
    and the row and column where there is one."""
    p = Path(path)
    if not p.exists():
        raise SystemExit(f"motiond: {p}: no such file")
    if p.suffix == ".npz":
        try:
            z = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - a broken or foreign file
            raise SystemExit(f"motiond: {p}: not a readable .npz ({e})") from None
        with z:
            if "t" not in z or "positions" not in z:
                raise SystemExit(f"motiond: {p}: an .npz demo needs arrays 't' and 'positions'")
            pos = np.atleast_2d(z["positions"].T).T
            names = [str(x) for x in z["joint_names"]] if "joint_names" in z else [f"q{i}" for i in range(pos.shape[1])]
            out = {"t": z["t"].astype(float), "positions": pos.astype(float), "joint_names": names}
            if "label" in z:
                out["label"] = str(z["label"])
            return out
    import csv
    with open(p, newline="") as f:
        rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    if not rows:
        raise SystemExit(f"motiond: {p}: empty file (expected a header row, e.g. t,joint1,joint2)")
    header = [h.strip() for h in rows[0]]
    if len(header) < 2:
        sep = ";" if ";" in rows[0][0] else "\t" if "\t" in rows[0][0] else None
        raise SystemExit(f"motiond: {p}: the header has one column{f' (the separator looks like {sep!r}; use commas)' if sep else ''}")
    if len(rows) < 2:
        raise SystemExit(f"motiond: {p}: a header and no data rows")
    if time_column is None:
        time_column = next((c for c in ("t", "time") if c in header), None)
    elif time_column not in header:
        raise SystemExit(f"motiond: {p}: no column {time_column!r} (columns: {', '.join(header)})")
    if time_column is None and dt is None:
        raise SystemExit(f"motiond: {p}: no time column (t or time) in {', '.join(header)}; name it with "
                         "--time-column, or give the sample period with --dt SECONDS")
    data = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise SystemExit(f"motiond: {p}: row {i} has {len(row)} cells, the header has {len(header)}")
        for j, cell in enumerate(row):
            try:
                data[i - 2, j] = float(cell)
            except ValueError:
                raise SystemExit(f"motiond: {p}: row {i}, column {j + 1} ({header[j]}): {cell.strip()!r} is not a "
                                 "number") from None
    if time_column is None:
        t = np.arange(len(data)) * float(dt)
        cols = list(range(len(header)))
    else:
        ti = header.index(time_column)
        t = data[:, ti]
        cols = [i for i in range(len(header)) if i != ti]
    return {"t": t, "positions": data[:, cols], "joint_names": [header[i] for i in cols]}


def read_plan_file(path: str) -> dict:
    """A trajectory {joint_names, t, positions, velocities?} from .json (a plan as `plan --out` or `--json` wrote
    it, or {joint_names, t, positions}) or .npz/.csv (t and one column per joint, as `plan --out` writes)."""
    p = Path(path)
    if p.suffix.lower() == ".json":
        try:
            plan = json.loads(p.read_text())
        except FileNotFoundError:
            raise SystemExit(f"motiond: {p}: no such file") from None
        except json.JSONDecodeError as e:
            raise SystemExit(f"motiond: {p}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
        if not isinstance(plan, dict) or not all(k in plan for k in ("joint_names", "t", "positions")):
            raise SystemExit(f"motiond: {p}: a plan needs joint_names, t and positions")
        return {k: plan[k] for k in ("joint_names", "t", "positions", "velocities", "accelerations")
                if plan.get(k) is not None}
    if p.suffix.lower() == ".npz" and p.exists():
        with np.load(p, allow_pickle=False) as z:
            if "velocities" in z and "joint_names" in z:
                return {"joint_names": [str(x) for x in z["joint_names"]], "t": z["t"].astype(float),
                        "positions": z["positions"].astype(float), "velocities": z["velocities"].astype(float)}
    demo = read_demo_file(path)
    return {"joint_names": demo["joint_names"], "t": demo["t"], "positions": demo["positions"]}


def write_model(reply: dict, out: str) -> None:
    """``models get --out``: .mpk (msgpack, arrays as typed arrays: compact, exact) or .json (arrays as lists).
    ``models put FILE`` reads either back."""
    from ..codec import pack
    if Path(out).suffix.lower() == ".mpk":
        Path(out).write_bytes(pack(reply))
    elif Path(out).suffix.lower() == ".json":
        Path(out).write_text(json.dumps(jsonable(reply)))
    else:
        raise SystemExit(f"motiond: --out {out}: a model is written as .mpk (msgpack) or .json")


def read_model_file(path: str) -> dict:
    p = Path(path)
    if not p.exists():
        raise SystemExit(f"motiond: {p}: no such file")
    if p.suffix.lower() == ".mpk":
        from ..codec import unpack
        try:
            out = unpack(p.read_bytes(), 1 << 31)
        except Exception as e:  # noqa: BLE001 - not msgpack
            raise SystemExit(f"motiond: {p}: not a model file models get --out wrote ({e})") from None
    else:
        try:
            out = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise SystemExit(f"motiond: {p}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    if not isinstance(out, dict) or "model" not in out or "data" not in out:
        raise SystemExit(f"motiond: {p}: a model file holds {{model, data}} (what models get --out writes)")
    return {"model": out["model"], "data": out["data"]}


def write_plan(reply: dict, out: str) -> None:
    """The plan to ``out``, in the format its suffix names: .npz, .csv or .json."""
    r = decode(reply)
    suffix = Path(out).suffix.lower()
    if suffix == ".csv":
        header = ",".join(["t", *r["joint_names"]])
        np.savetxt(out, np.column_stack([r["t"], r["positions"]]), delimiter=",", header=header, comments="")
    elif suffix == ".json":
        Path(out).write_text(json.dumps(jsonable(r)))
    elif suffix == ".npz":
        with open(out, "wb") as f:       # a file object: numpy does not append .npz to the name
            np.savez(f, t=r["t"], positions=r["positions"], velocities=r["velocities"],
                     accelerations=r["accelerations"], joint_names=np.array(r["joint_names"]))
    else:
        raise SystemExit(f"motiond: --out {out}: unknown format {suffix or '(no suffix)'}; use .npz, .csv or .json")
