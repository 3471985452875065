"""Many machines on one Zenoh network (``python -m benches --only fleet``): plan round trips through a
``motiond router`` vs straight to a peer daemon, and requests per second with three daemons serving at
once behind the router (one client thread per daemon). Loopback, so the figures are the software's."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benches.common import loopback_endpoint, row
from daemon.client import Client


def _wait(fn, timeout=60.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if fn():
                return True
        except Exception:  # noqa: BLE001 - not up yet
            pass
        time.sleep(0.2)
    return False


def _client(connect, namespace="motiond", timeout=60.0) -> Client:
    deadline = time.time() + timeout
    while True:
        try:
            return Client(connect, namespace=namespace, timeout=30)
        except Exception:  # noqa: BLE001 - not listening yet
            if time.time() > deadline:
                raise
            time.sleep(0.2)


def _demo():
    t = np.linspace(0, 2, 200)
    x = t / 2
    mj = 10 * x**3 - 15 * x**4 + 6 * x**5
    return {"joint_names": ["a", "b", "c"], "t": t, "positions": np.stack([mj, 0.5 * mj, -mj], 1)}


def _latency(c: Client, namespace: str, model: str, n: int = 200) -> float:
    for _ in range(20):
        c.call("plan", {"model": model, "check": False}, namespace=namespace)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        c.call("plan", {"model": model, "check": False}, namespace=namespace)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def rows() -> list[dict]:
    tmp = Path(tempfile.mkdtemp(prefix="motiond-fleet-bench-"))
    router_ep, peer_ep = loopback_endpoint(), loopback_endpoint()
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, "-m", "daemon", "router", "--listen", router_ep],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    spaces = [f"bench/{k}/motiond" for k in "abc"]
    try:
        time.sleep(0.5)
        for i, ns in enumerate(spaces):
            procs.append(subprocess.Popen([sys.executable, "-m", "daemon", "run", "--mode", "client", "--connect",
                                           router_ep, "--namespace", ns, "--name", f"d{i}", "--data-dir",
                                           str(tmp / ns.replace("/", "_"))],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        procs.append(subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", peer_ep, "--namespace",
                                       "bench/peer/motiond", "--data-dir", str(tmp / "peer")],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        via = _client([router_ep])
        direct = _client([peer_ep], namespace="bench/peer/motiond")
        models = {}
        for ns in spaces:
            assert _wait(lambda: via.call("info", namespace=ns, timeout=2)), f"{ns} did not come up"
            demo = via.call("demos/add", _demo(), namespace=ns)["id"]
            models[ns] = via.call("learn", {"learner": "dmp", "demos": [demo]}, namespace=ns)["model"]["id"]
        assert _wait(lambda: direct.call("info", timeout=2))
        demo = direct.call("demos/add", _demo())["id"]
        peer_model = direct.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
        through = _latency(via, spaces[0], models[spaces[0]])
        straight = _latency(direct, "bench/peer/motiond", peer_model)
        counts = [0] * len(spaces)
        stop = threading.Event()

        def hammer(i, ns):
            with Client([router_ep], timeout=30) as c:
                while not stop.is_set():
                    c.call("plan", {"model": models[ns], "check": False}, namespace=ns)
                    counts[i] += 1
        threads = [threading.Thread(target=hammer, args=(i, ns)) for i, ns in enumerate(spaces)]
        t0 = time.perf_counter()
        for th in threads:
            th.start()
        time.sleep(5.0)
        stop.set()
        for th in threads:
            th.join()
        seconds = time.perf_counter() - t0
        total = sum(counts)
        via.close()
        direct.close()
        return [row("fleet: plan round trip via router", through, "straight to a peer daemon", straight),
                row("fleet: 3 daemons behind a router", seconds / max(total, 1), "(requests/s in the notes)",
                    seconds / max(total, 1), requests_per_s=total / seconds,
                    per_daemon=",".join(str(c) for c in counts))]
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


if __name__ == "__main__":
    for r in rows():
        print(r)
