"""daemon/handoff.py: request work hands the GIL to a real-time thread whose wake-up time has passed, and only
then. How much that helps is measured by ``python -m benches --only handoff``: a 1 ms sleeper beside an IK of
unreachable poses waited up to 66 ms for the GIL without the checkpoints, and 0.2 ms with them."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from daemon import handoff


class _CountingTime:
    """The module's clock as it is, its sleeps counted."""

    def __init__(self):
        self.sleeps = 0
        self.monotonic = time.monotonic

    def sleep(self, s):
        self.sleeps += 1
        time.sleep(s)


@pytest.fixture
def wide_window(monkeypatch):
    """A real-time thread registered as due stays due for 0.1 s, not ACTIVE_S (5 ms): on a loaded machine the work
    under test may reach its first checkpoint only after 5 ms, when the fake thread was already forgotten and
    no hand-off happened (a test failed so, 0 sleeps, beside two busy processes)."""
    monkeypatch.setattr(handoff, "ACTIVE_S", 0.1)


@pytest.fixture
def counted(monkeypatch):
    clock = _CountingTime()
    monkeypatch.setattr(handoff, "time", clock)
    yield clock
    with handoff._lock:
        handoff._wakes.clear()
        handoff._due[0] = float("inf")


def test_a_checkpoint_costs_nothing_while_no_real_time_thread_is_due(counted):
    ev = threading.Event()
    th = threading.Thread(target=lambda: handoff.wait(ev, 5.0))      # due in 5 s
    th.start()
    try:
        for _ in range(10_000):
            handoff.checkpoint()
        assert counted.sleeps == 0
        assert handoff.pending() == 1
    finally:
        ev.set()
        th.join()


def test_a_real_time_thread_past_its_wake_up_is_handed_the_gil_until_it_sleeps_again(counted):
    """A woken thread is served until it registers its next wake-up (it sleeps again); one that never does
    (ended without release, or stuck elsewhere) is forgotten ACTIVE_S after its wake-up time, so request work
    is never slowed for longer."""
    due = time.monotonic() - 0.001
    handoff._set(12345, due)                             # due: a thread waiting for the GIL, or working
    t0 = time.monotonic()
    handoff.checkpoint()
    # it kept handing off for the whole window, not one short sleep only (under load one sleep of HANDOFF_S can
    # itself outlast the window: then one is all it takes)
    assert counted.sleeps >= 1 and time.monotonic() - due >= handoff.ACTIVE_S
    assert time.monotonic() - t0 <= handoff.ACTIVE_S + 0.05
    assert handoff.pending() == 0                        # gone: pruned after ACTIVE_S
    before = counted.sleeps
    handoff.checkpoint()
    assert counted.sleeps == before


def test_a_thread_that_sleeps_again_is_no_longer_waited_for(counted):
    ev = threading.Event()
    woke, slept = threading.Event(), threading.Event()

    def rt():
        handoff.wait(ev, 0.0)          # due at once
        woke.set()
        slept.wait(5)
        handoff.wait(ev, 5.0)          # its next wake-up, in 5 s
    th = threading.Thread(target=rt)
    th.start()
    try:
        woke.wait(5)
        slept.set()
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline:
            handoff.checkpoint()
            with handoff._lock:
                if all(at > time.monotonic() + 1 for at in handoff._wakes.values()) and handoff._wakes:
                    break
        before = counted.sleeps
        for _ in range(1000):
            handoff.checkpoint()
        assert counted.sleeps == before
    finally:
        ev.set()
        th.join()


def test_wait_and_sleep_register_the_wake_up_and_release_forgets_it(counted):
    handoff.sleep(0.001)
    assert handoff.pending() == 1          # still served until it sleeps again: its work may release the GIL
    handoff.release()
    assert handoff.pending() == 0
    assert handoff.wait(threading.Event(), 0.001) is False
    handoff.release()


