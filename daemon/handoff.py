"""Handing the GIL to the real-time threads on time: the executions' streaming, watch and brakes, and the
simulators' steps.

Why. The real-time threads sleep until a deadline and then need the GIL for a fraction of a millisecond. A
request thread that computes in pure Python is forced to give it up after the switch interval. But one that
calls small C functions that release and re-take the GIL (``np.linalg.solve`` in the IK's descent, scipy,
sqlite, zenoh) is never forced. Each release counts as a switch, so the waiting thread's timeout starts over,
and the releasing thread takes the GIL back within microseconds, before the woken thread is scheduled. A
1 ms sleeper beside one IK request waited up to 310 ms for the GIL (p99 58 ms). Checkpoints brought that to
0.7 ms (p99 0.16 ms): ``python -m benches --only handoff``.

How. A real-time thread says when it wakes (:func:`sleep`, :func:`wait`). Request work calls
:func:`checkpoint` in its hot loops (an IK descent step, a coupled DMP step, a tube pass, a MuJoCo physics
step, a jsonschema node, every 1,024 decoded containers). Once a real-time thread's wake-up time has passed, the
checkpoint sleeps :data:`HANDOFF_S` at a time until that thread sleeps again (it registers its next wake-up
then), at most :data:`ACTIVE_S`. That releases the GIL for real, so the woken thread takes it and keeps it for
its work. Between deadlines a checkpoint costs one clock reading.
"""

from __future__ import annotations

import gc
import math
import sys
import threading
import time
from contextlib import contextmanager

HANDOFF_S = 0.0002      # [s] a checkpoint's sleep while a real-time thread is due: the GIL goes to it
ACTIVE_S = 0.005        # [s] after its wake-up time a real-time thread is served at most this long (its work
                        #   takes ~0.5 ms; it registers its next wake-up when it sleeps again)
_wakes: dict[int, float] = {}     # thread ident -> the monotonic time it wakes (while it works: the time it woke)
_due = [math.inf]                 # the earliest of them (a list: read without a lock, replaced whole)
_lock = threading.Lock()


def _set(ident: int, at: float | None) -> None:
    with _lock:
        if at is None:
            _wakes.pop(ident, None)
        else:
            _wakes[ident] = at
        _due[0] = min(_wakes.values(), default=math.inf)


def checkpoint() -> None:
    """In request work's hot loops: give the GIL to the real-time threads whose wake-up time has passed until
    each is asleep again (it registers its next wake-up then), at most ACTIVE_S. Giving way once was not enough:
    a request thread back from its short sleep took the GIL from the woken thread in the middle of its work."""
    now = time.monotonic()
    if now < _due[0]:
        return
    if threading.get_ident() in _wakes:
        return                          # a real-time thread's own work (a MuJoCo step) waits for no one
    until = now + ACTIVE_S
    while True:
        with _lock:
            for ident, at in list(_wakes.items()):
                if now > at + ACTIVE_S:          # gone, or stuck elsewhere: not waited for longer
                    del _wakes[ident]
            _due[0] = min(_wakes.values(), default=math.inf)
        if now < _due[0] or now >= until:
            return
        time.sleep(HANDOFF_S)
        now = time.monotonic()


def sleep(seconds: float) -> None:
    """``time.sleep`` for a real-time thread: request work hands it the GIL when it wakes, until it sleeps
    again."""
    _set(threading.get_ident(), time.monotonic() + max(seconds, 0.0))
    if seconds > 0:
        time.sleep(seconds)


def wait(event: threading.Event, timeout: float) -> bool:
    """``event.wait(timeout)`` for a real-time thread: request work hands it the GIL when the timeout ends (or
    once it would have, when the event is set earlier), until it sleeps again."""
    _set(threading.get_ident(), time.monotonic() + max(timeout, 0.0))
    return event.wait(max(timeout, 0.0))


def release() -> None:
    """A real-time thread that ends (or stops being one) is no longer waited for."""
    _set(threading.get_ident(), None)


_moving = [0]                     # executions streaming now, in this process


