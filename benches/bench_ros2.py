"""ROS 2 over rmw_zenoh and bags (issue 42's goals), each against the floor of the same job:

* ``ros2_joint_state_latency_p50``: a ROS JointState (CDR, rmw_zenoh's key and attachment) published by a plain
  zenoh peer, until motiond's ``robots/<robot>/joint_states`` reaches a subscriber beside it; anchor: the same CDR
  payload from the same peer to a plain subscriber (the transport's own latency). Goal: ≤ 1 ms added at p50.
* ``ros2_execute_to_first_trajectory``: ``execute`` sent until the peer (the controller) receives its first
  JointTrajectory; anchor: the goal, 5 ms.
* ``bag_import_joint_states``: ``daemon.bags.read_joint_states`` of a 20 s bag of 1 kHz joint states (sqlite3),
  per minute of recording; anchor: rosbags reading and deserialising each message, without even making columns
  (what the import did before its array path). Goal: a 10-minute bag in ≤ 10 s.
* ``retime_fastest_601_points``: the ``retime`` service round trip (fastest, 601 points); anchor: TOPP-RA on the
  same path called directly.
"""

from __future__ import annotations

import json
import struct
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benches.common import loopback_endpoint, row

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])


def _peer(ep: str):
    import zenoh
    conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "connect": {"endpoints": [ep]},
                                                "scouting": {"multicast": {"enabled": False}}}))
    return zenoh.open(conf)


def _joint_state_latency(d, ep, samples: int = 400):
    from plugins.drivers import rmw_zenoh as rz
    z = _peer(ep)
    key = rz.data_key(0, "/joint_states", rz.JOINT_STATE)
    sent: dict[float, float] = {}
    got_motiond, got_plain = [], []
    lock = threading.Lock()

    def on_motiond(sample):
        import msgpack
        m = msgpack.unpackb(sample.payload.to_bytes())
        with lock:
            t0 = sent.get(round(m["positions"][0], 9))
            if t0 is not None:
                got_motiond.append(time.perf_counter() - t0)

    def on_plain(sample):
        m = rz.decode(rz.JOINT_STATE, sample.payload.to_bytes())
        with lock:
            t0 = sent.get(round(float(m.position[0]), 9))
            if t0 is not None:
                got_plain.append(time.perf_counter() - t0)
    sub_m = z.declare_subscriber("motiond/robots/panda/joint_states", on_motiond)
    sub_p = z.declare_subscriber(key, on_plain)
    pub = z.declare_publisher(key)
    time.sleep(0.5)
    gid = bytes(16)
    for k in range(samples):
        q = DEFAULT.copy()
        q[0] = 1e-4 * (k + 1)
        ns = time.time_ns()
        payload = rz.encode(rz.JOINT_STATE, rz.joint_state(ns, PANDA, q, np.zeros(7)))
        with lock:
            sent[round(q[0], 9)] = time.perf_counter()
        pub.put(payload, attachment=struct.pack("<Qq", k + 1, ns) + b"\x10" + gid)
        time.sleep(0.005)
    time.sleep(0.3)
    sub_m.undeclare()
    sub_p.undeclare()
    return z, float(np.median(got_motiond)), float(np.median(got_plain)), len(got_motiond), samples


def _first_trajectory(d, c, z) -> float:
    from plugins.drivers import rmw_zenoh as rz
    zid = str(z.info.zid())
    token = z.liveliness().declare_token(rz.entity_token(0, zid, 0, 3, "MS", "controllers",
                                                         "/arm_controller/joint_trajectory", rz.JOINT_TRAJECTORY,
                                                         rz.SUBSCRIBER_QOS))
    first = []
    sub = z.declare_subscriber(rz.data_key(0, "/arm_controller/joint_trajectory", rz.JOINT_TRAJECTORY),
                               lambda s: first.append(time.perf_counter()))
    pub = z.declare_publisher(rz.data_key(0, "/joint_states", rz.JOINT_STATE))
    stop = threading.Event()

    def states():                               # the robot at rest, at 100 Hz
        while not stop.wait(0.01):
            pub.put(rz.encode(rz.JOINT_STATE, rz.joint_state(time.time_ns(), PANDA + ["panda_finger_joint1"],
                                                             np.append(DEFAULT, 0.02), np.zeros(8))))
    th = threading.Thread(target=states, daemon=True)
    th.start()
    time.sleep(1.0)
    t = np.linspace(0, 1.0, 51)
    X = np.tile(DEFAULT, (51, 1))
    X[:, 0] += 0.2 * (10 * (t ** 3) - 15 * t ** 4 + 6 * t ** 5)
    best = float("inf")
    for _ in range(3):
        first.clear()
        t0 = time.perf_counter()
        ex = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X}, "target": "panda"})
        deadline = time.perf_counter() + 2
        while not first and time.perf_counter() < deadline:
            time.sleep(0.0005)
        if first:
            best = min(best, first[0] - t0)
        c.call(f"executions/{ex['execution']}/cancel", {})
        time.sleep(0.3)
    stop.set()
    th.join()
    sub.undeclare()
    token.undeclare()
    return best


