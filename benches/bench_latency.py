"""Where a plan's and a check's round trip goes: one client, a 601-point panda DMP plan, p50 of each part.

    python -m benches --only latency

The daemon runs in a process of its own, as ``motiond run`` does, and the client in the bench's: a client that
shared the daemon's interpreter competed with it for the GIL and made every reply look slower. In the daemon's
process each part of the reply path is timed where it runs (wrappers around the functions the service calls, not
changes to them): decode (msgpack), schema validation, the learner's plan, the gate, the store, the rerun hand-off,
events, encode, and the handler as a whole; what is left of the round trip is the transport (Zenoh both ways, the
worker hand-off, the client's decode). The anchor of the row is what issue 25 measures the service against: the
gate's own time plus an ``info`` round trip (the transport and the door). Target: plan ≤ 1.2 × that, check ≤ 1.1 ×.
Every round plans to a goal of its own (the gate sees a fresh trajectory, as in the gate bench) and the three
services take their turns within it. The store holds as many plans as the daemon keeps (1,000 by default), as it
does once the daemon has run a while.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict

import numpy as np

from benches.common import loopback_endpoint, row
from daemon.client import Client, NoReply

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])
ROUNDS = 40
SERVICES = ("info", "plan", "check")
#: each round's calls in turn: (name, service); the check twice, its trajectory as typed arrays and as nested lists
#: (what every JSON client sends)
CALLS = (("info", "info"), ("plan", "plan"), ("check", "check"), ("check, nested lists", "check"))


class Parts:
    """Time spent in wrapped functions, per request (the requests come one at a time)."""

    def __init__(self):
        self.now: dict = defaultdict(float)
        self.per: dict = {name: [] for name in SERVICES}

    def wrap(self, obj, attr: str, part: str):
        f = getattr(obj, attr)

        def timed(*a, **k):
            if not threading.current_thread().name.startswith(("motiond-svc", "motiond-light", "motiond-viewer")):
                return f(*a, **k)                # only what the request's own worker spends
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                self.now[part] += time.perf_counter() - t0
        setattr(obj, attr, timed)

    def handlers(self, daemon_cls):
        """Time each service's whole handler, and close the request's record when it ends."""
        make = daemon_cls._handler
        parts = self

        def handler(self, name, *a, **k):
            h = make(self, name, *a, **k)
            if name not in SERVICES:
                return h

            def timed(payload, key):
                t0 = time.perf_counter()
                try:
                    return h(payload, key)
                finally:
                    parts.per[name].append({**parts.now, "handler": time.perf_counter() - t0})
                    parts.now = defaultdict(float)
            return timed
        daemon_cls._handler = handler


def serve(endpoint: str, data_dir: str, out: str) -> None:
    """The daemon's process: serve with the wrappers until SIGTERM, then write each request's parts to ``out``."""
    import signal

    import daemon.server as server
    from daemon.config import Config
    from daemon.safety import Gate
    from daemon.server import Daemon, pin_blas_threads
    from plugins.learners.dmp import DmpModel
    pin_blas_threads()
    parts = Parts()
    # the door (server.py binds codec/schemas at import: wrap them where the handler looks them up)
    parts.wrap(server.codec, "unpack", "decode")
    parts.wrap(server.codec, "pack", "encode")
    parts.wrap(server.schemas, "check", "validate")
    parts.wrap(Gate, "check", "gate")
    parts.wrap(DmpModel, "plan", "learner")
    parts.handlers(Daemon)
    d = Daemon(Config.load(None, listen=[endpoint], data_dir=data_dir, rerun={"mode": "save"})).start()
    parts.wrap(d.store, "add_plan", "store")
    parts.wrap(d.services, "_timed", "timing")          # the plan's fit to the robot's limits (daemon/timing.py)
    parts.wrap(d.services, "model", "model lookup")
    parts.wrap(d.services, "check_result", "result check")
    parts.wrap(d.viz, "plan", "rerun hand-off")
    parts.wrap(d, "emit", "events")
    signal.signal(signal.SIGTERM, lambda *_: d.request_stop())
    try:
        d.serve_forever()
    finally:
        d.stop()
        with open(out, "w") as f:
            json.dump(parts.per, f)


def rows() -> list[dict]:
    import daemon.codec as codec
    ep = loopback_endpoint()
    data = tempfile.mkdtemp(prefix="motiond-bench-lat-")
    out = os.path.join(data, "parts.json")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "benches.bench_latency", ep, data, out], env=env)
    sent = {name: 0 for name in SERVICES}
    rt = {name: [] for name, _ in CALLS}
    try:
        c = None
        for _ in range(300):                     # the daemon's start (its imports, the robots) takes a few seconds
            try:
                c = Client([ep], timeout=60)
                c.call("info")
                break
            except NoReply:
                if c is not None:
                    c.close()
                c = None
                time.sleep(0.1)
        sent["info"] += 1
        with c:
            t = np.linspace(0, 6.0, 601)
            s = t / 6.0
            X = DEFAULT + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [0.6, 0.3, 0.2, 0.4, 0.2, 0.3, 0.2])
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
            model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
            rng = np.random.default_rng(0)
            goal = DEFAULT + np.array([0.6, 0.3, 0.2, 0.4, 0.2, 0.3, 0.2])
            # a daemon that has run a while: its store holds as many plans as it keeps (config [plans] keep);
            # these also warm the model cache and the gate's pools
            for _ in range(1000):
                c.call("plan", {"model": model, "dt": 0.01, "goal": goal + rng.uniform(-0.02, 0.02, 7)})
                sent["plan"] += 1
            # each round: an info, a plan to a goal of its own (a fresh trajectory for the gate: nothing of the
            # last round's margins or caches is reused), and a check of that plan — the three in turn, so a slow
            # spell of the machine falls on the service and its anchor alike
            plan_t = plan_x = None                # the round's plan, which its checks check
            for _ in range(ROUNDS):
                plan_req = {"model": model, "dt": 0.01, "goal": goal + rng.uniform(-0.02, 0.02, 7)}
                for name, service in CALLS:
                    req = {} if service == "info" else plan_req if service == "plan" else {
                        "robot": "panda", "trajectory": {"joint_names": PANDA, "t": plan_t, "positions": plan_x}}
                    if name == "check, nested lists":
                        req["trajectory"] = {"joint_names": PANDA, "t": plan_t.tolist(), "positions": plan_x.tolist()}
                    t0 = time.perf_counter()
                    reply = c.call(service, req)
                    rt[name].append(time.perf_counter() - t0)
                    if service == "plan":
                        plan_t = codec.as_array(reply["t"], "t", ndim=1)
                        plan_x = codec.as_array(reply["positions"], "positions", ndim=2)
    finally:
        proc.terminate()
        proc.wait(60)
    with open(out) as f:
        served = json.load(f)
    out_p50 = {}
    for service in SERVICES:
        names = [name for name, s in CALLS if s == service]
        records = served[service][sent[service]:]              # the measured rounds, in the order they came
        assert len(records) == len(names) * ROUNDS, (service, len(records))
        for k, name in enumerate(names):                       # a service called twice a round: in turn
            mine = records[k::len(names)]
            assert len(mine) == len(rt[name]) == ROUNDS, (name, len(mine), len(rt[name]))
            keys = sorted({key for r in mine for key in r})
            out_p50[name] = {key: float(np.median([r.get(key, 0.0) for r in mine])) for key in keys}
            out_p50[name]["round trip"] = float(np.median(rt[name]))
    info_rt = out_p50["info"]["round trip"]
    result = []
    for service, target in (("plan", 1.2), ("check", 1.1), ("check, nested lists", 1.1)):
        p = out_p50[service]
        anchor = p.get("gate", 0.0) + info_rt
        extra = {f"{k}_ms": round(v * 1e3, 3) for k, v in p.items() if k not in ("round trip", "handler")}
        extra["handler_ms"] = round(p["handler"] * 1e3, 3)
        extra["transport_ms"] = round((p["round trip"] - p["handler"]) * 1e3, 3)
        # what the request's own work costs: every timed part of the handler plus the door (an info round trip);
        # the anchor leaves out the learner, the timing and the durable write, which a plan must do
        work = info_rt + sum(v for k, v in p.items() if k not in ("round trip", "handler"))
        extra["over_work"] = round(p["round trip"] / work, 2)
        extra["untimed_handler_ms"] = round((p["handler"] - (work - info_rt)) * 1e3, 3)
        result.append(row(f"{service} round trip, 601-point panda (p50)", p["round trip"],
                          f"gate + info round trip (target ≤ {target}×)", anchor,
                          over_anchor=round(p["round trip"] / anchor, 2), info_ms=round(info_rt * 1e3, 3),
                          **extra))
    return result


if __name__ == "__main__":
    serve(*sys.argv[1:4])
