"""The main job (``make demo``): the whole teach-and-repeat loop over Zenoh, in one process.

A daemon with a simulated panda; a scripted 6-D "teleop" stream draws a figure
eight in the air; it is recorded through the ``pose`` input (IK), smoothed,
learned as a DMP, planned from where the robot stands to a new goal, checked by
the safety gate (and refused when a box is put in its way), and executed in the
simulator.
"""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from . import codec
from .client import Client, RemoteError
from .codec import as_array
from .config import DEFAULT_ENDPOINT, Config
from .server import Daemon

ROBOT = "panda"


def _endpoint() -> str:
    """The default endpoint, or a free loopback port when 7447 is taken."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", 7447))
            return DEFAULT_ENDPOINT
        except OSError:
            s.bind(("127.0.0.1", 0))
            return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def teleop_gesture(rate: float = 50.0, duration: float = 4.0, still: float = 0.5):
    """A figure eight in front of the robot, hand pointing down: (t, positions (T,3), quaternions (T,4))."""
    t = np.arange(int((duration + 2 * still) * rate)) / rate
    x = np.clip((t - still) / duration, 0.0, 1.0)
    s = 0.5 - 0.5 * np.cos(np.pi * x)            # eases in and out
    a = 2 * np.pi * s
    pos = np.stack([0.45 + 0.0 * a, 0.15 * np.sin(a), 0.45 + 0.08 * np.sin(2 * a)], axis=1)
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))   # [x, y, z, w]: 180° about x
    return t, pos, quat


def arr(v):
    return as_array(v, "reply", finite=False)


def step(n: int, text: str) -> None:
    print(f"[{n}] {text}", flush=True)


def main(simulator: str = "kinematic") -> int:
    t_start = time.time()
    root = Path(".demo")
    root.mkdir(exist_ok=True)
    data_dir = Path(tempfile.mkdtemp(prefix="run-", dir=root))
    endpoint = _endpoint()
    cfg = Config.load(None, listen=[endpoint], data_dir=str(data_dir), name="demo", simulate=[f"{ROBOT}:{simulator}"])
    with Daemon(cfg) as daemon, Client([endpoint], timeout=60) as c:
        info = c.call("info")
        step(1, f"motiond {info['version']} on {endpoint}; simulating {ROBOT} ({simulator}); learners {', '.join(info['learners'])}")

        states = {}
        c.bus.subscribe(f"motiond/robots/{ROBOT}/joint_states", lambda p, k: states.update(last=msgpack.unpackb(p)))
        session = c.call("record/start", {"robot": ROBOT, "input": "pose", "source": "teleop", "label": "eight"})
        t, pos, quat = teleop_gesture()
        t0 = time.time()
        for i in range(len(t)):
            c.bus.publish("motiond/inputs/teleop/pose", codec.pack(
                {"t": t0 + t[i], "position": pos[i].tolist(), "orientation": quat[i].tolist()}))
            time.sleep(max(0.0, t0 + t[i] + 0.02 - time.time()))
        time.sleep(0.1)
        demo = c.call("record/stop", {"session": session["session"]})["demo"]
        sm = c.call("demos/get", {"id": demo["id"]})["meta"]["smoothing"]
        step(2, f"recorded {demo['received']} teleop poses through IK as demo {demo['id']}: "
                f"{demo['unreachable']} unreachable; smoothed ({sm['method']}, every {sm.get('keep_every')}th sample, "
                f"still ends trimmed {sm.get('trimmed')}) to {demo['samples']} samples over {demo['duration']:.2f} s")

        learned = c.call("learn", {"learner": "dmp", "demos": [demo["id"]]})
        fit = learned["fit"]
        rel = np.array(fit["rmse"]) / np.maximum(np.array(fit["range"]), 1e-9)
        step(3, f"learned DMP {learned['model']['id']}: {fit['n_bases']} bases per joint, "
                f"reproduction RMSE ≤ {100 * rel.max():.2f} % of each joint's range")

        while "last" not in states:
            time.sleep(0.02)
        js = states["last"]
        names = learned["model"]["joint_names"]
        here = np.array([js["positions"][js["names"].index(n)] for n in names])
        demo_end = arr(c.call("demos/get", {"id": demo["id"]})["positions"])[-1]
        goal = demo_end + np.r_[-0.25, 0.1, np.zeros(len(names) - 2)]
        plan = c.call("plan", {"start": here.tolist(), "goal": goal.tolist(), "goal_tolerance": 1e-3})
        rep = plan["check"]
        step(4, f"planned {plan['id']} from where the robot stands to a new goal: {len(arr(plan['t']))} points, "
                f"{arr(plan['t'])[-1]:.2f} s, stop {plan['stop_reason']}; gate: {'safe' if rep['ok'] else 'UNSAFE'} "
                f"({rep['checked']} configurations, between points guaranteed, {1e3 * rep['seconds']:.1f} ms)")

        box = {"name": "box", "shape": "box", "size": [0.12, 0.12, 0.12],
               "pose": {"position": pos[len(pos) // 3].tolist(), "orientation": [0, 0, 0, 1]}}
        blocked = c.call("plan", {"start": here.tolist(), "goal": goal.tolist(), "obstacles": [box]})
        try:
            c.call("execute", {"plan": blocked["id"], "target": ROBOT, "obstacles": [box]})
            step(5, "a box in the way was not noticed (unexpected)")
        except RemoteError as e:
            first = e.payload["report"]["collisions"][0]
            step(5, f"with a box in the gesture's way the plan is refused: {e.code} — {first['a']} hits "
                    f"{first['b']} at t = {first['time']:.2f} s")

        done = threading.Event()
        progress = []

        def on_progress(p, k):
            m = msgpack.unpackb(p)
            progress.append(m)
            if m["state"] in ("done", "aborted"):
                done.set()
        c.bus.subscribe("motiond/executions/*", on_progress)
        time.sleep(0.1)
        ex = c.call("execute", {"plan": plan["id"], "target": ROBOT})
        done.wait(ex["duration"] + 10)
        time.sleep(0.3)
        sim = daemon.simulators[ROBOT].state()
        reached = np.array([sim["positions"][sim["names"].index(n)] for n in names])
        err = np.abs(reached - arr(plan["positions"])[-1]).max()
        step(6, f"executed {ex['execution']} on the simulated {ROBOT}: {progress[-1]['state']} after "
                f"{len(progress)} progress messages; final joint error {err:.4f} rad")

        # learning from outcomes: the hand must pass 4 cm above where it was at mid-movement
        mid = len(arr(plan["t"])) // 2
        hand = daemon.robots.get(ROBOT)
        Xp = arr(plan["positions"])
        tcp = hand.fk(hand.to_q(names, Xp[mid:mid + 1]), hand.end_effector)[0][0]
        refined = c.call("refine", {"model": learned["model"]["id"], "simulator": simulator, "episodes": 300, "rollouts": 10,
                                    "exploration": 0.03, "seed": 0,
                                    "request": {"start": here.tolist(), "goal": goal.tolist()},
                                    "rewards": [{"term": "via", "frame": hand.end_effector, "t": float(arr(plan["t"])[mid]),
                                                 "point": (tcp + [0, 0, 0.04]).tolist()},
                                                {"term": "demo", "weight": 0.1, "tolerance": 0.05}]}, timeout=600)
        better = c.call("plan", {"model": refined["model"]["id"], "start": here.tolist(), "goal": goal.tolist()})
        Xr = arr(better["positions"])
        miss = np.linalg.norm(hand.fk(hand.to_q(names, Xr[mid:mid + 1]), hand.end_effector)[0][0] - tcp - [0, 0, 0.04])
        step(7, f"refined {learned['model']['id']} by PoWER in the {simulator} simulator to pass 4 cm higher at "
                f"mid-movement: the miss went from 4.0 cm to {100 * miss:.1f} cm in {refined['episodes']} episodes "
                f"({refined['unsafe']} unsafe candidates never run); new model {refined['model']['id']}, "
                f"its plan {'safe' if better['check']['ok'] else 'UNSAFE'}")
        daemon.viz.flush()
    rrd = (data_dir / "motiond.rrd").resolve()
    print(f"data directory: {data_dir} (SQLite store motiond.db); done in {time.time() - t_start:.1f} s")
    print(f"rerun recording: {rrd}\n  view it with: .venv/bin/rerun {rrd}"
          "\n  robots/panda replays the demo (demo_time), the plan (plan_time) and the execution (wall_time);"
          "\n  checks/… marks where the boxed plan hits; models/… shows the DMP's forcing term vs its target")
    return 0
