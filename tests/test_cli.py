"""The CLI client and `motiond run`: the daemon as a real process; the client commands in this process (``cli``)
except where the process itself is what is tested (no daemon, a bad config, the README's walkthrough)."""

import contextlib
import io
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from daemon.client import Client
from tests.conftest import endpoint, reach_demo


def run(*args, timeout=60):
    """``motiond ARGS`` as a process."""
    return subprocess.run([sys.executable, "-m", "daemon", *args], capture_output=True, text=True, timeout=timeout)


def cli(*args):
    """``motiond ARGS`` as the CLI's ``main`` in this process, its stdout, stderr and exit code captured: the same
    parsing, calls, output and codes without a Python start and its imports per command (~0.4 s of CPU each,
    60 of them). What only a process shows (zenoh's own stderr, the exit) is tested with ``run``."""
    from daemon import cli as motiond
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = motiond.main(list(args))
        except SystemExit as e:                   # argparse: 2 after its message; sys.exit(msg): 1
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            if isinstance(e.code, str):
                print(e.code, file=sys.stderr)
    return subprocess.CompletedProcess(["motiond", *args], code, out.getvalue(), err.getvalue())


def test_run_serves_and_stops_on_sigterm(tmp_path):
    ep = endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir", str(tmp_path),
                             "--namespace", "lab/cell1/motiond", "--rerun", "off"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.time() + 30
        while time.time() < deadline:
            try:
                with Client([ep], namespace="lab/cell1/motiond", timeout=2) as c:
                    if c.call("info")["protocol"] == 1:
                        break
            except Exception:  # noqa: BLE001 - not up yet
                time.sleep(0.2)
        else:
            raise AssertionError("daemon did not come up")

        assert not (tmp_path / "recordings").exists()          # --rerun off: no recording, no logging process
        csv = tmp_path / "reach.csv"
        d = reach_demo(T=100, n=2)
        np.savetxt(csv, np.column_stack([d["t"], d["positions"]]), delimiter=",", header="t,shoulder,elbow",
                   comments="")
        common = ["--connect", ep, "--namespace", "lab/cell1/motiond"]
        out = cli("demos", "add", str(csv), "--label", "reach", *common)
        assert out.returncode == 0, out.stderr
        demo_id = out.stdout.strip()
        assert demo_id.startswith("d-")
        out = cli("demos", "list", *common)
        assert demo_id in out.stdout and "reach" in out.stdout
        out = cli("learn", demo_id, "--param", "n_bases=30", *common)
        assert out.returncode == 0 and "learned m-" in out.stdout, out.stderr
        plan_file = tmp_path / "plan.npz"
        out = cli("plan", "--goal", "0.5,0.5", "--goal-tolerance", "0.001", "--out", str(plan_file), *common)
        assert out.returncode == 0 and "reached goal: True" in out.stdout, out.stdout + out.stderr
        assert np.abs(np.load(plan_file)["positions"][-1] - 0.5).max() <= 1e-3
        out = cli("plan", "--goal", "1,2,3", *common)
        assert out.returncode == 1 and "bad_request: goal: has 3 values, expected 2" in out.stderr
        out = cli("info", "--json", *common)
        assert '"protocol": 1' in out.stdout
        # a motion library from the command line: learn, update, recognize
        ids = []
        for k, amp in enumerate((0.5, 0.6, 1.0, 1.1)):
            path = tmp_path / f"stroke{k}.csv"
            tt = np.linspace(0, 1, 60)
            shape = np.sin(np.pi * tt) if k < 2 else np.sin(2 * np.pi * tt)
            np.savetxt(path, np.column_stack([tt, amp * tt, amp * shape]), delimiter=",", header="t,x,y", comments="")
            out = cli("demos", "add", str(path), "--label", "arc" if k < 2 else "wave", *common)
            ids.append(out.stdout.strip())
        out = cli("learn", ids[0], ids[2], "--learner", "motion_library", "--param", "d=2", "--param", "samples=30",
                  *common)
        assert out.returncode == 0 and "2 demos" in out.stdout, out.stdout + out.stderr
        lib = out.stdout.split()[1]
        out = cli("models", "update", lib, ids[1], ids[3], *common)
        assert out.returncode == 0, out.stderr
        out = cli("recognize", ids[3], "--model", lib, *common)
        assert out.returncode == 0 and out.stdout.startswith("wave  (kernel;"), out.stdout + out.stderr
        out = cli("recognize", ids[3], "--model", lib, "--method", "eigenforces", *common)
        assert out.returncode == 0 and out.stdout.startswith("wave  (eigenforces;"), out.stdout + out.stderr
        # the scene from a JSON file
        scene = tmp_path / "scene.json"
        scene.write_text('[{"name": "table", "shape": "box", "size": [1, 1, 0.05], '
                         '"pose": {"position": [0.5, 0, -0.03], "orientation": [0, 0, 0, 1]}}]')
        out = cli("scene", "add", str(scene), *common)
        assert out.returncode == 0 and "scene version 1: table" in out.stdout, out.stdout + out.stderr
        out = cli("scene", "get", *common)
        assert "table" in out.stdout and "box" in out.stdout
        out = cli("scene", "add", str(scene), *common)
        assert out.returncode == 1 and "conflict" in out.stderr
        out = cli("scene", "remove", "table", *common)
        assert out.returncode == 0 and "scene version 2: (empty)" in out.stdout
        (tmp_path / "broken.json").write_text("[{")
        out = cli("scene", "set", str(tmp_path / "broken.json"), *common)
        assert out.returncode != 0 and "not JSON" in out.stderr and "Traceback" not in out.stderr

        t0 = time.time()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert time.time() - t0 < 5
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_client_without_daemon_says_so():
    out = run("info", "--connect", endpoint(), "--timeout", "2")
    assert out.returncode == 3 and "cannot reach a daemon" in out.stderr and "Traceback" not in out.stderr


