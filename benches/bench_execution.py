"""Watched execution: the executor monitors a 1 kHz joint-state stream while it streams a plan.

A separate process plays a perfect robot: it publishes the commanded motion as joint
states at 1 kHz. We report the daemon process's CPU share while it monitors the
stream and executes, against the same stream with no execution (the anchor), the
states the daemon received of those sent, and whether the execution ended done.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
import time

import msgpack
import numpy as np

from benches.common import loopback_endpoint, row
from daemon.client import Client
from daemon.config import Config
from daemon.server import Daemon

PANDA = [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1"]
DEFAULT = [0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398, 0.001]

ROBOT = textwrap.dedent('''
    import json, sys, time, msgpack, zenoh
    ep, seconds, rate = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    names = json.loads(sys.argv[4]); q = json.loads(sys.argv[5])
    conf = zenoh.Config.from_json5(json.dumps({"mode": "client", "connect": {"endpoints": [ep]},
        "scouting": {"multicast": {"enabled": False}}}))
    with zenoh.open(conf) as z:
        def on(s):
            m = msgpack.unpackb(s.payload.to_bytes())
            if "positions" in m:
                q[:] = m["positions"]
        sub = z.declare_subscriber("motiond/robots/panda/command", on)
        pub = z.declare_publisher("motiond/robots/panda/joint_states")
        n, t0 = 0, time.perf_counter()
        while n < seconds * rate:
            due = t0 + n / rate
            now = time.perf_counter()
            if due > now:
                time.sleep(due - now)
            pub.put(msgpack.packb({"t": time.time(), "names": names, "positions": q}))
            n += 1
        print(n)
        sub.undeclare()
''')


def _share(d, seconds, ep, execute=None):
    proc = subprocess.Popen([sys.executable, "-c", ROBOT, ep, str(seconds), "1000", json.dumps(PANDA),
                             json.dumps(DEFAULT)], stdout=subprocess.PIPE, text=True)
    time.sleep(0.5)                                 # the stream is running
    received0 = d.executor.states.received
    cpu0, wall0 = time.process_time(), time.perf_counter()
    result = execute() if execute else None
    time.sleep(max(0.0, seconds - 1.5))
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    received = d.executor.states.received - received0
    sent = int(proc.communicate(timeout=30)[0].strip() or 0)
    return cpu / wall, received / wall, sent, result


def rows(seconds: float = float(os.environ.get("MOTIOND_BENCH_EXEC_S", "6"))) -> list[dict]:
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-"), rerun={"mode": "off"})
    with Daemon(cfg) as d, Client([ep], timeout=60) as c:
        d.robots.gate("panda")
        idle_share, idle_rate, _, _ = _share(d, seconds, ep)
        t = np.linspace(0, seconds - 2.5, int((seconds - 2.5) * 50) + 1)
        s = t / t[-1]
        X = np.array(DEFAULT[:7]) + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [0.5, 0.2, 0, 0.2, 0, 0, 0])
        done = threading.Event()
        final = {}

        def on(payload, key):
            m = msgpack.unpackb(payload)
            if m["state"] in ("done", "aborted"):
                final.update(m)
                done.set()
        c.bus.subscribe("motiond/executions/*", on)
        time.sleep(0.2)
        plan = {"joint_names": PANDA[:7], "t": t, "positions": X}
        share, rate, sent, _ = _share(d, seconds, ep, lambda: c.call("execute", {"plan": plan, "target": "panda"}))
        done.wait(10)
    # the table prints these shares ×1000 as "ms": 234 means 23.4 % of one core
    return [row("execution_watch_1kHz_cpu_share", share, "the same 1 kHz stream, no execution", idle_share,
                states_per_s=rate, idle_states_per_s=idle_rate, final=final.get("state"),
                reason=final.get("reason", ""), note="values are CPU shares of one core, not seconds")]
