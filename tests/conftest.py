import os
import socket
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("CI", "true")

from daemon.client import Client  # noqa: E402
from daemon.config import Config  # noqa: E402
from daemon.server import Daemon  # noqa: E402

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(autouse=True)
def _shell_memory(tmp_path, monkeypatch):
    """Each test's CLI calls remember their models in a file of the test's own (daemon.cli.shell), never in the
    developer's ~/.cache, and no test inherits another's (or the developer's $MOTIOND_MODEL)."""
    monkeypatch.setenv("MOTIOND_SESSION", str(tmp_path / "shell.json"))
    monkeypatch.delenv("MOTIOND_MODEL", raising=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def start_daemon(data_dir, ep=None, **kw):
    """A daemon in this process. rerun is off unless asked for (``rerun={"mode": "save"}``): its logging
    process costs ~1.5 s of CPU to start, and tests/test_viz.py is where the recording is checked."""
    ep = ep or endpoint()
    kw.setdefault("rerun", {"mode": "off"})
    cfg = Config.load(None, listen=[ep], data_dir=str(data_dir), check_replies=True, **kw)
    return Daemon(cfg).start(), ep


@pytest.fixture
def daemon(tmp_path):
    d, ep = start_daemon(tmp_path / "data")
    try:
        yield d
    finally:
        d.stop()


@pytest.fixture
def client(daemon):
    with Client(daemon.cfg.listen, namespace=daemon.cfg.namespace, timeout=20) as c:
        yield c


def need_shared(sub: str) -> Path:
    p = SHARED_DATA / sub
    if not p.exists():
        pytest.skip(f"shared data {p} is absent (tests read ../shared/data in place)")
    return p


def wave_demo(T=200, duration=2.0, n=3):
    """A gesture whose goal equals its start."""
    t = np.linspace(0, duration, T)
    x = t / duration
    env = np.sin(np.pi * x) ** 2
    q = np.stack([0.5 * np.sin(2 * np.pi * (j + 1) * x + j) * env for j in range(n)], axis=1) + 0.1
    return {"label": "wave", "joint_names": [f"j{j}" for j in range(n)], "t": t, "positions": q}


def reach_demo(T=500, duration=2.5, n=7):
    """A rest-to-rest reach of n joints with some curvature."""
    t = np.linspace(0, duration, T)
    x = t / duration
    mj = 10 * x**3 - 15 * x**4 + 6 * x**5
    q = np.stack([(0.3 + 0.1 * j) * mj + 0.2 * np.sin(np.pi * x) ** 2 * (-1) ** j for j in range(n)], axis=1)
    return {"label": "reach", "joint_names": [f"j{j}" for j in range(n)], "t": t, "positions": q}


def client_when_up(ep, namespace="motiond", timeout=30.0):
    """A Client of a daemon started in another process, once it answers."""
    import time
    deadline = time.time() + timeout
    while True:
        try:
            c = Client([ep], namespace=namespace, timeout=10)
        except Exception:  # noqa: BLE001 - not listening yet
            if time.time() > deadline:
                raise
            time.sleep(0.2)
            continue
        try:
            # the liveliness token is declared after every service: once it is visible, so are they all
            if c.bus.alive(f"{namespace}/alive/*", timeout=2) and c.call("info", timeout=2)["protocol"] == 1:
                return c
        except Exception:  # noqa: BLE001
            c.close()
            if time.time() > deadline:
                raise
            time.sleep(0.2)


from benches.common import seed  # noqa: E402,F401 - one seeding for tests and the load bench


REALTIME = Path(__file__).resolve().parent / "realtime"


def pytest_collection_modifyitems(config, items):
    """The real-time tests live in tests/realtime/ (make test runs that folder by itself, after the others): a test
    marked realtime elsewhere would run beside the parallel load, one there unmarked would run twice."""
    for item in items:
        inside = REALTIME in Path(str(item.path)).resolve().parents
        if inside != (item.get_closest_marker("realtime") is not None):
            raise pytest.UsageError(f"{item.nodeid}: real-time tests (marker realtime) belong in tests/realtime/, "
                                    "and only they")