def test_bad_config_is_a_clear_error(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("colour = 'red'\n")
    out = run("run", "--config", str(f))
    assert out.returncode == 2 and "unknown config key(s) ['colour']" in out.stderr


def test_env_is_clean():
    assert "MOTIOND_PLUGINS" not in os.environ


def test_csv_problems_are_one_line_each(tmp_path):
    cases = {
        "missing.csv": (None, "no such file"),
        "cell.csv": ("t,a,b\n0,1,2\n1,3\n", "row 3 has 2 cells"),
        "abc.csv": ("t,a\n0,1\n1,abc\n", "row 3, column 2 (a): 'abc' is not a number"),
        "semi.csv": ("t;a;b\n0;1;2\n", "separator looks like ';'"),
        "header.csv": ("t,a,b\n", "a header and no data rows"),
        "notime.csv": ("a,b\n0,1\n1,2\n", "no time column"),
    }
    for name, (text, words) in cases.items():
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        out = cli("demos", "add", str(path), "--connect", endpoint())
        assert out.returncode != 0 and words in out.stderr and "Traceback" not in out.stderr, (name, out.stderr)
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    from daemon.cli import read_demo_file
    d = read_demo_file(str(tmp_path / "notime.csv"), dt=0.5)
    assert d["t"].tolist() == [0.0, 0.5] and d["joint_names"] == ["a", "b"]


def test_out_writes_the_name_given_and_an_unknown_suffix_is_refused(tmp_path):
    from daemon.cli.files import write_plan as _write_plan
    reply = {"t": np.array([0.0, 1.0]), "positions": np.zeros((2, 1)), "velocities": np.zeros((2, 1)),
             "accelerations": np.zeros((2, 1)), "joint_names": ["a"]}
    for name in ("p.npz", "p.csv", "p.json"):
        _write_plan(reply, str(tmp_path / name))
        assert (tmp_path / name).exists()
    assert not (tmp_path / "p.npz.npz").exists()
    out = cli("plan", "--out", str(tmp_path / "plan.txt"), "--connect", endpoint())
    assert out.returncode == 2 and "unknown format .txt" in out.stderr


def test_no_daemon_gives_a_hint_without_a_rust_path():
    out = run("info", "--connect", endpoint(), "--timeout", "3")
    assert out.returncode != 0 and ".rs" not in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_an_unsafe_plan_says_why_and_exits_non_zero(daemon, client):
    """`motiond plan` into an obstacle printed UNSAFE and exited 0; the reason showed only with --json."""
    from tests.test_safe_execution import DEFAULT, PANDA, ee, quintic, sphere
    panda = daemon.robots.get("panda")
    t, X, _ = quintic(DEFAULT, DEFAULT + [0.6, 0.3, 0, 0.3, 0, 0, 0], 1.0, 51)
    demo = client.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    client.call("learn", {"learner": "dmp", "demos": [demo]})
    client.call("scene/add", {"obstacles": [sphere("box1", ee(panda, PANDA, X[25])[0], 0.06)]})
    out = cli("plan", "--connect", daemon.cfg.listen[0])
    assert out.returncode == 4, (out.returncode, out.stdout, out.stderr)
    assert "UNSAFE" in out.stdout and "motiond: unsafe: " in out.stderr and "hits box1 at t = " in out.stderr


def test_the_readmes_shell_walkthrough_runs_as_written(tmp_path):
    """record → learn → plan → check → execute → refine from a shell, the README's block exactly as written (a
    daemon with a simulated panda on a free port; MOTIOND_CONNECT points the commands at it)."""
    import re
    from pathlib import Path
    from tests.conftest import client_when_up
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    block = re.search(r"\*\*Teach and repeat from a shell\.\*\*.*?```sh\n(.*?)```", readme, re.S).group(1)
    ep = endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir",
                             str(tmp_path / "data"), "--simulate", "panda"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        client_when_up(ep).close()
        bindir = Path(sys.executable).parent
        env = {**os.environ, "MOTIOND_CONNECT": ep, "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}"}
        shutil_out = tmp_path / "plan.json"
        out = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=root, env=env, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stdout + out.stderr
        text = out.stdout
        assert re.search(r"e-\w+: done", text), text                         # both executions ran to done
        assert len(re.findall(r"e-\w+: done", text)) == 2, text
        assert "safe" in text and "refined m-" in text, text
        with Client([ep], timeout=10) as c:
            demos = c.call("demos/list")["demos"]
            assert len(demos) == 1 and demos[0]["label"] == "reach" and demos[0]["robot"] == "panda"
            demo = c.call("demos/get", {"id": demos[0]["id"]})
            assert demo["joint_names"] == [f"panda_joint{i}" for i in range(1, 8)]   # the arm group, no finger
        assert (root / "plan.json").exists() or shutil_out.exists()
    finally:
        (Path(__file__).resolve().parents[1] / "plan.json").unlink(missing_ok=True)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)


