"""The GIL handed to a real-time thread on time (daemon/handoff.py): how late a 1 ms real-time sleeper wakes
while request work runs beside it in the same process. Two kinds of request work, each run as the service
runs it: the IK of unreachable poses (the panda), a coupled DMP plan (integrated step by step), the decoding
of a check among 200 boxes (msgpack, then the walk over its values) and the gate's check of a 3,000-point sweep
among 200 boxes about the arm (pinocchio holds the GIL for a whole batch of configurations). The anchor
is the same work with the checkpoints switched off. That is how the daemon behaved before: the work's small
C calls release and re-take the GIL, so the waiting thread's timeout starts over each time and it is never
forced in.

    python -m benches --only handoff

The ratio is the anchor's p99 lateness over motiond's (above 1: the checkpoints help). The worst case of
each is in the notes. The coupled plan's checkpoint is in plugins/learners/coupling.py, the IK's in
daemon/ik.py, the decoding's in daemon/codec.py, the gate's between its batches in daemon/safety/gate.py.
"""

from __future__ import annotations

import tempfile
import threading
import time

import numpy as np

from benches.common import PANDA_ARM, PANDA_DEFAULT, loopback_endpoint, row
from daemon import codec, handoff
from daemon.config import Config
from daemon.server import Daemon

SECONDS = 4.0


def _lateness(work, seconds: float = SECONDS) -> np.ndarray:
    """[ms] how late a 1 ms ``handoff.sleep`` woke, again and again for ``seconds``, while ``work()`` loops
    in another thread."""
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            work()
    th = threading.Thread(target=loop, daemon=True)
    th.start()
    time.sleep(0.2)
    handoff.motion_started()        # as an execution does: the collector leaves what exists alone meanwhile
    late = []
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            t0 = time.perf_counter()
            handoff.sleep(0.001)
            late.append(time.perf_counter() - t0 - 0.001)
    finally:
        handoff.release()
        handoff.motion_ended()
        stop.set()
        th.join(30)
    return np.array(late) * 1e3


def _without_checkpoints(modules, work) -> np.ndarray:
    """:func:`_lateness` with ``checkpoint`` a no-op in ``modules`` (the anchor)."""
    saved = [m.checkpoint for m in modules]
    try:
        for m in modules:
            m.checkpoint = lambda: None
        return _lateness(work)
    finally:
        for m, f in zip(modules, saved):
            m.checkpoint = f


def rows() -> list[dict]:
    import daemon.ik as ik_module
    import plugins.learners.coupling as coupling_module
    ep = loopback_endpoint()
    cfg = Config.load(None, listen=[ep], data_dir=tempfile.mkdtemp(prefix="motiond-bench-handoff-"),
                      rerun={"mode": "off"})
    d = Daemon(cfg).start()
    try:
        solver = d.robots.get("panda").ik_solver()
        far = np.tile([5.0, 0.0, 0.0], (20, 1))
        up = np.tile([0.0, 0.0, 0.0, 1.0], (20, 1))

        def ik():
            solver.solve(far, up, restart_budget=5)
        t = np.linspace(0.0, 3.0, 301)
        X = np.asarray(PANDA_DEFAULT) + np.outer(np.sin(t), [0.4, 0.2, 0.0, 0.2, 0.0, 0.0, 0.0])
        demo = d.services.demos_add({"robot": "panda", "joint_names": PANDA_ARM, "t": t, "positions": X})["id"]
        model = d.services.learn({"learner": "dmp", "demos": [demo]})["model"]["id"]
        ball = [{"name": "ball", "shape": "sphere", "size": [0.05],
                 "pose": {"position": [0.5, 0.0, 0.4], "orientation": [0, 0, 0, 1]}}]

        def plan():
            d.services.plan({"model": model, "obstacles": ball, "coupling": True, "dt": 0.005})
        # the door of a viewer's check among 200 boxes: msgpack and the walk over its values (a numpy call per list)
        boxes = [{"name": f"b{i}", "shape": "box", "size": [0.02, 0.02, 0.02],
                  "pose": {"position": [3.0, 0.05 * i, 0.1], "orientation": [0, 0, 0, 1]}} for i in range(200)]
        payload = codec.pack({"robot": "panda", "trajectory": {"joint_names": PANDA_ARM, "t": t, "positions": X},
                              "obstacles": boxes})

        def decode():
            codec.unpack(payload, cfg.max_payload)
        # a check of a 3,000-point sweep among 200 boxes about the arm: the gate's collision batches (pinocchio
        # holds the GIL for a whole batch)
        near = [{"name": f"n{i}", "shape": "box", "size": [0.02, 0.02, 0.02],
                 "pose": {"position": [0.3 + 0.01 * (i % 10), -0.5 + 0.05 * (i // 10), 0.3],
                          "orientation": [0, 0, 0, 1]}} for i in range(199)]
        near.append({"name": "at_the_hand", "shape": "box", "size": [0.1, 0.1, 0.1],
                     "pose": {"position": [0.31, 0.0, 0.59], "orientation": [0, 0, 0, 1]}})
        ts = np.linspace(0.0, 6.0, 3000)
        sweep = {"joint_names": PANDA_ARM, "t": ts,
                 "positions": np.asarray(PANDA_DEFAULT) + np.outer(np.sin(ts), [1.2, 0.6, 0.0, 0.5, 0.0, 0.0, 0.0])}

        def check():
            d.services.check({"robot": "panda", "trajectory": sweep, "obstacles": near})
        import daemon.safety.gate as gate_module
        out = []
        for name, work, modules in (("ik of unreachable poses", ik, [ik_module]),
                                    ("coupled DMP plan", plan, [coupling_module]),
                                    ("decoding a check among 200 boxes", decode, [codec]),
                                    ("a 3,000-point check among 200 boxes", check, [gate_module])):
            with_ = _lateness(work)
            without = _without_checkpoints(modules, work)
            out.append(row(f"GIL handoff beside {name}: 1 ms sleeper's lateness p99",
                           float(np.percentile(with_, 99)) / 1e3,
                           "the same work without checkpoints (p99)", float(np.percentile(without, 99)) / 1e3,
                           max_ms=float(with_.max()), anchor_max_ms=float(without.max()),
                           wakeups=len(with_), anchor_wakeups=len(without)))
        return out
    finally:
        d.stop()