def _bag_rows() -> list[dict]:
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from daemon.bags import read_joint_states
    ts = get_typestore(Stores.ROS2_JAZZY)
    JS, H, Time = (ts.types[n] for n in ("sensor_msgs/msg/JointState", "std_msgs/msg/Header",
                                          "builtin_interfaces/msg/Time"))
    path = Path(tempfile.mkdtemp(prefix="motiond-bench-bag-")) / "minute"
    seconds, rate = 20, 1000
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("/joint_states", JS.__msgtype__, typestore=ts)
        for k in range(seconds * rate):
            ns = 1_700_000_000 * 10**9 + k * 1_000_000
            q = DEFAULT + 0.1 * np.sin(k / rate)
            msg = JS(header=H(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=""), name=PANDA,
                     position=q, velocity=np.zeros(7), effort=np.zeros(0))
            w.write(conn, ns, ts.serialize_cdr(msg, JS.__msgtype__))

    def floor():
        with AnyReader([path], default_typestore=ts) as r:
            for c, _, raw in r.messages():
                r.deserialize(raw, c.msgtype)
    t0 = time.perf_counter()
    rec = read_joint_states(path)
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    floor()
    anchor = time.perf_counter() - t0
    per_minute = ours / seconds * 60
    return [row("bag_import_joint_states", per_minute, "rosbags deserialising each message (the import before)",
                anchor / seconds * 60, messages=rec.messages, samples=len(rec.t),
                ten_minutes_s=10 * per_minute, target_s=10.0, met=10 * per_minute <= 10.0,
                note="per minute of a 1 kHz, 7-joint recording")]


def _retime_row(c) -> list[dict]:
    from benches.common import best_of_interleaved
    from daemon import timing
    from plugins.robots import preset_factory
    joints = preset_factory("panda")("panda", {}).columns(PANDA)
    t = np.linspace(0, 12.0, 601)
    s = t / 12.0
    X = DEFAULT + np.outer(10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5, [0.9, 0.3, 0, 0.3, 0, 0, 0])
    req = {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X}}

    def service():
        c.call("retime", req)

    def direct():
        timing.fastest(PANDA, joints, t, X, 0.01)
    ours, anchor = best_of_interleaved([service, direct], repeat=5, budget=1.0)
    return [row("retime_fastest_601_points", ours, "TOPP-RA on the same path, called directly", anchor)]


def rows() -> list[dict]:
    from daemon.client import Client
    from daemon.config import Config
    from daemon.server import Daemon
    ep = loopback_endpoint()
    robots = {"panda": {"preset": "panda", "driver": "ros2", "ros2": {"controller": "/arm_controller"}}}
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-"), robots=robots,
                      rerun={"mode": "off"})
    out = []
    with Daemon(cfg) as d, Client([ep], timeout=60) as c:
        z, motiond_p50, plain_p50, got, sent = _joint_state_latency(d, ep)
        out.append(row("ros2_joint_state_latency_p50", motiond_p50, "the same CDR to a plain subscriber", plain_p50,
                       added_ms=(motiond_p50 - plain_p50) * 1e3, target_added_ms=1.0,
                       met=(motiond_p50 - plain_p50) <= 1e-3, received=got, sent=sent))
        first = _first_trajectory(d, c, z)
        out.append(row("ros2_execute_to_first_trajectory", first, "target: 5 ms", 0.005, met=first <= 0.005))
        out.extend(_retime_row(c))
        z.close()
    out.extend(_bag_rows())
    return out