def test_every_service_has_a_command(tmp_path):
    """No CLI for record, check, plans, robots describe or models put; `models get` wrote a file no command imported;
    a CSV demo added without --robot was never gated and its plan said only 'not checked'."""
    from tests.conftest import start_daemon
    daemon, address = start_daemon(tmp_path / "data", simulate=["panda"])
    client = Client([address], timeout=30)
    try:
        _every_service(daemon, client, tmp_path)
    finally:
        client.close()
        daemon.stop()


def _every_service(daemon, client, tmp_path):
    from tests.test_safe_execution import DEFAULT, PANDA, quintic
    ep = ["--connect", daemon.cfg.listen[0]]
    t, X, _ = quintic(DEFAULT, DEFAULT + [0.3, 0.1, 0, 0.2, 0, 0, 0], 1.0, 51)
    csv = tmp_path / "reach.csv"
    np.savetxt(csv, np.column_stack([t, X]), delimiter=",", header=",".join(["t", *PANDA]), comments="")
    out = cli("demos", "add", str(csv), *ep, "--json")
    assert out.returncode == 0 and '"robot": "panda"' in out.stdout, out.stdout + out.stderr   # its joints: panda's
    demo = client.call("demos/list", {"robot": "panda"})["demos"][-1]["id"]
    model = cli("learn", demo, "-q", *ep).stdout.strip()
    assert model.startswith("m-")
    planned = cli("plan", "--model", model, "-q", *ep)
    assert planned.returncode == 0 and planned.stdout.strip().startswith("p-"), planned.stderr
    pid = planned.stdout.strip()
    listed = cli("plans", "list", "--model", model, *ep)
    assert pid in listed.stdout and "safe" in listed.stdout, listed.stdout
    assert cli("plans", "get", pid, "--out", str(tmp_path / "p.npz"), *ep).returncode == 0
    checked = cli("check", str(tmp_path / "p.npz"), "--robot", "panda", *ep)
    assert checked.returncode == 0 and checked.stdout.strip() == "safe", checked.stdout + checked.stderr
    bad = tmp_path / "bad.csv"
    Y = X.copy()
    Y[:, 3] = 0.5                                    # panda joint 4 must stay below −0.07
    np.savetxt(bad, np.column_stack([t, Y]), delimiter=",", header=",".join(["t", *PANDA]), comments="")
    refused = cli("check", str(bad), "--robot", "panda", *ep)
    assert refused.returncode == 4 and "panda_joint4" in refused.stderr, refused.stdout + refused.stderr
    described = cli("robots", "describe", "panda", *ep)
    assert described.returncode == 0 and "panda_joint4" in described.stdout and "groups:" in described.stdout
    # a model out to a binary file and back in
    f = tmp_path / "m.mpk"
    assert cli("models", "get", model, "--out", str(f), *ep).returncode == 0 and f.stat().st_size > 0
    put = cli("models", "put", str(f), "-q", *ep)
    assert put.returncode == 0 and put.stdout.strip().startswith("m-") and put.stdout.strip() != model, put.stderr
    # a recording started and cancelled
    rec = cli("record", "start", "--robot", "panda", "-q", *ep).stdout.strip()
    assert rec.startswith("r-"), rec
    cancelled = cli("record", "cancel", rec, *ep)
    assert cancelled.returncode == 0, cancelled.stderr
    # a demo whose joints are no robot's: the plan says why it was not checked
    client.call("demos/add", {"joint_names": ["a", "b"], "t": [0.0, 0.5, 1.0], "positions": [[0, 0], [1, 1], [2, 2]]})
    other = client.call("demos/list")["demos"][-1]["id"]
    loose_model = client.call("learn", {"learner": "dmp", "demos": [other]})["model"]["id"]
    loose = cli("plan", "--model", loose_model, *ep)
    assert "not checked: the model has no robot" in loose.stdout and "match 0 of the robots" in loose.stdout, \
        loose.stdout