def motion_started() -> None:
    """An execution starts streaming: what exists now is frozen out of the garbage collector until no execution
    streams (an O(1) move). A full collection walks every tracked object with the GIL held: under a viewer's
    requests, six in 8 s walked ~48,000 objects built since the start, 22–42 ms each, and a command point waited
    behind each. During motion the collector walks only what was made since it began."""
    with _lock:
        _moving[0] += 1
        first = _moving[0] == 1
    if first:
        gc.freeze()


def motion_ended() -> None:
    """The execution ended: once none streams, what was frozen for the motion is collected as usual again."""
    with _lock:
        _moving[0] = max(0, _moving[0] - 1)
        last = _moving[0] == 0
    if last:
        gc.unfreeze()


def pending() -> int:
    """How many real-time threads are registered now (for tests)."""
    return len(_wakes)


_imported = [False]               # a module was imported while an execution streams


def _audit(event: str, args) -> None:
    if event == "import" and _moving[0]:
        _imported[0] = True


def settle() -> None:
    """After a request: what a module imported meanwhile made (scipy's parts, TOPP-RA: ~85,000 objects) frozen
    out of the collector, when an execution streams. Imported during a motion they were new to the collector, and
    its next full collection walked them with the GIL held: a ``learn`` beside a streaming execution once took
    45 ms, 42 of them in that collection. Nothing is frozen unless an import happened (an audit hook sees it)."""
    if not _imported[0]:
        return
    with _lock:
        _imported[0] = False
        if _moving[0]:
            gc.freeze()


sys.addaudithook(_audit)


BIG_PAYLOAD = 1 << 20             # [bytes] requests from this size run with the cyclic collector paused
_paused = [0, True]               # requests running with it paused; whether it was enabled before the first


@contextmanager
def collector_paused(on: bool = True):
    """The cyclic garbage collector paused while a big request runs (``on``), in any thread, until the last such
    request ends. Decoding 58 MB of nested lists makes millions of lists; each full collection the allocations
    set off walked all of them with the GIL held (30, 46, 59 … 116 ms), and a real-time thread waited through
    each. Decoded messages hold no cycles: what they leave is freed by reference counting as before, and cycles
    made meanwhile elsewhere wait for the collector's return."""
    if not on:
        yield
        return
    with _lock:
        _paused[0] += 1
        if _paused[0] == 1:
            _paused[1] = gc.isenabled()
            gc.disable()
    try:
        yield
    finally:
        with _lock:
            _paused[0] -= 1
            if _paused[0] == 0 and _paused[1]:
                gc.enable()


#: requests being answered (decode to reply), when the last one ended, and the condition background work waits on
_serving = [0, 0.0]
_quiet = threading.Condition()
QUIET_WAIT_S = 0.02     # [s] background work (the viewer's frames, the plans' writes) waits at most this long for a
                        #   quiet moment: under continuous load it runs anyway
QUIET_GAP_S = 0.002     # [s] a quiet moment: no request in flight, none ended this recently (a client's next request
                        #   follows its last reply within a millisecond or so: a plan, then its check)


@contextmanager
def serving():
    """A request being answered: background work waits for a quiet moment after it (:func:`wait_quiet`)."""
    with _quiet:
        _serving[0] += 1
    try:
        yield
    finally:
        with _quiet:
            _serving[0] -= 1
            _serving[1] = time.monotonic()
            if not _serving[0]:
                _quiet.notify_all()


def wait_quiet(timeout: float = QUIET_WAIT_S) -> None:
    """Until a quiet moment (no request being answered, none for QUIET_GAP_S), at most ``timeout`` s: background
    work that can wait a few milliseconds (the viewer's frames, a plan's write) runs between a client's requests,
    not beside the next one, where it took CPU and the GIL from its reply (a check's round trip 0.07 ms longer
    with the viewer on)."""
    end = time.monotonic() + timeout
    with _quiet:
        while True:
            now = time.monotonic()
            if now >= end:
                return
            if _serving[0]:
                _quiet.wait(end - now)
                continue
            gap = _serving[1] + QUIET_GAP_S - now
            if gap <= 0:
                return
            _quiet.wait(min(gap, end - now))
