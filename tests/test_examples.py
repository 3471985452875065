"""The example plugins (examples/, a distribution of its own) installed and driven over Zenoh, and the
plugin guide that shows them (docs/plugins.md): each kind's example is there verbatim, under 50 lines."""

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from daemon import codec
from daemon.client import RemoteError
from tests.conftest import client_when_up, endpoint

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "motiond_examples"
KINDS = {"minjerk.py": "learner", "planar.py": "robot", "echo.py": "simulator", "csv_lines.py": "input"}


def test_the_guide_shows_each_example_whole_and_each_is_under_50_lines():
    guide = (ROOT / "docs" / "plugins.md").read_text()
    for name in KINDS:
        code = (EXAMPLES / name).read_text()
        assert len(code.splitlines()) < 50, name
        assert code.strip() in guide, f"docs/plugins.md does not show examples/motiond_examples/{name} as it is"


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """``pip install ./examples`` into a folder of its own (no download: motiond itself is already here)."""
    site = tmp_path_factory.mktemp("site")
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "-q",
                          "--target", str(site), str(ROOT / "examples")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert list(site.glob("motiond_examples-*.dist-info"))
    return site


@pytest.fixture
def daemon_with_examples(installed, tmp_path):
    ep = endpoint()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(installed), str(ROOT)])}
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir", str(tmp_path / "data"),
                             "--simulate", "planar:echo", "--rerun", "off"], cwd=str(tmp_path), env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        with client_when_up(ep) as c:
            yield c
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_the_four_example_plugins_teach_and_move_the_planar_arm(daemon_with_examples):
    c = daemon_with_examples
    info = c.call("info")
    assert "planar" in info["robots"] and "minjerk" in info["learners"]
    assert "echo" in info["simulators"] and "csv_lines" in info["inputs"]
    arm = c.call("robots/planar/describe")
    assert arm["joint_names"] == ["shoulder", "elbow"] and arm["end_effector"] == "tip"

    # the input: CSV lines on a topic of its own, header first; a bad row is rejected, not fatal
    rec = c.call("record/start", {"robot": "planar", "input": "csv_lines", "source": "teach", "label": "reach"})
    assert rec["topic"] == "motiond/inputs/teach/csv"
    time.sleep(0.3)
    lines = ["t,shoulder,elbow"] + [f"{t:.3f},{0.8 * t / 2:.4f},{-0.5 * t / 2:.4f}" for t in np.linspace(0, 2, 41)]
    for line in lines[:5] + ["0.5,abc,1"] + lines[5:]:
        c.bus.publish(rec["topic"], codec.pack({"line": line}))
        time.sleep(0.005)
    time.sleep(0.5)
    stop = c.call("record/stop", {"session": rec["session"], "smoothing": {"method": "none"}})
    assert stop["demo"]["rejected"] == 1 and stop["demo"]["received"] == 42      # header + 41 rows
    demo = codec.decode_arrays(c.call("demos/get", {"id": stop["demo"]["id"]}))
    assert demo["joint_names"] == ["shoulder", "elbow"] and demo["positions"].shape == (41, 2)

    # the learner: min-jerk to a new goal; the core checks its plan and the gate checks the robot
    model = c.call("learn", {"learner": "minjerk", "demos": [stop["demo"]["id"]]})["model"]
    with pytest.raises(RemoteError, match="t0"):
        c.call("plan", {"model": model["id"], "t0": 0.5})
    plan = codec.decode_arrays(c.call("plan", {"model": model["id"], "start": [0.0, 0.0], "goal": [1.0, -0.8], "duration": 1.5}))
    assert plan["check"]["ok"], plan["check"]
    assert np.allclose(plan["positions"][-1], [1.0, -0.8])

    # the robot and the simulator: the echo simulator goes where the executor sends it
    states = []
    sub = c.bus.subscribe("motiond/robots/planar/joint_states", lambda p, k: states.append(codec.unpack(p, 1 << 20)))
    c.call("execute", {"plan": plan["id"], "target": "planar"})
    deadline = time.time() + 10
    while time.time() < deadline and not (states and np.allclose(states[-1]["positions"], [1.0, -0.8], atol=1e-6)):
        time.sleep(0.05)
    c.bus.unsubscribe(sub)
    assert np.allclose(states[-1]["positions"], [1.0, -0.8], atol=1e-6)
