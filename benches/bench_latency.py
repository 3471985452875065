"""Where a plan's and a check's round trip goes: one client, a 601-point panda DMP plan, p50 of each part.

    python -m benches --only latency

The daemon runs in this process, so each part of the reply path is timed where it runs (wrappers around the
functions the service calls, not changes to them): decode (msgpack), schema validation, the learner's plan,
the gate, the store, the rerun hand-off, events, encode; what is left of the round trip is the transport
(Zenoh both ways) and the rest. The anchor of the row is what issue 25 measures the service against: the
gate's own time plus an ``info`` round trip (the transport and the door). Target: plan ≤ 1.2 × that,
check ≤ 1.1 ×. Every round plans to a goal of its own (the gate sees a fresh trajectory, as in the gate bench) and
the three services take their turns within it. The store holds as many plans as the daemon keeps (1,000 by
default), as it does once the daemon has run a while.
"""

from __future__ import annotations

import tempfile
import threading
import time
from collections import defaultdict

import numpy as np

from benches.common import loopback_endpoint, row
from daemon.client import Client
from daemon.config import Config
from daemon.server import Daemon

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])
ROUNDS = 40


class Parts:
    """Time spent in wrapped functions, per request."""

    def __init__(self):
        self.now: dict = defaultdict(float)
        self.per: list[dict] = []

    def wrap(self, obj, attr: str, part: str):
        f = getattr(obj, attr)

        def timed(*a, **k):
            if not threading.current_thread().name.startswith(("motiond-svc", "motiond-light")):
                return f(*a, **k)                # only what the request's own worker spends
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                self.now[part] += time.perf_counter() - t0
        setattr(obj, attr, timed)

    def next(self, total: float) -> None:
        self.per.append({**self.now, "round trip": total})
        self.now = defaultdict(float)

    def p50(self) -> dict:
        keys = sorted({k for p in self.per for k in p})
        return {k: float(np.median([p.get(k, 0.0) for p in self.per])) for k in keys}


def rows() -> list[dict]:
    import daemon.codec as codec
    import daemon.server as server
    from daemon.safety import Gate
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-lat-"),
                      rerun={"mode": "save"})
    d = Daemon(cfg).start()
    try:
        with Client([ep], timeout=60) as c:
            t = np.linspace(0, 6.0, 601)
            s = t / 6.0
            X = DEFAULT + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [0.6, 0.3, 0.2, 0.4, 0.2, 0.3, 0.2])
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
            model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
            for _ in range(5):                               # warm: the model cache, the gate's pools
                c.call("plan", {"model": model, "dt": 0.01})
                c.call("info")
            # a daemon that has run a while: its store holds as many plans as it keeps (config [plans] keep)
            record = d.store.get_plan(c.call("plans/list", {"limit": 1})["plans"][0]["id"])
            for _ in range(int(cfg.plans.get("keep", 1000))):
                d.store.add_plan(record["model"], lambda pid: {**record, "id": pid})
            parts = Parts()
            # the door (server.py binds codec/schemas at import: wrap them where the handler looks them up)
            parts.wrap(server.codec, "unpack", "decode")
            parts.wrap(server.codec, "pack", "encode")
            parts.wrap(server.schemas, "check", "validate")
            parts.wrap(Gate, "check", "gate")
            parts.wrap(d.store, "add_plan", "store")
            parts.wrap(d.viz, "plan", "rerun hand-off")
            parts.wrap(d, "emit", "events")
            mdl, _ = d.services.model(model)
            parts.wrap(mdl, "plan", "learner")
            # each round: an info, a plan to a goal of its own (a fresh trajectory for the gate: nothing of the
            # last round's margins or caches is reused), and a check of that plan — the three in turn, so a slow
            # spell of the machine falls on the service and its anchor alike
            per = {name: [] for name in ("info", "plan", "check")}
            rng = np.random.default_rng(0)
            goal = DEFAULT + np.array([0.6, 0.3, 0.2, 0.4, 0.2, 0.3, 0.2])
            for _ in range(ROUNDS):
                plan_req = {"model": model, "dt": 0.01, "goal": goal + rng.uniform(-0.02, 0.02, 7)}
                for service in ("info", "plan", "check"):
                    req = {} if service == "info" else plan_req if service == "plan" else {
                        "robot": "panda", "trajectory": {"joint_names": PANDA, "t": plan_t, "positions": plan_x}}
                    parts.now = defaultdict(float)
                    t0 = time.perf_counter()
                    reply = c.call(service, req)
                    per[service].append({**parts.now, "round trip": time.perf_counter() - t0})
                    if service == "plan":
                        plan_t = codec.as_array(reply["t"], "t", ndim=1)
                        plan_x = codec.as_array(reply["positions"], "positions", ndim=2)
            out = {}
            for service, rounds in per.items():
                parts.per = rounds
                out[service] = parts.p50()
    finally:
        d.stop()
    info_rt = out["info"]["round trip"]
    result = []
    for service, target in (("plan", 1.2), ("check", 1.1)):
        p = out[service]
        anchor = p.get("gate", 0.0) + info_rt
        known = sum(v for k, v in p.items() if k not in ("round trip",))
        extra = {f"{k}_ms": round(v * 1e3, 3) for k, v in p.items() if k != "round trip"}
        extra["transport_and_rest_ms"] = round((p["round trip"] - known) * 1e3, 3)
        result.append(row(f"{service} round trip, 601-point panda (p50)", p["round trip"],
                          f"gate + info round trip (target ≤ {target}×)", anchor,
                          over_anchor=round(p["round trip"] / anchor, 2), info_ms=round(info_rt * 1e3, 3),
                          **extra))
    return result