def test_every_command_and_option_has_its_help_written():
    """The table of commands: each one's help and the help of each of its options and arguments (``--help`` is
    the reference a newcomer reads first)."""
    import argparse

    from daemon.cli import COMMANDS, build_parser
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(COMMANDS)
    missing = [f"{name} {a.dest}" for name, p in sub.choices.items() for a in p._actions
               if not isinstance(a, argparse._HelpAction) and not a.help]
    assert not missing, f"options without help: {missing}"
    assert all(c.help for c in COMMANDS.values())


def test_the_doors_a_newcomer_meets(tmp_path, daemon, client):
    """Issue 45.1–45.4 and 45.6, each as a newcomer met it: an endpoint without its protocol, exit codes of bad
    local input and of a start-state refusal, floods of values, -q on lists, a CSV short of a robot's joint."""
    ep = daemon.cfg.listen[0]
    out = cli("info", "--connect", ep.removeprefix("tcp/"))              # 1: 127.0.0.1:PORT
    assert out.returncode == 2 and f"did you mean tcp/{ep.removeprefix('tcp/')}" in out.stderr, out.stderr
    out = run("run", "--listen", "127.0.0.1:7447", timeout=60)
    assert out.returncode == 2 and "did you mean tcp/127.0.0.1:7447" in out.stderr and "Traceback" not in out.stderr
    out = cli("check", str(tmp_path / "nosuchfile.json"), "--robot", "panda", "--connect", ep)   # 2: bad input here
    assert out.returncode == 2 and "no such file" in out.stderr
    out = cli("plans", "get", "--connect", ep)
    assert out.returncode == 2 and "motiond plans get ID" in out.stderr
    t = np.linspace(0, 2, 101)
    X = np.tile([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398], (101, 1))
    X[:, 0] += 0.3 * t
    out = cli("execute", "--connect", ep, "--target", "panda", str(_csv(tmp_path / "far.csv", t, X + 0.5)))
    assert out.returncode == 4 and "unsafe" in out.stderr, (out.returncode, out.stderr)    # start state: exit 4
    six = _csv(tmp_path / "six.csv", t, X[:, :6], names=[f"panda_joint{i}" for i in range(1, 7)])
    out = cli("demos", "add", str(six), "--robot", "panda", "--connect", ep)              # 6: said, added
    assert out.returncode == 0 and "no column for panda_joint7" in out.stderr, out.stderr
    demo_id = out.stdout.strip()
    out = cli("demos", "get", demo_id, "--connect", ep)                                  # 3: one line, not 3,000
    assert out.returncode == 0 and len(out.stdout.splitlines()) == 1 and "101 samples" in out.stdout, out.stdout
    out = cli("demos", "list", "-q", "--connect", ep)                                   # 4: ids only
    assert out.stdout.split() == [d["id"] for d in client.call("demos/list")["demos"]]
    out = cli("info", "-q", "--connect", ep)
    assert out.stdout.strip() == daemon.cfg.name


def _csv(path, t, X, names=None):
    names = names or [f"panda_joint{i}" for i in range(1, X.shape[1] + 1)]
    np.savetxt(path, np.column_stack([t, X]), delimiter=",", header=",".join(["t", *names]), comments="")
    return path