def test_the_ik_descent_hands_off(counted, wide_window, daemon):
    """The IK's descent (np.linalg.solve releases the GIL at every step) reaches a checkpoint: removing it
    fails this test."""
    solver = daemon.robots.get("panda").ik_solver()
    handoff._set(4242, time.monotonic() + 0.002)         # a real-time thread due in 2 ms, that never runs
    solver.solve(np.array([[5.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.0, 1.0]]), restart_budget=2)
    assert counted.sleeps >= 1


def test_the_coupled_dmp_integration_hands_off(counted, wide_window):
    """The coupled DMP's step-by-step integration reaches a checkpoint: removing it fails this test."""
    from plugins.learners import coupling
    handoff._set(4343, time.monotonic() + 0.002)
    n = 3
    coupling.integrate(lambda tt: np.zeros((len(tt), n)), np.zeros(n), np.zeros(n), np.ones(n), 100.0, 1.0, 0.0,
                       0.01, 1.0, lambda y, v: (y, v, None), np.array([[5.0, 5.0, 5.0]]), np.array([0.1]),
                       {**coupling.DEFAULTS})
    assert counted.sleeps >= 1


def test_the_check_of_a_payloads_values_hands_off(counted, wide_window):
    """The walk that refuses NaN, deep nesting and long strings (codec.check_values) makes a small numpy call
    per list: beside a loop decoding a check with 200 obstacles, a 1 ms real-time sleeper woke p50 183 ms late
    (the switch interval never ran out: each call released and re-took the GIL), 0.1 ms with a checkpoint.
    Removing it fails this test."""
    from daemon import codec
    obstacles = [{"name": f"b{i}", "shape": "box", "size": [0.02, 0.02, 0.02],
                  "pose": {"position": [3.0, 0.05 * i, 0.1], "orientation": [0, 0, 0, 1]}} for i in range(200)]
    handoff._set(4444, time.monotonic() + 0.002)
    time.sleep(0.003)
    codec.check_values({"robot": "panda", "obstacles": obstacles})
    assert counted.sleeps >= 1


def test_the_collector_leaves_what_existed_alone_while_an_execution_streams():
    """Executions freeze the objects that existed when the first began (one O(1) move) and the last to end
    unfreezes them; nested executions keep the freeze until the last ends."""
    import gc
    gc.unfreeze()
    junk = [[i] for i in range(1000)]                 # tracked objects that exist before the motion
    handoff.motion_started()
    try:
        frozen = gc.get_freeze_count()
        assert frozen >= 1000
        handoff.motion_started()                      # a second execution on another robot
        handoff.motion_ended()
        # still frozen: one execution streams (other threads of this process may free a few frozen objects,
        # so the count can drop by those, never back to what an unfreeze leaves)
        assert gc.get_freeze_count() >= len(junk)
    finally:
        handoff.motion_ended()
    assert gc.get_freeze_count() == 0
    del junk


def test_a_real_time_thread_never_waits_in_a_checkpoint(counted):
    """The live MuJoCo simulator's step runs the same physics loop as a rollout, checkpoints included: in a
    real-time thread the checkpoint returns at once, for itself (it waited up to ACTIVE_S per step before) and
    for another real-time thread that is due (real-time threads do not queue behind each other)."""
    handoff.sleep(0.0)                  # this thread: a real-time thread, due now
    handoff._set(999, time.monotonic() - 0.001)          # and another one, due too
    try:
        for _ in range(100):
            handoff.checkpoint()
        assert counted.sleeps == 0
    finally:
        handoff.release()


def test_a_module_imported_during_a_motion_is_frozen_out_of_the_collector_after_the_request():
    """What requests import on first use made ~85,000 objects; imported during a motion they were new to the
    collector and its next full collection walked them with the GIL held (42 ms beside a streaming execution).
    After the request that imported one, what it made is frozen; without an import, nothing is."""
    import gc
    import sys
    handoff.motion_started()
    try:
        handoff.settle()
        before = gc.get_freeze_count()
        junk = [[i] for i in range(1000)]                 # made during the motion, no import: left alone
        handoff.settle()
        assert gc.get_freeze_count() == before
        sys.modules.pop("json.tool", None)
        exec("import json.tool")                          # a module this process had not imported (an import
        #                                                   statement: what the lazy imports are)
        handoff.settle()
        assert gc.get_freeze_count() > before
        del junk
    finally:
        handoff.motion_ended()


