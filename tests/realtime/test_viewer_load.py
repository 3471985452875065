"""Issue 40's viewer, with what a viewer may send: checks of 300,000 points as nested lists (22 MB each, under
max_payload), looped from a process of their own while the operator's execution runs. Before, the decoding
and freeing of each held the GIL up to seconds (one np.array call 190 ms, full collections of the millions of
lists 30–116 ms each, the free 82 ms): the command stream stopped for 1.6 s and the execution ended aborted
('did not arrive'). Now they give way (daemon/codec.py, daemon/handoff.py): it ends done, every point sent."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest

from benches.bench_starvation import viewer_process
from daemon.client import Client
from tests.conftest import start_daemon
from tests.test_safe_execution import DEFAULT, PANDA, quintic

pytestmark = [pytest.mark.realtime, pytest.mark.solo]     # its load would starve others' real time


def test_an_execution_beside_a_viewers_22_mb_nested_list_checks_ends_done_with_every_point_sent(tmp_path):
    d, ep = start_daemon(tmp_path / "data", simulate=["panda"], sim_rate=100.0)
    stamps = []
    d.local_commands.setdefault("panda", []).append(
        lambda msg, key: stamps.append(time.perf_counter()) if "positions" in msg else None)
    viewer = viewer_process("--big", ep, "300000")     # a process of its own, as a viewer on another machine
    try:
        size = int(viewer.stdout.readline())
        assert size > 20_000_000
        time.sleep(2.0)                                  # the first checks are being decoded and gated
        t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.4, 0.2, 0, 0.2, 0, 0, 0]), 4.0, 401)
        with Client([ep], timeout=60) as c:
            ended = threading.Event()
            final = {}

            def on_progress(payload, key):
                m = msgpack.unpackb(payload)
                if m.get("state") in ("done", "aborted"):
                    final.update(m)
                    ended.set()
            reply = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X}, "target": "panda"})
            sub = c.bus.subscribe(f"motiond/executions/{reply['execution']}", on_progress)
            assert ended.wait(30), "the execution did not end"
            c.bus.unsubscribe(sub)
    finally:
        viewer.stdin.close()
        answered = int(viewer.stdout.read().split()[-1])
        viewer.wait(120)
        d.stop()
    gaps = np.diff(stamps)
    assert final["state"] == "done", (final, f"longest pause between command points {gaps.max() * 1e3:.0f} ms")
    assert len(stamps) == len(t) and answered >= 1
    print(f"longest pause {gaps.max() * 1e3:.1f} ms, {answered} checks answered")
