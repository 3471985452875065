"""The rerun recording of a record → learn → plan → check → execute run, read back."""

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader

from daemon.codec import as_array
from tests.test_record_execute import DEFAULT, PANDA


def test_recording_holds_demos_plans_checks_and_executions(tmp_path):
    from daemon.client import Client
    from tests.conftest import start_daemon
    d, ep = start_daemon(tmp_path / "data", simulate=["panda"], sim_rate=100.0, rerun={"mode": "save"})
    try:
        with Client([ep], timeout=30) as c:
            t = np.linspace(0, 1.0, 51)
            q = DEFAULT + np.outer(t, [0.3, 0.1, 0, 0.1, 0, 0, 0])
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": q})["id"]
            c.call("learn", {"learner": "dmp", "demos": [demo]})
            plan = c.call("plan", {"dt": 0.05})
            cube = [[x, y, z] for x in (0, 0.1) for y in (0, 0.1) for z in (0, 0.1)]
            c.call("scene/add", {"obstacles": [
                {"name": "ball", "shape": "sphere", "size": [0.05], "pose": {"position": [-0.5, 0, 0.3],
                                                                             "orientation": [0, 0, 0, 1]}},
                {"name": "hull", "shape": "mesh", "vertices": cube, "pose": {"position": [-0.4, 0.4, 0.2],
                                                                             "orientation": [0, 0, 0, 1]}}]})
            box = {"name": "crate", "shape": "box", "size": [0.3, 0.3, 0.3],
                   "pose": {"position": [0.3, 0.1, 0.5], "orientation": [0, 0, 0, 1]}}
            bad = c.call("plan", {"obstacles": [box]})
            ex = c.call("execute", {"plan": plan["id"], "target": "panda"})
            time.sleep(ex["duration"] + 0.5)
            refined = c.call("refine", {"episodes": 10, "exploration": 0.05, "rewards": [
                {"term": "via", "frame": "panda_hand_tcp", "t": 0.5, "point": [0.35, 0.05, 0.45]}]})
        assert d.viz.flush(timeout=120)   # under a loaded parallel run the child can lag by > 10 s
    finally:
        d.stop()
    rrd = tmp_path / "data" / "motiond.rrd"
    store = RrdReader(str(rrd)).store()
    paths = set(store.schema().entity_paths())
    for p in (f"/demos/{demo}/joints/panda_joint1", f"/demos/{demo}/ee_path", f"/plans/{plan['id']}/joints/panda_joint1",
              f"/plans/{plan['id']}/ee_path", f"/checks/{plan['id']}/verdict", f"/checks/{bad['id']}/collisions",
              f"/executions/{ex['execution']}/index"):
        assert p in paths, p
    assert any(p.startswith("/robots/panda/") for p in paths)
    assert any(p.startswith(f"/checks/{bad['id']}/links/panda_") for p in paths)    # the colliding links, in red
    for g in {c[k] for c in bad["check"]["collisions"] for k in ("a", "b")}:
        if "finger" in g:                                    # primitives (the finger boxes) are drawn too
            assert f"/checks/{bad['id']}/links/{g}" in paths, g
    assert {"/scene/panda/ball", "/scene/panda/hull"} <= paths           # the scene, where it is
    # issue 45.13: the check's own obstacles beside its verdict (the red links collided with something drawn)
    assert f"/checks/{bad['id']}/obstacles/crate" in paths, sorted(p for p in paths if p.startswith("/checks/"))
    rid = refined["model"]["id"]                                          # refinement: returns, targets, the plan
    assert {f"/refine/{rid}/return", f"/refine/{rid}/targets", f"/plans/{rid}-refined/ee_path"} <= paths, \
        sorted(p for p in paths if "refine" in p)
    # the execution replays on wall_time: panda_joint1's transforms carry wall-clock rows
    chunks = [ch for ch in RrdReader(str(rrd)).store().stream().to_chunks()
              if ch.entity_path == "/robots/panda/joints/panda_joint1"]
    assert any("wall_time" in ch.timeline_names for ch in chunks)
    rerun = Path(sys.executable).parent / "rerun"
    out = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120,
                         env={"CI": "true", "PATH": str(rerun.parent)})
    assert out.returncode == 0, out.stderr
    assert not bad["check"]["ok"] and as_array(plan["positions"], "p").shape[1] == 7


def chunks_by_path(rrd: Path) -> dict:
    out: dict = {}
    for ch in RrdReader(str(rrd)).store().stream().to_chunks():
        out.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return out


def column(batches, name):
    vals = []
    for rb in batches:
        if name in rb.schema.names:
            vals.extend(rb.column(name).to_pylist())
    return vals


