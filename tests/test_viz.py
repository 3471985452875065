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
    d, ep = start_daemon(tmp_path / "data", simulate=["panda"], sim_rate=100.0)
    try:
        with Client([ep], timeout=30) as c:
            t = np.linspace(0, 1.0, 51)
            q = DEFAULT + np.outer(t, [0.3, 0.1, 0, 0.1, 0, 0, 0])
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": q})["id"]
            c.call("learn", {"learner": "dmp", "demos": [demo]})
            plan = c.call("plan", {"dt": 0.05})
            box = {"name": "crate", "shape": "box", "size": [0.3, 0.3, 0.3],
                   "pose": {"position": [0.3, 0.1, 0.5], "orientation": [0, 0, 0, 1]}}
            bad = c.call("plan", {"obstacles": [box]})
            ex = c.call("execute", {"plan": plan["id"], "target": "panda"})
            time.sleep(ex["duration"] + 0.5)
        d.viz.flush()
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
    rerun = Path(sys.executable).parent / "rerun"
    out = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120,
                         env={"CI": "true", "PATH": str(rerun.parent)})
    assert out.returncode == 0, out.stderr
    assert not bad["check"]["ok"] and as_array(plan["positions"], "p").shape[1] == 7
