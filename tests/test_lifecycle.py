"""What the outside testers found about the daemon's life (issue: hardened), one test each: start-up, the data
directory, the store, the recording, signals, the installed wheel. Each test starts a daemon of its own (in this
process or as ``motiond run``); split from tests/test_hardening.py, whose tests share one daemon."""

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from daemon.client import Client, RemoteError
from tests.conftest import endpoint, start_daemon

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = [0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398]


def run_daemon(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "daemon", "run", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_two_daemons_on_one_data_directory_and_a_port_in_use_are_one_line(tmp_path):
    d, ep = start_daemon(tmp_path / "data", rerun={"mode": "save"})
    try:
        out = run_daemon("--listen", endpoint(), "--data-dir", str(tmp_path / "data"))
        assert out.returncode == 2 and "in use by another motiond" in out.stderr, out.stderr
        assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
        t0 = time.monotonic()
        out = run_daemon("--listen", ep, "--data-dir", str(tmp_path / "other"))
        took = time.monotonic() - t0
        # said before the heavy imports (it took 3.4 s, a zenoh session later): within a second and a half
        assert out.returncode == 2 and f"listen: {ep} is already in use" in out.stderr, out.stderr
        assert took < 1.5, f"a port in use took {took:.2f} s to report"
        assert "Traceback" not in out.stderr and ".rs:" not in out.stderr
        # the first daemon's rerun process creates its file when it has started: at nice 10 beside four busy test
        # workers that took more than the 15 s this waited before; a flush is acknowledged after it (and lifts the
        # child's priority while it waits)
        assert d.viz.flush(timeout=60)
        assert len(list((tmp_path / "data" / "recordings").glob("*.rrd"))) == 1     # the other left no recording
    finally:
        d.stop()
    d, ep = start_daemon(tmp_path / "data", rerun={"mode": "save"})     # the lock went with the first daemon
    assert d.viz.flush(timeout=60)          # its rerun child has opened its file (beside busy workers: seconds)
    d.stop()
    runs = sorted((tmp_path / "data" / "recordings").glob("*.rrd"))
    assert len(runs) == 2 and all(p.stat().st_size > 0 for p in runs)   # a restart truncated nothing
    assert (tmp_path / "data" / "motiond.rrd").resolve() == max(runs, key=lambda p: p.stat().st_mtime)


def test_a_damaged_store_is_refused_in_one_line(tmp_path):
    d, ep = start_daemon(tmp_path / "data")
    with Client([ep]) as c:
        c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0], "positions": [[0.0], [1.0], [2.0]]})
    d.stop()
    db = tmp_path / "data" / "motiond.db"
    for damage in ("empty", "garbage"):
        if damage == "empty":
            saved = db.read_bytes()
            db.write_bytes(b"")
        else:
            ps = int.from_bytes(saved[16:18], "big")          # the header's page size: garbage over page 2
            db.write_bytes(saved[:ps] + b"\xde\xad" * (ps // 2) + saved[2 * ps:])
        out = run_daemon("--listen", endpoint(), "--data-dir", str(tmp_path / "data"))
        assert out.returncode == 2 and str(db) in out.stderr and "Traceback" not in out.stderr, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1
    # a truncated WAL: the daemon was killed with rows only in the WAL, and the WAL was then cut off
    import shutil
    shutil.rmtree(tmp_path / "data")
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", (ep2 := endpoint()), "--data-dir",
                             str(tmp_path / "data"), "--rerun", "off"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    from tests.conftest import client_when_up
    with client_when_up(ep2) as c:
        for k in range(5):
            c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0], "positions": [[0.0], [1.0], [k]]})
    proc.kill()
    proc.wait()
    wal = tmp_path / "data" / "motiond.db-wal"
    assert wal.exists() and wal.stat().st_size > 0
    wal.write_bytes(b"")
    out = run_daemon("--listen", endpoint(), "--data-dir", str(tmp_path / "data"))
    assert out.returncode == 2 and "fewer records than it did" in out.stderr and "Traceback" not in out.stderr, out.stderr
    db.write_bytes(b"this is not a database at all" * 100)
    out = run_daemon("--listen", endpoint(), "--data-dir", str(tmp_path / "data"))
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr


