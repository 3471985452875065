"""Stopping and holding on the MuJoCo panda.

* ``hold``: 300 random in-limit configurations free of self-collision (the pairs the gate
  checks), each held at rest for 2 s by the simulator's controller (computed torque at the
  robot's own inertia) — against the joint-space PD tuned at the default pose that it
  replaced (the anchor). Reported: the largest drift, and how many drift past 5 mrad.
* ``stop``: a reach with joint 1 at its peak speed when a scene change puts an obstacle on
  the rest of the path; the executor brakes along the path within the acceleration limits.
  Reported: from ``scene/add`` to rest (all joints under 0.01 rad/s in the published states),
  the time [s], joint 1's travel [rad] and the hand's [m], against v²/(2·a_max) (the
  shortest stop the limit allows, the anchor).

    python -m benches --only stop_hold
"""

from __future__ import annotations

import math
import tempfile
import threading
import time

import msgpack
import numpy as np

from benches.common import PANDA_ARM, PANDA_DEFAULT, loopback_endpoint, row
from benches.hold import free_configurations, hold_drift


def _pd_at_default(world):
    """The controller the simulator had before: a joint PD with gains from the inertia at the default pose."""
    import mujoco
    m = world.model
    d = world.new_data(world.robot.default_values())
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    inertia = np.maximum(np.diag(M)[world.dadr], 1e-4)
    kp, kd = inertia * world.kp, inertia * world.kd

    def step(d, q_ref, v_ref, a_ref=None):
        q, v = d.qpos[world.qadr], d.qvel[world.dadr]
        d.ctrl[world.act] = np.clip(kp * (q_ref - q) + kd * (v_ref - v), world.lo, world.hi)
        mujoco.mj_step(m, d)
    return step


def hold_rows(n: int = 300) -> list[dict]:
    from daemon.robots import RobotManager
    from daemon.store import Store
    from plugins.simulators.mujoco_world import World, options
    from daemon.plugins import PluginHost
    from daemon.config import Config
    cfg = Config.load(None, data_dir=tempfile.mkdtemp(prefix="motiond-bench-"), rerun={"mode": "off"})
    host = PluginHost()
    host.load_entry_points()
    robot = RobotManager(host, cfg, Store(cfg.data_dir)).get("panda")     # with the verified self-collision pairs
    configs = free_configurations(robot, n, seed=0)
    world = World(robot, [], options({}))
    t0 = time.perf_counter()
    ours = hold_drift(world, configs)
    ours_s = time.perf_counter() - t0
    old = World(robot, [], options({}))
    old.control_step = _pd_at_default(old)
    theirs = hold_drift(old, configs)
    return [row("mujoco_hold_drift_max", float(ours.max()), "PD tuned at the default pose", float(theirs.max()),
                configurations=n, over_5mrad=int((ours > 0.005).sum()), anchor_over_5mrad=int((theirs > 0.005).sum()),
                anchor_median=float(np.median(theirs)), seconds=ours_s,
                note="values are radians of drift over 2 s, not seconds")]


def stop_rows() -> list[dict]:
    from daemon.client import Client
    from daemon.config import Config
    from daemon.server import Daemon
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-"), rerun={"mode": "off"},
                      simulate=["panda:mujoco"], sim_rate=100.0)
    out = []
    with Daemon(cfg) as d, Client([ep], timeout=30) as c:
        panda, sim = d.robots.get("panda"), d.simulators["panda"]
        amax = panda.by_name["panda_joint1"].acceleration
        states, ends = [], []
        lock = threading.Lock()

        def on_state(p, k):
            m = msgpack.unpackb(p)
            with lock:
                states.append((time.monotonic(), np.array(m["positions"][:7]), np.array(m["velocities"][:7])))
        c.bus.subscribe("motiond/robots/panda/joint_states", on_state)
        c.bus.subscribe("motiond/executions/*", lambda p, k: ends.append(msgpack.unpackb(p)))
        for travel, duration in ((0.8, 1.5), (1.4, 1.5)):
            q0 = np.array(PANDA_DEFAULT) - [travel / 2, 0, 0, 0, 0, 0, 0]
            sim.set_state(PANDA_ARM, list(q0))
            time.sleep(0.5)
            t = np.linspace(0, duration, 151)
            s = t / duration
            X = q0 + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [travel, 0, 0, 0, 0, 0, 0])
            V = np.outer((30 * s**2 - 60 * s**3 + 30 * s**4) / duration, [travel, 0, 0, 0, 0, 0, 0])
            tcp = panda.fk(panda.to_q(PANDA_ARM, X[-1:]), "panda_hand_tcp")[0][0]
            c.call("execute", {"plan": {"joint_names": PANDA_ARM, "t": t, "positions": X, "velocities": V},
                               "target": "panda"})
            time.sleep(duration / 2 - 0.02)
            t_add = time.monotonic()
            c.call("scene/add", {"obstacles": [{"name": "late", "shape": "sphere", "size": [0.04],
                                                "pose": {"position": tcp.tolist(), "orientation": [0, 0, 0, 1]}}]})
            time.sleep(1.0)
            with lock:
                after = [(ts, q, v) for ts, q, v in states if ts >= t_add]
            v0 = float(abs(after[0][2][0]))
            rest = next(i for i, (_, _, v) in enumerate(after) if np.abs(v).max() < 0.01)
            hand = panda.fk(panda.to_q(PANDA_ARM, np.array([after[0][1], after[rest][1]])), "panda_hand")[0]
            stop_s = after[rest][0] - t_add
            out.append(row(f"stop_after_scene_change_{v0:.2f}rad_s", stop_s, "v²/(2 a_max) of joint 1",
                           math.sqrt(2 * (v0 ** 2 / (2 * amax)) / amax) if v0 > 0 else 0.0,
                           joint1_travel=float(abs(after[rest][1][0] - after[0][1][0])),
                           min_travel=v0 ** 2 / (2 * amax), hand_travel=float(np.linalg.norm(hand[1] - hand[0])),
                           final=ends[-1].get("state") if ends else None,
                           note="ratio < 1: slower than the shortest stop the limit allows (the path's own "
                                "acceleration is kept)"))
            c.call("scene/remove", {"names": ["late"]})
    return out


def rows() -> list[dict]:
    return stop_rows() + hold_rows()