def test_a_gate_batch_among_many_obstacles_goes_to_pinocchio_in_pieces_that_hand_off(daemon, monkeypatch):
    """pinocchio holds the GIL for a whole computeCollisionsInParallel batch: 3,000 configurations among 200
    boxes held it 64 ms, and a 1 ms real-time sleeper beside it woke p99 67 ms late (1.5 ms in pieces of about
    BATCH_S). The pieces find the same collisions as one call, and a checkpoint comes between them: removing
    it fails this test."""
    import pinocchio as pin

    from daemon.safety import batches
    calls = []
    monkeypatch.setattr(batches, "checkpoint", lambda: calls.append(1))
    gate = daemon.robots.gate("panda")
    boxes = [{"name": f"b{i}", "shape": "box", "size": [0.02, 0.02, 0.02],
              "pose": {"position": [0.3 + 0.01 * (i % 10), -0.5 + 0.05 * (i // 10), 0.3],
                       "orientation": [0, 0, 0, 1]}} for i in range(199)]
    boxes.append({"name": "at_the_hand", "shape": "box", "size": [0.1, 0.1, 0.1],
                  "pose": {"position": [0.31, 0.0, 0.59], "orientation": [0, 0, 0, 1]}})
    setup = gate.setup(boxes)
    gate._set_active(setup, np.ones(len(setup.pair_group), dtype=bool))
    robot = gate.robot
    t = np.linspace(0, 6, 2000)
    Q = np.tile(pin.neutral(robot.model)[:, None], (1, len(t)))
    Q[:7] = (np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])
             + np.outer(np.sin(t), [1.2, 0.6, 0, 0.5, 0, 0, 0])).T
    pieces = gate._collide(setup, Q)
    assert len(calls) >= 2                              # between the pieces
    whole = np.flatnonzero(pin.computeCollisionsInParallel(2, setup.pool, Q, True, False))   # the pool as set
    assert 0 < whole.size < Q.shape[1]                  # some configurations hit a box, some do not
    np.testing.assert_array_equal(pieces, whole)


def test_a_long_nested_list_is_converted_in_pieces_with_checkpoints_between(monkeypatch):
    """numpy holds the GIL for a whole conversion: the value check of a 58 MB check of 800,000 × 7 numbers as
    nested lists kept a real-time thread waiting 190 ms in one np.array call. In pieces of ROWS_AT_ONCE rows
    with a checkpoint between them, the same array comes out (the kept one as_array takes); a ragged row in a
    later piece is still found."""
    from daemon import codec
    calls = []
    monkeypatch.setattr(codec, "checkpoint", lambda: calls.append(1))
    rows = np.random.default_rng(2).normal(size=(5 * codec.ROWS_AT_ONCE + 7, 7))
    msg = {"positions": rows.tolist()}
    codec.check_values(msg)
    assert len(calls) >= 5                     # one after each piece (and the walk's own)
    np.testing.assert_array_equal(codec.as_array(msg["positions"], "positions", ndim=2), rows)
    codec.forget()
    msg["positions"][-1] = [1.0, 2.0]          # ragged in the last piece: refused by as_array, by name
    codec.check_values(msg)
    with pytest.raises(Exception, match="positions: expected a rectangular array of numbers"):
        codec.as_array(msg["positions"], "positions", ndim=2)


