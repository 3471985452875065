"""Goal switching while an execution runs (``python -m benches --only retarget``): the latency from a
``executions/<id>/retarget`` request to the command of the first point of the new remainder, against the
issue's bound — two command periods plus the gate's time for that remainder (the daemon's own work also
builds the remainder's plan and its certified tube, ``work`` in the row) — on a simulated panda
(100 Hz) executing a 3 s DMP reach, the goal moved every 0.25 s.
"""

from __future__ import annotations

import tempfile
import time

import numpy as np

from benches.common import PANDA_ARM, PANDA_DEFAULT, loopback_endpoint, row


def rows() -> list[dict]:
    from daemon.client import Client
    from daemon.config import Config
    from daemon.server import Daemon
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-rt-"), rerun={"mode": "off"},
                      simulate=["panda"], sim_rate=100.0)
    q0 = np.array(PANDA_DEFAULT)
    t = np.linspace(0, 3.0, 151)
    s = t / 3.0
    X = q0 + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [0.5, 0.3, 0, 0.3, 0, 0, 0])
    latencies, gates, works, switched = [], [], [], 0
    with Daemon(cfg) as d, Client([ep], timeout=30) as c:
        did = c.call("demos/add", {"robot": "panda", "joint_names": PANDA_ARM, "t": t, "positions": X})["id"]
        model = c.call("learn", {"learner": "dmp", "demos": [did]})["model"]["id"]
        for run in range(3):
            d.simulators["panda"].set_state(PANDA_ARM, list(q0))
            time.sleep(0.3)
            plan = c.call("plan", {"model": model, "dt": 0.01})
            ex = c.call("execute", {"plan": plan["id"], "target": "panda"})["execution"]
            for k in range(8):
                time.sleep(0.25)
                goal = q0 + np.array([0.5, 0.3, 0, 0.3, 0, 0, 0]) + 0.05 * np.sin(k + run) * np.ones(7)
                r = c.call(f"executions/{ex}/retarget", {"goal": goal.tolist()})
                if r["switched"]:
                    switched += 1
                    latencies.append(r["latency"])
                    gates.append(r["check"]["seconds"])
                    works.append(r["work"])
            time.sleep(2.0)
    lat = np.array(latencies)
    gate = np.nanmedian(gates) if gates else float("nan")
    bound = 2 * 0.01 + gate
    return [row("retarget a running DMP: request → first new command point (p50)", float(np.median(lat)),
                "2 command periods + the gate's time (p50)", bound, latency_max=float(lat.max()), gate_p50=gate,
                work_p50=float(np.median(works)), switched=switched, asked=24)]


if __name__ == "__main__":
    for r in rows():
        print(r)
