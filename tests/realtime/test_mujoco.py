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
# tracked in real time: make test runs this module after the others, in two groups side by side (each a daemon and
# a MuJoCo simulator of its own; they use a third of a core each)
pytestmark = [pytest.mark.realtime, pytest.mark.xdist_group("mujoco")]

GOAL = DEFAULT + np.array([0.5, -0.3, 0.4, 0.4, 0.3, -0.3, 0.5])


@pytest.fixture(scope="module")
def physics(tmp_path_factory):
    import gc
    gc.collect()         # the test process's garbage from earlier modules (1,000-demo libraries) is not the
    #                      daemon's: a full collection in the middle of a watched execution stalls its threads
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
    # 1.5 s left the tube by 0.1 mm in 2 of 3 loaded CI runs, 2 s by 0.7 mm once beside the MuJoCo campaign (the
    # physics lagged the command; the executor stopped it, as it should): 3 s, the lag a third smaller
    t, X, V = quintic(DEFAULT, GOAL, 3.0, 151)
    log, progress = StateLog(c), Progress(c)
    ex = c.call("execute", {"plan": {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X},
                            "target": "panda"})
    assert ex["check"]["ok"]
    final = progress.final(30)
    assert final["state"] == "done", final.get("reason")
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
    assert max(k["force"] for k in touching) > 1.0 and 0.1 < touching[0]["t"] < 0.8
    assert np.abs(hit["positions"][:, :7] - X).max() > 0.02         # the ball held the arm back
    assert not any(k["obstacle"] for k in sim.contacts())          # the running robot's world has no ball


def test_the_controller_holds_any_free_configuration_at_rest(physics):
    """Computed torque at the robot's own inertia: 20 random in-limit configurations (free of self-collision under
    the pairs the gate checks) held for 2 s drift less than 5 mrad. The PD tuned at the default pose let 97 of 300
    such configurations drift past 5 mrad, up to 0.12 rad (python -m benches --only stop_hold)."""
    from benches.hold import free_configurations, hold_drift
    d, _ = physics
    sim = d.simulators["panda"]
    drift = hold_drift(sim.world, free_configurations(d.robots.get("panda"), 20, seed=3))
    assert drift.max() < 0.005, drift


def geom_clearance(world, robot_geoms, obstacle_geom, states, names):
    """The smallest MuJoCo distance [m] between the robot's collision geoms and an obstacle over ``states``
    (MuJoCo's own geometry: the URDF's meshes, not the gate's hulls), with ``mj_geomDistance``."""
    import mujoco
    m = world.model
    data = mujoco.MjData(m)
    best = np.inf
    for q in states:
        data.qpos[:] = world.full_q(q)
        mujoco.mj_kinematics(m, data)
        for g in robot_geoms:
            best = min(best, mujoco.mj_geomDistance(m, data, g, obstacle_geom, 0.2, None))
    return best


def at_rest_at(d, q, tol=2e-3, timeout=2.0):
    """Wait until the executor's freshest measured panda state is at ``q`` and at rest (what execute starts
    from): a fixed 0.15 s per campaign run was most of 7.5 s of waiting."""
    deadline = time.monotonic() + timeout
    while True:
        x, v, age = d.executor.states.measured("panda", PANDA)
        if (x is not None and age < 0.05 and np.abs(x - q).max() < tol
                and not (np.abs(np.nan_to_num(v)) > 0.02).any()):
            return
        assert time.monotonic() < deadline, ("the simulator did not settle at the start", x, v, age)
        time.sleep(0.005)


#: the campaign's two parts, 50 executions in all: each on a daemon and simulator of its own, so `make test` runs
#: them side by side (the second is a group of its own for pytest-xdist's --dist loadgroup)
CAMPAIGN = [pytest.param(7, 21, id="21_seed7"),            # beside it on its worker: this module's other tests
            pytest.param(8, 29, id="29_seed8", marks=pytest.mark.xdist_group("mujoco_campaign"))]