def test_executions_events_and_joint_states_from_the_command_line(sim_daemon):
    """Issue 45.10: list, watch, retarget-refused and cancel an execution; tail events and joint states."""
    import json
    import threading
    d, ep = sim_daemon
    # the execution is only what the commands list, watch and cancel: a simulator thread held up by the suite's
    # load (252 ms once, in a full parallel run) must not end it as stale before they see it
    d.executor.opts["stale_after"] = 1.0
    common = ["--connect", ep]
    t = np.linspace(0, 6, 301)
    s = t / 6
    X = np.tile([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398], (301, 1))
    X[:, 0] += 0.5 * (10 * s**3 - 15 * s**4 + 6 * s**5)
    with Client([ep]) as c:
        eid = c.call("execute", {"plan": {"joint_names": [f"panda_joint{i}" for i in range(1, 8)], "t": t,
                                          "positions": X}, "target": "panda"})["execution"]
    out = cli("executions", "list", *common)
    assert out.returncode == 0 and eid in out.stdout and "running" in out.stdout, out.stdout
    assert cli("executions", "list", "-q", *common).stdout.split()[-1] == eid     # -q: ids
    out = cli("executions", "retarget", eid, "--goal", "0.1,0.2", *common)
    assert out.returncode == 1 and "sent inline" in out.stderr, (out.returncode, out.stderr)   # said why
    watched = {}                        # a process of its own: cli() redirects this process's stdout
    th = threading.Thread(target=lambda: watched.update(out=run("executions", "watch", eid, *common)))
    th.start()
    time.sleep(2.0)
    out = cli("executions", "cancel", eid, *common)
    assert out.returncode == 0 and "aborted" in out.stdout, out.stdout
    th.join(30)
    assert watched["out"].returncode == 5 and "aborted" in watched["out"].stdout.splitlines()[-1]
    out = cli("joint-states", "panda", "--count", "3", *common)
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert len(rows) == 3 and all(r["names"][0] == "panda_joint1" for r in rows)
    events = {}
    th = threading.Thread(target=lambda: events.update(out=cli("events", "--count", "1", *common)))
    th.start()
    time.sleep(0.5)
    with Client([ep]) as c:
        c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0], "positions": [[0.0], [1.0], [0.5]]})
    th.join(10)
    assert json.loads(events["out"].stdout.splitlines()[0])["event"] == "demo_added"


@pytest.fixture
def sim_daemon(tmp_path):
    from tests.conftest import start_daemon
    d, ep = start_daemon(tmp_path / "data", simulate=["panda"])
    try:
        time.sleep(0.3)
        yield d, ep
    finally:
        d.stop()


def test_a_scripts_model_does_not_break_this_shells_next_plan(tmp_path, daemon, client, monkeypatch):
    """Issue 45.11: a script's 2-DoF model became the daemon's active one and the user's next ``motiond plan
    --goal <7 values>`` failed. The CLI plans the model this shell last made active (its own file), a
    script's model only when asked (--model or $MOTIOND_MODEL); another shell has its own memory."""
    ep = daemon.cfg.listen[0]
    t = np.linspace(0, 1, 51)
    X = np.tile([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398], (51, 1))
    X[:, 0] += 0.3 * t
    demo = cli("demos", "add", str(_csv(tmp_path / "reach.csv", t, X)), "--robot", "panda", "--connect", ep, "-q")
    out = cli("learn", demo.stdout.strip(), "--connect", ep, "-q")
    mine = out.stdout.strip()
    assert out.returncode == 0 and mine.startswith("m-"), out
    # a script learns a 2-DoF model through the client: the daemon's active model is now the script's
    two = client.call("demos/add", {"joint_names": ["a", "b"], "t": t.tolist(),
                                    "positions": np.column_stack([t, -t]).tolist()})["id"]
    theirs = client.call("learn", {"learner": "dmp", "demos": [two]})["model"]["id"]
    assert client.call("models/list")["active"] == theirs
    goal = ",".join(str(x) for x in X[-1] + 0.05)
    out = cli("plan", "--goal", goal, "--connect", ep, "--json")
    assert out.returncode == 0, out.stderr
    import json
    assert json.loads(out.stdout)["model"] == mine
    out = cli("plan", "--goal", "0.5,-0.5", "--model", theirs, "--connect", ep, "--json", "--no-check")
    assert out.returncode == 0 and json.loads(out.stdout)["model"] == theirs, out.stderr
    monkeypatch.setenv("MOTIOND_SESSION", str(tmp_path / "another-shell.json"))    # another terminal
    out = cli("plan", "--goal", goal, "--connect", ep)
    assert out.returncode == 1 and "goal" in out.stderr, out.stderr
