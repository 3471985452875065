"""The mujoco simulator: a gated plan executed over Zenoh on a panda with mass, gravity and contacts."""

import time

import msgpack
import numpy as np
import pytest

from daemon.codec import as_array
from daemon.client import Client
from tests.conftest import start_daemon
from tests.test_safe_execution import DEFAULT, PANDA, Progress, StateLog, ee, quintic, sphere

pytest.importorskip("mujoco")

GOAL = DEFAULT + np.array([0.5, -0.3, 0.4, 0.4, 0.3, -0.3, 0.5])


@pytest.fixture(scope="module")
def physics(tmp_path_factory):
    d, ep = start_daemon(tmp_path_factory.mktemp("mj") / "data", simulate=["panda:mujoco"], sim_rate=100.0)
    c = Client([ep], timeout=30)
    try:
        yield d, c
    finally:
        c.close()
        d.stop()


def test_mujoco_tracks_a_gated_plan_within_a_centiradian(physics):
    d, c = physics
    sim = d.simulators["panda"]
    assert type(sim).__name__ == "MujocoSimulator"
    sim.set_state(PANDA, list(DEFAULT))
    time.sleep(0.2)
    held = sim.state()["positions"][:7]
    assert np.abs(held - DEFAULT).max() < 1e-3                       # gravity compensated: it does not sag
    t, X, V = quintic(DEFAULT, GOAL, 1.5, 76)
    log, progress = StateLog(c), Progress(c)
    ex = c.call("execute", {"plan": {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X},
                            "target": "panda"})
    assert ex["check"]["ok"]
    assert progress.final(30)["state"] == "done"
    time.sleep(0.1)
    with log.lock:
        states = list(log.states)
    Q = np.array([q[:7] for _, q in states])
    # every measured state is within 0.01 rad of the commanded path (linear between the points)
    err = min_distance_to_path(Q, X)
    assert err.max() < 0.01, err.max()
    assert np.abs(sim.state()["positions"][:7] - GOAL).max() < 0.005
    got = []
    sub = c.bus.subscribe("motiond/robots/panda/joint_states", lambda p, k: got.append(msgpack.unpackb(p)))
    time.sleep(0.1)
    c.bus.unsubscribe(sub)
    assert len(got[-1]["efforts"]) == len(got[-1]["names"]) and abs(got[-1]["efforts"][3]) > 1.0   # the elbow holds the arm


def min_distance_to_path(Q, X):
    """Distance of each measured configuration to the nearest command point's segment (densely sampled)."""
    s = np.linspace(0, 1, 11)[:, None, None]
    dense = (X[:-1][None] * (1 - s) + X[1:][None] * s).reshape(-1, X.shape[1])
    return np.array([np.abs(dense - q).max(axis=1).min() for q in Q])


def test_a_plan_into_an_obstacle_makes_contact_and_the_contact_is_reported(physics):
    d, c = physics
    sim = d.simulators["panda"]
    panda = d.robots.get("panda")
    t, X, _ = quintic(DEFAULT, GOAL, 1.0, 51)
    mid = ee(panda, PANDA, X, frame="panda_link7")[25]
    ball = sphere("ball", mid, r=0.06)
    report = c.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X},
                              "obstacles": [ball]})
    assert not report["ok"]                                        # the gate would never send it
    names = panda.joint_names
    full = np.tile(panda.default_values(), (len(t), 1))
    full[:, :7] = X
    free = sim.rollout(names, t, full)
    assert free["contacts"] == [] and np.abs(free["positions"][:, :7] - X).max() < 0.01
    hit = sim.rollout(names, t, full, obstacles=[ball])
    touching = [k for k in hit["contacts"] if k["obstacle"]]
    assert touching and {touching[0]["a"], touching[0]["b"]} & {"ball"}
    assert max(k["force"] for k in touching) > 1.0 and 0.2 < touching[0]["t"] < 0.8
    assert np.abs(hit["positions"][:, :7] - X).max() > 0.02         # the ball held the arm back
    assert not any(k["obstacle"] for k in sim.contacts())          # the running robot's world has no ball
