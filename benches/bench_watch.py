"""The watch and the executed limits over a campaign on the MuJoCo panda, judged by an oracle of the bench's own.

    python -m benches --only watch

Random gate-ok reaches (0.8 s, 41 points, Hermite) from random starts, each past a 4 cm ball placed as near the
hand's path as the gate certifies (bisection to 8 mm), a third of them retargeted half-way to a new goal, executed
on the MuJoCo panda (``--simulate panda:mujoco``, 100 Hz). Every joint state the simulator published is judged
by an independent geometry — MuJoCo's ``mj_geomDistance`` on a MuJoCo model built here from the URDF's meshes —
and against the plan: an abort is *false* when every published state stayed ≥ 5 mm from the ball and within
0.1 rad of the commanded path. Printed: how the executions ended, each abort reason counted, the false-abort rate,
the closest published state to the ball; a sixth are cancelled half-way, and their brakes' commanded (junction
included) and executed accelerations over the limits are reported; and the executed velocity (finite differences of the published positions)
and acceleration (of the published velocities, MuJoCo's own) over 10 ms, over the robot's limits: worst, and how
many executions went over 1.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from collections import Counter

import msgpack
import numpy as np

from benches.common import loopback_endpoint, row

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])
RUNS = int(os.environ.get("MOTIOND_BENCH_WATCH_RUNS", "30"))
FALSE_CLEARANCE = 0.005      # [m] an abort whose states all kept this from the ball ...
FALSE_DEVIATION = 0.1        # [rad] ... and this near the commanded path was not needed


def quintic(q0, q1, duration, n):
    t = np.linspace(0.0, duration, n)
    s = t / duration
    X = q0 + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, q1 - q0)
    V = np.outer((30 * s**2 - 60 * s**3 + 30 * s**4) / duration, q1 - q0)
    return t, X, V


def sphere(name, p, r):
    return {"name": name, "shape": "sphere", "size": [r], "pose": {"position": [float(x) for x in p],
                                                                   "orientation": [0, 0, 0, 1]}}


def nearest_certified_ball(c, plan: dict, centre, side, radius: float = 0.04) -> dict | None:
    """A ball of ``radius`` beside ``centre`` along ``side``, as near as the gate certifies the panda ``plan``
    past it: the nearest passing gap in 5 … 30 cm, to 8 mm, by bisection (None: no gap in that range passes)."""
    def passes(gap):
        return c.call("check", {"robot": "panda", "trajectory": plan,
                                "obstacles": [sphere("ball", centre + gap * side, radius)]})["ok"]
    near, far = 0.05, 0.3
    if passes(near):
        far = near
    elif not passes(far):
        return None
    while far - near > 0.008:
        mid = 0.5 * (near + far)
        near, far = (near, mid) if passes(mid) else (mid, far)
    return sphere("ball", centre + far * side, radius)


def rows() -> list[dict]:
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return []
    from daemon.client import Client
    from daemon.config import Config
    from daemon.server import Daemon
    from plugins.simulators.mujoco_world import World
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-watch-"),
                      simulate=["panda:mujoco"], sim_rate=100.0, rerun={"mode": "off"},
                      execution={"lead": float(os.environ.get("MOTIOND_BENCH_LEAD", "0.02"))})   # execution.lead
    d = Daemon(cfg).start()
    states, ends, lock = [], [], threading.Lock()
    try:
        with Client([ep], timeout=60) as c:
            def on_state(p, key):
                m = msgpack.unpackb(p)
                with lock:
                    states.append((float(m["t"]), np.array(m["positions"], float),
                                   np.array(m.get("velocities") or [np.nan] * len(m["positions"]), float)))
            c.bus.subscribe("motiond/robots/panda/joint_states", on_state)
            c.bus.subscribe("motiond/executions/*", lambda p, key: ends.append(msgpack.unpackb(p)))
            sim, panda = d.simulators["panda"], d.robots.get("panda")
            vmax = np.array([j.velocity for j in panda.columns(PANDA)])
            amax = np.array([j.acceleration for j in panda.columns(PANDA)])
            rng = np.random.default_rng(1)
            world = ob = robot_geoms = None
            results = []
            from daemon import codec
            t, X, V = quintic(DEFAULT, DEFAULT + [0.3, 0.2, 0.1, 0.2, 0.1, 0.1, 0.1], 0.8, 41)
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
            model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]   # retargetable plans
            for k in range(10 * RUNS):
                if len(results) >= RUNS:
                    break
                start = DEFAULT + rng.uniform(-0.4, 0.4, 7) * [1, 0.5, 1, 0.5, 1, 0.5, 1]
                goal = start + rng.uniform(-0.6, 0.6, 7) * [1, 0.5, 1, 0.5, 1, 0.5, 1]
                try:
                    planned = c.call("plan", {"model": model, "start": start.tolist(), "goal": goal.tolist(),
                                              "duration": 0.8, "dt": 0.02})
                except Exception:  # noqa: BLE001 - a start or goal out of range
                    continue
                if not planned["check"]["ok"]:
                    continue
                p = codec.decode_arrays(planned)
                t, X, V = (np.asarray(p[k]) for k in ("t", "positions", "velocities"))
                plan = {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}
                P, _ = panda.fk(panda.to_q(PANDA, X), "panda_hand")
                mid_i = len(t) // 2
                side = np.cross(P[-1] - P[0], [0, 0, 1.0])
                if np.linalg.norm(side) < 1e-6:
                    continue
                side /= np.linalg.norm(side)
                ball = nearest_certified_ball(c, plan, P[mid_i], side)
                if ball is None:
                    continue
                sim.set_state(PANDA, list(start))
                time.sleep(0.3)
                c.call("scene/set", {"obstacles": [ball]})
                with lock:
                    states.clear()
                eid = c.call("execute", {"plan": planned["id"], "target": "panda"})["execution"]
                retarget = len(results) % 3 == 2
                cancel = len(results) % 6 == 1                 # a sixth stopped half-way: the brake's figures
                ex = d.executor.executions.get(eid)
                commanded = [X]
                if cancel:
                    time.sleep(0.35)
                    c.call(f"executions/{eid}/cancel", {})
                if retarget:
                    time.sleep(0.4)
                    new_goal = goal + rng.uniform(-0.15, 0.15, 7) * [1, 0.5, 1, 0.5, 1, 0.5, 1]
                    try:
                        c.call(f"executions/{eid}/retarget", {"goal": new_goal.tolist()})
                    except Exception:  # noqa: BLE001 - a refused retarget: the execution goes on
                        retarget = False
                deadline = time.time() + 20
                while not any(e["execution"] == eid and e["state"] in ("done", "aborted") for e in ends):
                    if time.time() > deadline:
                        break
                    time.sleep(0.02)
                time.sleep(0.05)
                end = next((e for e in ends if e["execution"] == eid and e["state"] in ("done", "aborted")),
                           {"state": "no end"})
                with lock:
                    got = list(states)
                if ex is not None:                       # what was commanded, the retargeted remainder too
                    commanded.append(np.asarray(ex.X)[:, :7])
                commanded = np.vstack(commanded)
                c.call("scene/set", {"obstacles": []})
                if world is None:
                    world = World(panda, [ball], sim.opts)
                    ob = next(g for g in range(world.model.ngeom) if world.model.geom(g).name == "obstacle:ball")
                    robot_geoms = [g for g in range(world.model.ngeom) if g != ob and world.model.geom_contype[g]]
                world.model.geom_pos[ob] = ball["pose"]["position"]
                results.append(_judge(world, robot_geoms, ob, got, commanded, end, retarget, vmax, amax))
                results[-1]["cancelled"] = cancel
                results[-1]["brake_ratio"] = float((ex.stop_info or {}).get("acceleration_ratio", 0.0)) if ex else 0.0
                A_plan = np.asarray(p.get("accelerations", np.zeros((1, 7))))
                results[-1]["plan_a_ratio"] = float((np.abs(A_plan) / amax).max())
                if os.environ.get("MOTIOND_BENCH_WATCH_DEBUG"):
                    print(f"  the plan's own acceleration ratio {results[-1]['plan_a_ratio']:.2f}", file=sys.stderr)
    finally:
        d.stop()
    cancelled = [r for r in results if r.get("cancelled")]
    aborted = [r for r in results if r["state"] != "done" and not r.get("cancelled")]
    false = [r for r in aborted if r["false"]]
    reasons = Counter(r["reason"].split(":")[0] for r in aborted)
    vr = np.array([r["v_ratio"] for r in results])
    ar = np.array([r["a_ratio"] for r in results])
    rate = len(false) / max(len(aborted), 1)
    for r in false[:6]:
        print(f"  false abort (clearance {r['clearance'] * 1e3:.1f} mm, off the path {r['deviation']:.3f} rad): "
              f"{r['reason'][:240]}", file=sys.stderr)
    # motiond_s: the share of executions stopped without need; anchor: every execution stopped without need (1.0)
    return [row("watch: executions stopped without need (MuJoCo campaign)",
                len(false) / max(len(results) - len(cancelled), 1),
                "all of them (1.0); the oracle's judgement", 1.0, false_abort_rate=round(rate, 3),
                executions=len(results), done=sum(r["state"] == "done" for r in results), aborted=len(aborted),
                false_aborts=len(false), retargeted=sum(r["retarget"] for r in results),
                reasons="; ".join(f"{k}: {v}" for k, v in reasons.most_common()),
                closest_mm=round(min(r["clearance"] for r in results) * 1e3, 2),
                executed_v_ratio_max=round(float(vr.max()), 3), executed_v_over_1=int((vr > 1).sum()),
                executed_a_ratio_max=round(float(ar.max()), 3), executed_a_over_1=int((ar > 1).sum()),
                planned_a_ratio_max=round(max(r.get("plan_a_ratio", 0.0) for r in results), 3),
                cancelled=len(cancelled),
                brake_commanded_a_ratio_max=round(max([r["brake_ratio"] for r in cancelled] or [0.0]), 3),
                brake_executed_a_ratio_max=round(max([r["a_ratio"] for r in cancelled] or [0.0]), 3))]


def _judge(world, robot_geoms, ob, states, commanded, end, retarget, vmax, amax) -> dict:
    import mujoco
    m = world.model
    data = mujoco.MjData(m)
    best = np.inf
    for _, q, _ in states:
        data.qpos[:] = world.full_q(q)
        mujoco.mj_kinematics(m, data)
        for g in robot_geoms:
            best = min(best, mujoco.mj_geomDistance(m, data, g, ob, 0.2, None))
    Q = np.array([q[:7] for _, q, _ in states]) if states else np.zeros((0, 7))
    W = np.array([w[:7] for _, _, w in states]) if states else np.zeros((0, 7))
    T = np.array([t for t, _, _ in states]) if states else np.zeros(0)
    dev = (np.abs(Q[:, None, :] - commanded[None]).max(axis=2).min(axis=1).max() if len(Q) else 0.0)
    v_ratio = a_ratio = 0.0
    if len(Q) > 4:
        dt = np.diff(T)
        ok = dt > 1e-4
        V = np.diff(Q, axis=0)[ok] / dt[ok, None]
        v_ratio = float((np.abs(V) / vmax).max())
        # accelerations from the velocities the simulator published (MuJoCo's qvel), over 10 ms steps: a second
        # difference of the positions amplified the states' timing jitter
        if np.isfinite(W).all() and len(W) > 2:
            A = np.diff(W, axis=0)[ok] / dt[ok, None]
            a_ratio = float((np.abs(A) / amax).max())
            if os.environ.get("MOTIOND_BENCH_WATCH_DEBUG"):
                i, j = np.unravel_index(np.argmax(np.abs(A) / amax), A.shape)
                print(f"  worst acceleration: joint {j + 1} {A[i, j]:.2f} rad/s² at {T[1:][ok][i] - T[0]:.3f} s "
                      f"of {T[-1] - T[0]:.2f} s (ratio {a_ratio:.2f})", file=sys.stderr)
    reason = end.get("reason") or ""
    return {"state": end.get("state"), "reason": reason, "retarget": retarget, "clearance": best,
            "false": end.get("state") == "aborted" and best >= FALSE_CLEARANCE and dev <= FALSE_DEVIATION,
            "deviation": dev, "v_ratio": v_ratio, "a_ratio": a_ratio}
