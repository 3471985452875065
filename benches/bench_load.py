"""Load: 20 clients × 500 mixed requests against one daemon, in rounds; latency per service, errors, RSS.

    python -m benches --only load

Each client is its own Zenoh session (threads of this process; the daemon runs in a child
process so its RSS is its own). The mix: info, demos/list, demos/get, models/list, plan,
check, recognize, ik, scene/get, plans/list. We report p50/p99 per service, the error
count (an ``internal`` reply or a timeout is an error; a ``bad_request`` is not sent), and
the daemon's RSS after each round: flat after warm-up is the goal.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from benches.common import loopback_endpoint, row, seed
from daemon.client import Client, RemoteError

CLIENTS = int(os.environ.get("MOTIOND_BENCH_LOAD_CLIENTS", "20"))
REQUESTS = int(os.environ.get("MOTIOND_BENCH_LOAD_REQUESTS", "500"))
ROUNDS = int(os.environ.get("MOTIOND_BENCH_LOAD_ROUNDS", "3"))
PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = [0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398]


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _up(ep: str, timeout: float = 60.0) -> Client:
    deadline = time.time() + timeout
    while True:
        try:
            c = Client([ep], timeout=10)
            c.call("info", timeout=2)
            return c
        except Exception:  # noqa: BLE001 - not up yet
            if time.time() > deadline:
                raise
            time.sleep(0.2)


def rows() -> list[dict]:
    ep = loopback_endpoint()
    data = tempfile.mkdtemp(prefix="motiond-bench-")
    proc = subprocess.Popen([sys.executable, "-m", "daemon", "run", "--listen", ep, "--data-dir", data],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        c = _up(ep)
        ids = seed(c)
        demo, model, lib, strokes = ids["demo"], ids["model"], ids["library"], ids["strokes"]
        t = np.linspace(0, 1, 51)
        q = np.array(DEFAULT) + np.outer(t, [0.3, 0.1, 0, 0.1, 0, 0, 0])
        mix = [("info", {}), ("demos/list", {}), ("demos/get", {"id": demo}), ("models/list", {}),
               ("plan", {"model": model}), ("plan", {"model": model, "goal": (q[-1] + 0.05).tolist()}),
               ("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": q}}),
               ("recognize", {"model": lib, "demo": strokes[1], "fraction": 0.5}),
               ("ik", {"robot": "panda", "poses": [{"position": [0.4, 0, 0.4], "orientation": [1, 0, 0, 0]}]}),
               ("scene/get", {}), ("plans/list", {"limit": 10})]
        lat: dict[str, list[float]] = {}
        errors: list[str] = []
        rss = [rss_mb(proc.pid)]
        lock = threading.Lock()
        total_s = 0.0
        for _ in range(ROUNDS):
            def client(k: int) -> None:
                rng = np.random.default_rng(k)
                with Client([ep], timeout=30) as cc:
                    for _ in range(REQUESTS):
                        service, req = mix[int(rng.integers(len(mix)))]
                        t0 = time.perf_counter()
                        try:
                            cc.call(service, req)
                        except RemoteError as e:
                            with lock:
                                errors.append(f"{service}: {e.code}")
                        except Exception as e:  # noqa: BLE001 - a timeout is an error
                            with lock:
                                errors.append(f"{service}: {type(e).__name__}")
                        with lock:
                            lat.setdefault(service, []).append(time.perf_counter() - t0)
            threads = [threading.Thread(target=client, args=(k,)) for k in range(CLIENTS)]
            t0 = time.perf_counter()
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            total_s += time.perf_counter() - t0
            rss.append(rss_mb(proc.pid))
        c.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    n = sum(len(v) for v in lat.values())
    out = [row(f"load_{CLIENTS}_clients_mixed", total_s / max(n, 1), "per request, all services", total_s / max(n, 1),
               requests=n, errors=len(errors), first_errors="; ".join(errors[:3]),
               rss_mb=" → ".join(f"{x:.0f}" for x in rss), requests_per_s=n / total_s)]
    for service, v in sorted(lat.items()):
        a = np.array(v)
        out.append(row(f"load_{service.replace('/', '_')}", float(np.percentile(a, 50)), "p99", float(np.percentile(a, 99)),
                       n=len(a)))
    return out