def test_the_store_has_a_schema_version(tmp_path):
    import sqlite3
    d, ep = start_daemon(tmp_path / "data")
    d.stop()
    with sqlite3.connect(tmp_path / "data" / "motiond.db") as db:
        assert db.execute("PRAGMA user_version").fetchone()[0] >= 1
        db.execute("PRAGMA user_version = 99")
    out = run_daemon("--listen", endpoint(), "--data-dir", str(tmp_path / "data"))
    assert out.returncode == 2 and "newer than this motiond" in out.stderr


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_signal_to_the_process_group_stops_in_2_s_and_the_recording_verifies(tmp_path, sig):
    import os
    import signal
    from pathlib import Path
    from tests.conftest import client_when_up
    ep = endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        with client_when_up(ep) as c:
            for k in range(5):
                c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0], "positions": [[0.0], [1.0], [k]]})
        time.sleep(0.5)
        t0 = time.perf_counter()
        os.killpg(proc.pid, getattr(signal, sig))         # what a terminal's Ctrl-C or systemd's stop does
        proc.wait(timeout=30)
        took = time.perf_counter() - t0
        err = proc.stderr.read()
        print(f"{sig}: stopped in {took:.2f} s")
        assert took < 2.0, f"stopping took {took:.1f} s"
        assert "KeyboardInterrupt" not in err and "Traceback" not in err, err
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    rrd = (tmp_path / "motiond.rrd").resolve()
    rerun = Path(sys.executable).parent / "rerun"
    out = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120,
                         env={"CI": "true", "PATH": str(rerun.parent)})
    assert out.returncode == 0, out.stderr


def test_the_wheel_carries_the_schemas(tmp_path):
    """A normal install answers requests: motiond installed from its wheel into a fresh virtual environment
    (no source tree on the path) serves a request that needs the schemas. The dependencies come from the
    test environment's site-packages through a .pth path entry (its editable install of motiond is not loaded),
    so the test needs no download."""
    import sysconfig
    import zipfile
    from pathlib import Path
    from tests.conftest import client_when_up
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                          str(tmp_path / "dist"), str(root)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    wheel = next((tmp_path / "dist").glob("motiond-*.whl"))
    assert "schemas/PlanRequest.json" in zipfile.ZipFile(wheel).namelist()
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = Path(subprocess.check_output([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                        text=True).strip())
    deps = sysconfig.get_paths()["purelib"]          # and the folders its .pth files add (cmeel: pin, coal)
    (site / "deps.pth").write_text("\n".join([deps] + [p for p in sys.path if p.startswith(deps + "/")]) + "\n")
    out = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
                         capture_output=True, text=True, timeout=300)
    if out.returncode != 0:       # pip too old for --python: unpack the wheel into the fresh site-packages
        zipfile.ZipFile(wheel).extractall(site)
    where = subprocess.check_output([str(py), "-c", "import daemon.schemas as s; print(s.SCHEMA_DIR)"], text=True,
                                    cwd=str(tmp_path)).strip()
    assert where.startswith(str(venv)), where
    ep = endpoint()
    proc = subprocess.Popen([str(py), "-m", "daemon", "run", "--listen", ep, "--data-dir", str(tmp_path / "data")],
                            cwd=str(tmp_path), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        with client_when_up(ep) as c:
            with pytest.raises(RemoteError) as e:
                c.call("plan", {"dt": "fast"})
            assert e.value.code == "bad_request" and e.value.message.startswith("dt")    # validated by the schemas
            assert c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0], "positions": [[0.0], [1.0], [2.0]]})
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_plans_are_kept_by_a_retention_policy(tmp_path):
    d, ep = start_daemon(tmp_path / "data", plans={"keep": 5}, simulate=["panda"])
    try:
        with Client([ep]) as c:
            t = np.linspace(0, 1, 51)
            q = np.array(DEFAULT) + np.outer(t, [0.3, 0.1, 0, 0.1, 0, 0, 0])
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": q})["id"]
            c.call("learn", {"learner": "dmp", "demos": [demo]})
            named = c.call("plan", {"name": "keeper"})["id"]
            executed = c.call("plan", {})["id"]
            time.sleep(0.15)
            c.call("execute", {"plan": executed, "target": "panda"})
            for _ in range(12):
                c.call("plan", {})
            plans = c.call("plans/list", {"limit": 100})["plans"]
            ids = [p["id"] for p in plans]
            assert len(plans) == 7 and named in ids and executed in ids          # 5 newest + named + executed
            assert c.call("plans/get", {"id": named})["name"] == "keeper"
            assert c.call("plans/delete", {"id": named})["id"] == named
            with pytest.raises(RemoteError) as e:
                c.call("plans/get", {"id": named})
            assert e.value.code == "not_found"
    finally:
        d.stop()


