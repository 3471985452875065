"""A retarget racing a cancel (issue 40: one in ~4,600 got no reply in 10 s): does every retarget and every
cancel get an answer? Not part of ``python -m benches`` (an hour for the issue's count); run it alone:

    python -m benches.stress_retarget_cancel ROUNDS SECONDS

Each round executes a 1 s plan on a simulated panda, then sends a retarget and a cancel from two sessions
0–20 ms apart, and waits for the execution to end; a line of counts every 50 rounds, the last one "final".
"""
import random
import sys
import tempfile
import threading
import time

import numpy as np
from daemon.client import Client, RemoteError, NoReply
from tests.conftest import start_daemon
from tests.test_safe_execution import DEFAULT, PANDA, quintic


def _answer(call) -> object:
    """What a call answered: its result, "noreply", or the refusal's code."""
    try:
        return call()
    except NoReply:
        return "noreply"
    except RemoteError as e:
        return e.code


def _round(d, c, c2, c3, plan, rng, stats, r) -> None:
    """One race: execute, then a retarget (session c2) and a cancel (c3) 0–20 ms apart; counted in ``stats``."""
    d.simulators["panda"].set_state(PANDA, list(DEFAULT))
    time.sleep(0.12)
    ex = _answer(lambda: c.call("execute", {"plan": plan, "target": "panda"})["execution"])
    if not str(ex).startswith("e-"):
        stats["other"][str(ex)] = stats["other"].get(str(ex), 0) + 1
        return
    time.sleep(rng.uniform(0.1, 0.5))
    goal = (DEFAULT + np.array([0.45, 0.25, 0.1, 0.25, 0, 0, 0]) * rng.uniform(0.5, 1.2)).tolist()
    delay = rng.uniform(0, 0.02)
    out = {}

    def retarget():
        out["r"] = _answer(lambda: c2.call(f"executions/{ex}/retarget", {"goal": goal})["switched"])

    def cancel():
        time.sleep(delay)
        out["c"] = _answer(lambda: c3.call(f"executions/{ex}/cancel", {})["state"])
    threads = [threading.Thread(target=retarget), threading.Thread(target=cancel)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    stats["rounds"] += 1
    if out["r"] == "noreply":
        stats["noreply_retarget"] += 1
        print("NOREPLY retarget, round", r, out, flush=True)
    elif out["r"] is True:
        stats["switched"] += 1
    elif out["r"] == "conflict":
        stats["conflict"] += 1
    else:
        stats["other"][str(out["r"])] = stats["other"].get(str(out["r"]), 0) + 1
    if out["c"] == "noreply":
        stats["noreply_cancel"] += 1
        print("NOREPLY cancel, round", r, flush=True)
    deadline = time.time() + 5                     # the execution's end (its brake) before the next round
    while d.executor.executions[ex].state == "running" and time.time() < deadline:
        time.sleep(0.02)


def main(rounds: int, seconds: float) -> dict:
    """``rounds`` races (at most ``seconds``); the counts: rounds, unanswered retargets and cancels, switched,
    refused as conflict, other outcomes."""
    d, ep = start_daemon(tempfile.mkdtemp() + "/data", simulate=["panda"], sim_rate=100.0)
    c = Client([ep], timeout=30)
    c2 = Client([ep], timeout=10)
    c3 = Client([ep], timeout=10)
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.5, 0.3, 0, 0.3, 0, 0, 0]), 1.0, 51)
    did = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [did]})["model"]["id"]
    plan = c.call("plan", {"model": model, "dt": 0.01})["id"]
    rng = random.Random(1)
    stats = {"rounds": 0, "noreply_retarget": 0, "noreply_cancel": 0, "switched": 0, "conflict": 0, "other": {}}
    t_end = time.time() + seconds
    try:
        for r in range(rounds):
            if time.time() > t_end:
                break
            _round(d, c, c2, c3, plan, rng, stats, r)
            if r % 50 == 49:
                print(stats, flush=True)
    finally:
        print("final", stats, flush=True)
        for cc in (c, c2, c3):
            cc.close()
        d.stop()
    return stats


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1000, float(sys.argv[2]) if len(sys.argv) > 2 else 1e18)