def test_values_in_the_recording_match_what_was_served(tmp_path):
    """Read chunk contents back: joint curves, robot joint transforms, model insides, limit points."""
    from daemon.client import Client
    from tests.conftest import start_daemon
    from tests.test_motion_library import demos_of, wire
    from tests.test_promp import skill
    d, ep = start_daemon(tmp_path / "data", rerun={"mode": "save"})
    try:
        with Client([ep], timeout=30) as c:
            t = np.linspace(0, 1.0, 51)
            q = DEFAULT + np.outer(t, [0.3, 0.1, 0, 0.1, 0, 0, 0])
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": q})["id"]
            dmp = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
            plan = c.call("plan", {"dt": 0.05})
            fast = c.call("plan", {"dt": 0.01, "duration": 0.05, "goal": (DEFAULT + 1.0).tolist(),
                                   "timing": "exact"})                 # too fast, as asked: its check fails
            lib_ids = [c.call("demos/add", wire(x))["id"] for x in demos_of(3)]
            lib = c.call("learn", {"learner": "motion_library", "demos": lib_ids, "params": {"samples": 40}})
            probe = wire(demos_of(1, seed=7)[2])
            whole = c.call("recognize", {"model": lib["model"]["id"], "demo": probe})
            half = c.call("recognize", {"model": lib["model"]["id"], "demo": {**probe, "t": probe["t"][:60],
                                                                             "positions": probe["positions"][:60]},
                                        "fraction": 0.5})
            pro_ids = [c.call("demos/add", {"t": x.t, "joint_names": x.joint_names, "positions": x.positions})["id"]
                       for x in skill(4)]
            pro = c.call("learn", {"learner": "promp", "demos": pro_ids})
        assert d.viz.flush(timeout=120)
    finally:
        d.stop()
    rrd = tmp_path / "data" / "motiond.rrd"
    by = chunks_by_path(rrd)
    # the plan's joint curve holds the plan's values, on plan_time
    X = as_array(plan["positions"], "p")
    got = np.array([v[0] for v in column(by[f"/plans/{plan['id']}/joints/panda_joint1"], "Scalars:scalars")])
    np.testing.assert_allclose(got, X[:, 0])
    # the robot is animated: one transform per plan point for panda_joint1 (+ the default pose, the demo)
    tf = by["/robots/panda/joints/panda_joint1"]
    assert sum(rb.num_rows for rb in tf) >= len(X)
    visuals = [p for p in by if p.startswith("/robots/panda/visual_geometries/")]
    assert len(visuals) >= 10                                      # every link shows (the .dae ones as STL)
    frames = column(tf, "Transform3D:child_frame")
    assert frames and all(f[0] == "panda/panda_link1" for f in frames)            # frames prefixed per robot
    # model insides: learned forcing term vs target, phase, bases; eigenforces and spectrum; ProMP mean ± std
    for p in (f"/models/{dmp}/phase", f"/models/{dmp}/bases", f"/models/{dmp}/forcing/panda_joint1/learned",
              f"/models/{dmp}/forcing/panda_joint1/target", f"/models/{lib['model']['id']}/all/spectrum",
              f"/models/{lib['model']['id']}/all/eigenforces/0/x", f"/models/{pro['model']['id']}/j0/upper"):
        assert p in by, p
    # recognitions: the distance to each label (the library's label order) per call, on the recognition timeline
    rec = f"/recognitions/{lib['model']['id']}"
    steps = column(by[f"{rec}/distances"], "recognition")
    bars = [b for _, b in sorted(zip(steps, column(by[f"{rec}/distances"], "BarChart:values")))]
    assert sorted(steps) == [0, 1]
    labels = lib["fit"]["labels"]
    for served, got in zip((whole, half), bars):
        want = {sc["label"]: sc["distance"] for sc in served["scores"]}
        np.testing.assert_allclose(got[0]["buffer"], [want[x] for x in labels])     # a tensor: shape, buffer
    verdicts = [v for _, v in sorted(zip(column(by[f"{rec}/verdict"], "recognition"),
                                         column(by[f"{rec}/verdict"], "TextLog:text")))]
    verdicts = [v[0] if isinstance(v, list) else v for v in verdicts]
    assert verdicts[0].startswith(f"{whole['label']} (kernel, from 100 % of the movement)"), verdicts
    assert "goal" in verdicts[1] and "from 50 %" in verdicts[1], verdicts
    phase = [v[0] for v in column(by[f"/models/{dmp}/phase"], "Scalars:scalars")]
    assert phase[0] == 1.0 and abs(phase[-1] - 0.01) < 1e-9
    # the too-fast plan's velocity violations are points on the joint curves at the violating times
    assert not fast["check"]["ok"]
    lim = [p for p in by if p.startswith(f"/checks/{fast['id']}/limits/") and not p.endswith("/why")]
    assert lim and column(by[lim[0]], "plan_time")


def test_dae_visuals_are_replaced_by_collision_meshes(tmp_path):
    from daemon.viz import displayable_urdf
    from plugins.robots import PRESETS
    from plugins.robots.urdf import erd_share
    src = erd_share() / "example-robot-data" / "robots" / PRESETS["panda"]["urdf"]
    assert ".dae" in src.read_text()
    out = displayable_urdf(src, tmp_path / "panda.urdf")
    text = out.read_text()
    assert ".dae" not in text and text.count("<visual>") >= 10 and "collision/link1.stl" in text