def test_closed_client_sessions_leave_no_memory_behind(tmp_path):
    """200 sessions that each send a 64 KB request and close: the daemon's RSS stays within 50 MB. (The cause
    was zenoh's shared-memory transport: a 16 MiB pool mapped per peer that sent >= 8 KB, kept after it left.)"""
    from tests.conftest import client_when_up

    def rss(pid):
        with open(f"/proc/{pid}/status") as f:
            return next(int(x.split()[1]) for x in f if x.startswith("VmRSS:")) / 1024
    ep = endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir", str(tmp_path),
                             "--rerun", "off"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        client_when_up(ep).close()
        t = np.linspace(0, 1, 4096)
        demo = {"joint_names": ["a", "b"], "t": t, "positions": np.stack([t, t], 1)}       # ~64 KB of float64
        for _ in range(10):                                                                # warm-up
            with Client([ep], timeout=10) as c:
                c.call("demos/add", demo)
        before = rss(proc.pid)
        for _ in range(200):
            with Client([ep], timeout=10) as c:
                c.call("demos/add", demo)
        time.sleep(0.5)
        grew = rss(proc.pid) - before
        assert grew < 50, f"RSS grew by {grew:.0f} MB over 200 sessions"
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_rerun_serve_is_not_exposed_unless_configured(tmp_path):
    from daemon.errors import ConfigError
    with pytest.raises(ConfigError, match="allow_remote"):
        start_daemon(tmp_path / "data", rerun={"mode": "serve", "port": 9999})
    from filelock import FileLock
    FileLock(str(tmp_path / "data" / "motiond.lock"), timeout=0).acquire()     # the failed start let it go


def test_a_recovery_that_fails_keeps_the_samples(tmp_path):
    """Before, recovery deleted a crashed recording's samples even when it could not turn them into a demo."""
    from daemon.store import Store
    store = Store(tmp_path / "data")
    store.start_recording("r-broken", {"robot": "panda", "input": "no-such-input", "topic": "x", "request": {}})
    store.append_samples("r-broken", 0, [{"t": float(i), "names": ["panda_joint1"], "p": [0.0]} for i in range(5)])
    store.close()
    d, ep = start_daemon(tmp_path / "data")
    try:
        assert len(d.store.recording_samples("r-broken")) == 5
    finally:
        d.stop()


def test_a_failed_start_leaks_nothing(tmp_path):
    """A port in use: before, the viewer child, two threads and the database handle stayed behind."""
    from daemon.config import Config
    from daemon.errors import StartError
    from daemon.server import Daemon
    d, ep = start_daemon(tmp_path / "a")
    try:
        before = threading.active_count()
        cfg = Config.load(None, listen=[ep], data_dir=str(tmp_path / "b"), rerun={"mode": "save"})
        second = Daemon(cfg)
        with pytest.raises(StartError, match="zenoh could not open a session"):
            second.start()
        time.sleep(0.3)
        assert threading.active_count() <= before
        assert second.viz._proc is None                                  # the logging child is gone
        with pytest.raises(Exception):
            second.store._db.execute("SELECT 1")                        # the database handle is closed
        from filelock import FileLock
        FileLock(str(tmp_path / "b" / "motiond.lock"), timeout=0).acquire()
    finally:
        d.stop()