def test_a_big_request_runs_with_the_collector_paused_until_the_last_one_ends():
    """Decoding 58 MB of nested lists makes millions of lists, and each full collection they set off walked all
    of them with the GIL held (30 … 116 ms each, a real-time thread waiting through each): requests from
    BIG_PAYLOAD bytes run with the collector paused, across threads, and it comes back as it was."""
    import gc
    assert gc.isenabled()
    with handoff.collector_paused(False):
        assert gc.isenabled()
    with handoff.collector_paused():
        assert not gc.isenabled()
        with handoff.collector_paused():        # a second big request in another thread
            assert not gc.isenabled()
        assert not gc.isenabled()               # the first still runs
    assert gc.isenabled()
    gc.disable()                                # an embedding program that runs without the collector
    try:
        with handoff.collector_paused():
            pass
        assert not gc.isenabled()               # left as it was
    finally:
        gc.enable()


def test_a_json_requests_numbers_go_through_a_python_call_where_a_real_time_thread_gets_the_gil(monkeypatch):
    """json's scanner holds the GIL for the whole text: 61 MB of JSON rows kept a real-time sleeper waiting
    663 ms. Each float now goes through a Python function (the switch interval then hands the GIL over)."""
    from daemon import codec
    seen = []
    monkeypatch.setattr(codec, "_json_float", lambda s: seen.append(s) or float(s))
    out = codec.unpack(codec.json_to_msgpack(b'{"t": [0.0, 0.5, 1.0], "positions": [[0.1, 2], [0.3, 4]]}'), 1 << 20)
    assert out == {"t": [0.0, 0.5, 1.0], "positions": [[0.1, 2], [0.3, 4]]}
    assert seen == ["0.0", "0.5", "1.0", "0.1", "0.3"]


def test_a_big_json_request_is_scanned_decoded_and_packed_in_pieces_to_the_same_bytes(monkeypatch):
    """The JSON door's C calls held the GIL for the whole text: 61 MB counted 41 ms, decoded 44 ms, packed
    89 ms. In pieces with checkpoints between them, the msgpack is byte for byte what one packb made."""
    import json

    import msgpack

    from daemon import codec
    calls = []
    monkeypatch.setattr(codec, "checkpoint", lambda: calls.append(1))
    obj = {"robot": "panda", "trajectory": {"t": [0.01 * i for i in range(3 * codec.ROWS_AT_ONCE)],
                                            "positions": [[0.5, -1.25, 2, "é☃"]] * (3 * codec.ROWS_AT_ONCE)},
           "obstacles": [{"name": "b", "size": [0.1]}] * 40, "note": "ü" * (2 * codec.TEXT_AT_ONCE)}
    data = json.dumps(obj, ensure_ascii=False).encode()
    assert codec.json_to_msgpack(data) == msgpack.packb(json.loads(data), use_bin_type=True)
    assert len(calls) >= 2 * len(data) // codec.TEXT_AT_ONCE + 4


def test_background_work_waits_for_the_request_in_flight_and_at_most_its_timeout():
    """The viewer's frames and the plans' writes run between requests (handoff.wait_quiet): while one is being
    answered they wait for its end, and never longer than their timeout (under continuous load they run anyway)."""
    import threading
    import time
    from daemon import handoff
    t0 = time.perf_counter()
    handoff.wait_quiet(5.0)                                   # nothing in flight: at once
    assert time.perf_counter() - t0 < 0.05
    ended = []

    def request():
        with handoff.serving():
            time.sleep(0.2)
            ended.append(time.perf_counter())
    r = threading.Thread(target=request)
    r.start()
    time.sleep(0.05)
    handoff.wait_quiet(5.0)
    assert ended and time.perf_counter() - ended[0] < 0.05    # it ran when the request ended, not before
    r.join()
    with handoff.serving():                                   # a request that does not end soon
        t0 = time.perf_counter()
        handoff.wait_quiet(0.1)
        assert 0.09 < time.perf_counter() - t0 < 1.0


def test_background_work_waits_for_a_gap_after_the_last_request():
    """A client's next request follows its last reply within a millisecond or so: background work waits until
    none has ended for QUIET_GAP_S."""
    import time
    from daemon import handoff
    with handoff.serving():
        pass
    t0 = time.perf_counter()
    handoff.wait_quiet(1.0)
    assert handoff.QUIET_GAP_S * 0.9 <= time.perf_counter() - t0 < 0.5