def test_the_logging_process_idles_but_while_someone_waits_and_the_daemon_outlives_it(tmp_path):
    """Every thread of the rerun process runs at nice 10, under SCHED_IDLE where the daemon may take it out again
    (root, or RLIMIT_NICE allowing it): a plan's round trip with rerun saving was ~1 ms longer on 2 cores under
    nice 10 alone. Someone waiting for the recording (a flush: a test, the demo, the stop) puts every thread back
    to the normal policy; the process returns to idle once it has acknowledged the flush. And when the process
    dies, the daemon serves on without it."""
    import os
    import resource

    from daemon.client import Client
    from tests.conftest import start_daemon, wave_demo
    d, ep = start_daemon(tmp_path / "data", rerun={"mode": "save"})
    try:
        pid = d.viz._proc.pid

        def policies():
            return {os.sched_getscheduler(int(tid)) for tid in os.listdir(f"/proc/{pid}/task")}

        def settles(expected):
            deadline = time.monotonic() + 20
            while (os.getpriority(os.PRIO_PROCESS, pid), policies()) != (10, expected) and time.monotonic() < deadline:
                time.sleep(0.05)
            return os.getpriority(os.PRIO_PROCESS, pid) == 10 and policies() == expected
        idle = {os.SCHED_IDLE} if os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_NICE)[0] >= 10 \
            else {os.SCHED_OTHER}
        assert settles(idle)                       # as it starts
        d.viz._hurry()
        assert policies() == {os.SCHED_OTHER}      # someone waits: at once, whether the child runs or not
        assert d.viz.flush(timeout=60)
        assert settles(idle)                       # acknowledged: idle again
        with Client([ep], timeout=30) as c:
            d.viz._proc.kill()
            d.viz._proc.wait(10)
            demo = c.call("demos/add", wave_demo())["id"]
            c.call("learn", {"learner": "dmp", "demos": [demo]})
            assert c.call("plan", {"dt": 0.05})["stop_reason"] == "duration"
            d.viz.flush(timeout=1)          # returns at once: logging is off now
    finally:
        d.stop()


def test_a_huge_plan_is_drawn_thinned_with_every_finding_it_names():
    """A 600,000-point plan grew the rerun recording by 30 MB; it is drawn with ≤ 4,000 points and the points its
    check names, renumbered so each finding still marks the same configuration."""
    from daemon.viz import MAX_VIEW_POINTS, thin_plan
    T = 600_000
    t = np.arange(T) * 1e-3
    X = np.stack([np.sin(t), np.cos(t)], axis=1)
    check = {"ok": False, "collisions": [{"index": 123_457, "time": t[123_457], "a": "x", "b": "y"}],
             "limit_violations": [{"index": 599_998, "joint": "j1", "kind": "position", "value": 1.0, "limit": 0.9}]}
    view = thin_plan({"t": t, "joint_names": ["j0", "j1"], "positions": X, "check": check})
    assert len(view["t"]) <= MAX_VIEW_POINTS + 3 and view["t"][-1] == t[-1]
    for f, orig in ((view["check"]["collisions"][0], 123_457), (view["check"]["limit_violations"][0], 599_998)):
        assert view["t"][f["index"]] == t[orig] and np.array_equal(view["positions"][f["index"]], X[orig])
    many = thin_plan({"t": t[:10], "joint_names": ["j0", "j1"], "positions": X[:10],
                      "check": {"ok": False, "collisions": [{"index": 1}] * 5000, "limit_violations": []}})
    assert len(many["check"]["collisions"]) == 200


def test_a_goal_switch_is_drawn_old_and_new_remainders(tmp_path):
    """executions/<id>/retarget: rerun shows each switch, the remainder the execution had and the one it has.
    What is judged is the drawing: the staleness stop is tested in tests/realtime/test_retarget.py, and here its
    bound is 0.5 s (in the parallel part of the suite the simulated joint states once went stale, 103 ms, and the
    execution stopped before its goal could switch)."""
    from daemon.client import Client
    from tests.conftest import start_daemon
    from tests.test_safe_execution import quintic
    d, ep = start_daemon(tmp_path / "data", simulate=["panda"], sim_rate=100.0, rerun={"mode": "save"},
                         execution={"stale_after": 0.5})
    try:
        with Client([ep], timeout=30) as c:
            t, q, _ = quintic(np.asarray(DEFAULT), np.asarray(DEFAULT) + [0.4, 0.2, 0, 0.2, 0, 0, 0], 2.0, 101)
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": q})["id"]
            c.call("learn", {"learner": "dmp", "demos": [demo]})
            plan = c.call("plan", {"dt": 0.01})
            ex = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
            time.sleep(0.5)
            r = c.call(f"executions/{ex}/retarget", {"goal": (q[-1] + [0.1, -0.05, 0, 0, 0, 0, 0]).tolist()})
            assert r["switched"], r
            time.sleep(2.0)
        assert d.viz.flush(timeout=120)
    finally:
        d.stop()
    paths = set(RrdReader(str(tmp_path / "data" / "motiond.rrd")).store().schema().entity_paths())
    assert {f"/executions/{ex}/retarget/1/old/ee_path", f"/executions/{ex}/retarget/1/new/ee_path"} <= paths, \
        sorted(p for p in paths if "executions" in p)