def test_a_slow_store_loses_no_sample_at_record_stop(tmp_path, monkeypatch):
    """Before, a slow flush racing record/stop lost 70 of 201 samples and left 70 orphan rows."""
    from daemon import codec
    d, ep = start_daemon(tmp_path / "data")
    try:
        real = d.store.append_samples

        def slow(*a, **kw):
            time.sleep(0.15)
            return real(*a, **kw)
        monkeypatch.setattr(d.store, "append_samples", slow)
        with Client([ep]) as c:
            s = c.call("record/start", {"robot": "ur5", "input": "joint"})
            time.sleep(0.2)
            t0 = time.time()
            for i in range(201):
                c.bus.publish("motiond/robots/ur5/joint_states", codec.pack(
                    {"t": t0 + 0.005 * i, "names": ["shoulder_pan_joint"], "positions": [0.001 * i]}))
                time.sleep(0.001)
            time.sleep(0.1)
            r = c.call("record/stop", {"session": s["session"], "smoothing": "none"})
            assert r["demo"]["received"] == 201 and r["demo"]["samples"] == 201
        time.sleep(0.4)
        assert d.store._exec("SELECT COUNT(*) FROM samples")[0][0] == 0          # no orphan rows
    finally:
        d.stop()


def test_sigterm_stops_the_daemon_within_2_s_while_heavy_requests_run(tmp_path):
    """SIGTERM did not stop a daemon validating a huge request for 120 s; whatever runs (an ik of unreachable
    poses, a long refine, a plan), the daemon is gone within 2 s and says nothing of a traceback."""
    import os
    import signal
    import threading
    from daemon.client import Client, NoReply, RemoteError
    from tests.conftest import client_when_up
    from tests.test_safe_execution import DEFAULT, PANDA, quintic
    ep = endpoint()
    # no viewer process (its stop under a signal is the process-group tests' subject): the heavy requests are this one's
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir", str(tmp_path),
                             "--simulate", "panda", "--rerun", "off"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        with client_when_up(ep) as c:
            t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 2.0, 201)
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
            model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
        heavy = [("ik", {"robot": "panda", "poses": [{"position": [3.0, 0, 0], "orientation": [0, 0, 0, 1]}] * 1000}),
                 ("refine", {"model": model, "rewards": [{"term": "effort"}], "episodes": 5000, "max_seconds": 60}),
                 ("refine", {"model": model, "rewards": [{"term": "effort"}], "episodes": 5000, "max_seconds": 60})]

        def call(service, req):
            try:
                with Client([ep], timeout=60) as cc:
                    cc.call(service, req)
            except (NoReply, RemoteError):
                pass
        threads = [threading.Thread(target=call, args=h, daemon=True) for h in heavy]
        for th in threads:
            th.start()
        time.sleep(1.0)                      # all three are running by then (each takes seconds more)
        t0 = time.perf_counter()
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
        took = time.perf_counter() - t0
        err = proc.stderr.read()
        print(f"stopped in {took:.2f} s under load")
        assert took < 2.0, f"stopping took {took:.1f} s"
        assert "Traceback" not in err, err
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


