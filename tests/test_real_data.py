"""Real recordings loaded with their real times (issue 22): the one EPFL loader every bench and test uses."""

import numpy as np

from tests.conftest import need_shared
from tests.test_record_execute import sim  # noqa: F401 - a daemon with a simulated panda at 100 Hz


def test_the_epfl_loader_gives_recording_holes_their_real_duration():
    """The files skip rows (one-step jumps of up to ~10 cm); taken as arange · dt they became 10 m/s jumps and a
    bench's start point sat 0.28 m RMS from the demo it came from. With the real times no demo moves faster,
    between two rows, than twice the fastest velocity the file itself stores for it."""
    need_shared("epfl_kuka_3d_kinesthetic")
    from benches.bench_refine import load_demos
    from benches.data import epfl_file, epfl_files
    files = epfl_files()
    assert len(files) >= 7
    n = 0
    for f in files:
        raw = epfl_file(f)
        for demo, (_, _, V) in zip(load_demos(f, label=f.stem), raw):
            speed = np.linalg.norm(np.diff(demo.positions, axis=0), axis=1) / np.diff(demo.t)
            assert speed.max() <= 2.0 * np.linalg.norm(V, axis=1).max() + 1e-6, (f.stem, speed.max())
            n += 1
    assert n == 86


def test_a_library_plan_without_start_starts_where_the_robot_is(sim):
    """A motion library's movements are start-shifted: a plan without start began at all zeros (the panda's joint 4
    may not be 0) and failed the gate. It now starts at the robot's measured joints; with no state it says so."""
    from tests.test_safe_execution import DEFAULT, PANDA, put, quintic
    d, c = sim
    put(d, DEFAULT)
    ids = []
    for k in range(4):
        t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.3, 0.1, 0, 0.2, 0, 0, 0]) * (1 + 0.1 * k), 1.0, 51)
        ids.append(c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X,
                                        "label": "reach" if k < 2 else "other"})["id"])
    c.call("learn", {"learner": "motion_library", "demos": ids, "params": {"d": 2, "samples": 20}})
    plan = c.call("plan", {"label": "reach"})
    from daemon.codec import as_array
    q = as_array(plan["positions"], "p")
    measured = d.simulators["panda"].state()["positions"][:7]
    assert np.abs(q[0] - measured).max() < 1e-6 and plan["check"]["ok"], plan["check"].get("first_failure")