@pytest.mark.parametrize("seed, runs", CAMPAIGN)
def test_a_campaign_of_gated_plans_near_obstacles_never_comes_closer_than_half_the_margin(physics, seed, runs):
    """Random gate-ok reaches executed on the MuJoCo panda (50 over the two parts), each past a ball placed as near
    the hand's path as the gate certifies (to 8 mm); every joint state the simulator published is judged by
    MuJoCo's geom distances (a MuJoCo model of the test's own, from the URDF's meshes)."""
    from benches.bench_watch import nearest_certified_ball
    from plugins.simulators.mujoco_world import World
    d, c = physics
    sim = d.simulators["panda"]
    panda = d.robots.get("panda")
    rng = np.random.default_rng(seed)
    margin = d.robots.gate("panda").margin
    worst, outcomes, world = np.inf, [], None
    log, ends = StateLog(c), []
    c.bus.subscribe("motiond/executions/*", lambda p, key: ends.append(msgpack.unpackb(p)))
    for k in range(8 * runs):
        if len(outcomes) >= runs:
            break
        start = DEFAULT + rng.uniform(-0.4, 0.4, 7) * [1, 0.5, 1, 0.5, 1, 0.5, 1]
        goal = start + rng.uniform(-0.6, 0.6, 7) * [1, 0.5, 1, 0.5, 1, 0.5, 1]
        t, X, V = quintic(start, goal, 0.8, 41)
        plan = {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}
        if not c.call("check", {"robot": "panda", "trajectory": plan})["ok"]:
            continue
        P = ee(panda, PANDA, X, frame="panda_hand")
        side = np.cross(P[-1] - P[0], [0, 0, 1.0])
        if np.linalg.norm(side) < 1e-6:
            continue
        side /= np.linalg.norm(side)
        # the nearest passing gap in 5 cm .. 30 cm, to 8 mm, by bisection (the gate passes a ball farther out)
        ball = nearest_certified_ball(c, plan, P[20], side)
        if ball is None:
            continue
        sim.set_state(PANDA, list(start))
        at_rest_at(d, start)
        c.call("scene/set", {"obstacles": [ball]})
        log.clear()
        eid = c.call("execute", {"plan": plan, "target": "panda"})["execution"]
        deadline = time.time() + 20
        while not any(e["execution"] == eid and e["state"] in ("done", "aborted") for e in ends):
            assert time.time() < deadline, "the execution did not end"
            time.sleep(0.02)
        outcomes.append(next(e for e in ends if e["execution"] == eid and e["state"] in ("done", "aborted")))
        time.sleep(0.05)
        with log.lock:
            states = [q for _, q in log.states]
        if world is None:                      # the judge's own MuJoCo model, built once; the ball moves
            world = World(panda, [ball], sim.opts)
            ob = next(g for g in range(world.model.ngeom) if world.model.geom(g).name == "obstacle:ball")
            robot_geoms = [g for g in range(world.model.ngeom) if g != ob and world.model.geom_contype[g]]
        world.model.geom_pos[ob] = ball["pose"]["position"]
        worst = min(worst, geom_clearance(world, robot_geoms, ob, states, PANDA))
        assert worst >= margin / 2, (k, worst)
        c.call("scene/set", {"obstacles": []})
    c.call("scene/set", {"obstacles": []})
    done = [o for o in outcomes if o["state"] == "done"]
    assert len(outcomes) == runs and len(done) >= 0.8 * len(outcomes), [o.get("reason") for o in outcomes]
    print(f"campaign: {len(outcomes)} executed, {len(done)} done, closest published state {worst * 1000:.2f} mm; "
          f"aborted: {[o.get('reason') for o in outcomes if o['state'] != 'done']}")


def test_a_rollout_finds_contacts_between_the_points(physics):
    """Refinement learns from rollouts: a contact on the motion between two command points counts, not only
    one that lasts until the next point's time."""
    d, _ = physics
    sim = d.simulators["panda"]
    panda = d.robots.get("panda")
    t, X, _ = quintic(DEFAULT, GOAL, 1.0, 6)                       # points 0.2 s apart
    dense_t, dense, _ = quintic(DEFAULT, GOAL, 1.0, 201)
    P = ee(panda, PANDA, dense, frame="panda_hand_tcp")
    ball = sphere("pebble", P[70], 0.02)                           # the tcp passes it at t = 0.35 s
    names = panda.joint_names
    full = np.tile(panda.default_values(), (len(t), 1))
    full[:, :7] = X
    out = sim.rollout(names, t, full, obstacles=[ball])
    hit = [k for k in out["contacts"] if k["obstacle"]]
    assert hit and all(0.05 < k["t"] < 0.8 for k in hit), hit
    assert not any(abs(k["t"] - round(k["t"] / 0.2) * 0.2) < 1e-9 for k in hit)   # found between the points


def test_a_batch_of_rollouts_runs_on_worker_processes_and_equals_the_in_process_ones(tmp_path):
    """Refinement's rollouts ran one after the other (the controller loop holds the GIL: two threads measured
    1.0×); a batch now runs on worker processes (msgpack frames, no pickle), with the same results to the bit."""
    pytest.importorskip("mujoco")
    from tests.conftest import start_daemon
    d, _ = start_daemon(tmp_path / "data")
    try:
        sim = d.services.rollout_simulator("mujoco", "panda")
        q0 = sim.robot.default_values()
        t = np.linspace(0, 1.0, 101)
        s = t / t[-1]
        jobs = [{"t": t, "X": q0 + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None]
                 * (np.r_[0.4, -0.2, 0.3, 0.3, 0.2, -0.2, 0.4, 0.0] * (1 + 0.1 * k))} for k in range(4)]
        batch = sim.rollout_many(sim.names, jobs)
        pool = next(iter(sim._pools.values()))
        assert pool.alive() == sim.ROLLOUT_WORKERS == 2                    # the batch ran on the workers
        for job, out in zip(jobs, batch):
            own = sim.rollout(sim.names, job["t"], job["X"])
            assert np.array_equal(out["positions"], own["positions"]) and np.array_equal(out["efforts"],
                                                                                          own["efforts"])
        for p in pool.procs:                                     # workers that died: the pool is started again
            p.kill()
            p.wait()
        again = sim.rollout_many(sim.names, jobs[:2])
        assert np.array_equal(again[0]["positions"], batch[0]["positions"])
        procs = next(iter(sim._pools.values())).procs
    finally:
        d.stop()
    assert all(p.poll() is not None for p in procs)                   # the daemon's stop ends its workers