def test_a_client_asking_while_the_daemon_starts_gets_answers_or_nothing_never_internal(tmp_path):
    """A client that polls a starting daemon (a bench, a supervisor) reached `info` while the other services
    were still being declared: `internal: AttributeError: 'Daemon' object has no attribute 'simulators'`. The
    daemon now has every part in place before it serves anything."""
    import threading

    from daemon.client import NoReply
    from daemon.config import Config
    from daemon.server import Daemon
    ep = endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=str(tmp_path / "data"), rerun={"mode": "off"})
    d = Daemon(cfg)
    codes, stop = [], threading.Event()

    def poll():
        while not stop.is_set():
            try:
                with Client([ep], timeout=2) as c:
                    while not stop.is_set():
                        try:
                            c.call("info", timeout=1)
                            codes.append("ok")
                        except RemoteError as e:
                            codes.append(e.code)
                        except NoReply:
                            codes.append("none")
            except NoReply:
                time.sleep(0.001)
    poller = threading.Thread(target=poll)
    poller.start()
    try:
        d.start()
        time.sleep(0.3)
    finally:
        stop.set()
        poller.join(10)
        d.stop()
    assert "ok" in codes and "internal" not in codes, sorted(set(codes))


def test_sigterm_on_a_fast_arm_brakes_to_rest_within_its_limits_and_says_stop(tmp_path):
    """Issue 41.4: SIGTERM on a ur5 moving at 2–3 rad/s exited after 2.06 s mid-brake without sending
    ``{stop: true}``: the arm coasted 2.31 rad where a brake at its 5 rad/s² limit needs 0.9 rad. Now the daemon
    brakes along the path within the limit, sends ``{stop: true}``, and ends once the arm is at rest."""
    import os
    import signal
    import msgpack
    from daemon.codec import decode_arrays
    from tests.conftest import client_when_up
    from tests.test_executed_safety import hermite_accelerations
    from tests.test_safe_execution import quintic
    ep = endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir", str(tmp_path),
                             "--simulate", "ur5", "--rerun", "off"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        with client_when_up(ep) as c:
            names = c.call("robots/ur5/describe", {})["joint_names"]
            sent, states = [], []
            c.bus.subscribe("motiond/robots/ur5/command", lambda p, k: sent.append(msgpack.unpackb(p)))
            c.bus.subscribe("motiond/robots/ur5/joint_states",
                            lambda p, k: states.append(decode_arrays(msgpack.unpackb(p))))
            deadline = time.monotonic() + 10
            while not states and time.monotonic() < deadline:
                time.sleep(0.05)
            q0 = np.asarray(states[-1]["positions"], dtype=float)
            t, X, V = quintic(q0, q0 + np.array([3.0, 0, 0, 0, 0, 0]), 2.0, 101)   # 2.8 rad/s at 1 s
            c.call("execute", {"plan": {"joint_names": names, "t": t, "positions": X, "velocities": V},
                               "target": "ur5"})
            time.sleep(1.0)
            t0 = time.perf_counter()
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=30)
            took = time.perf_counter() - t0
            time.sleep(0.2)
        err = proc.stderr.read()
        assert "Traceback" not in err, err
        assert sent and sent[-1].get("stop"), sent[-1:]
        regular = [m for m in sent if "positions" in m and not m.get("stopping")]
        brake = [m for m in sent if m.get("stopping")]
        tb = np.array([regular[-1]["t"]] + [m["t"] for m in brake])
        Qb = np.array([regular[-1]["positions"]] + [m["positions"] for m in brake])
        Wb = np.array([regular[-1]["velocities"]] + [m["velocities"] for m in brake])
        assert Wb[0, 0] > 2.0 and abs(Wb[-1]).max() < 1e-9                # from full speed to rest ...
        assert hermite_accelerations(tb, Qb, Wb).max() <= 1.01 * 5.0       # ... within the 5 rad/s² limit
        travel = Qb[-1, 0] - Qb[0, 0]
        assert travel <= Wb[0, 0] ** 2 / (2 * 5.0) * 1.6, travel           # near v²/2a, not a coast
        assert abs(np.asarray(states[-1]["velocities"], dtype=float)).max() < 0.05   # at rest when it ended
        print(f"SIGTERM at {Wb[0, 0]:.2f} rad/s: stopped in {took:.2f} s, braked {travel:.3f} rad")
        assert took < 4.0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
