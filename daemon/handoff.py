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
:func:`checkpoint` in its hot loops (an IK descent step, a DMP integration step, a gate chunk, a refine
episode, a decoded container). Once a real-time thread's wake-up time has passed, the checkpoint sleeps
:data:`HANDOFF_S`. That releases the GIL for real, so the woken thread takes it. Between deadlines a
checkpoint costs one clock reading.
"""

from __future__ import annotations

import math
import threading
import time

HANDOFF_S = 0.0002      # [s] a checkpoint's sleep while a real-time thread is due: the GIL goes to it
ACTIVE_S = 0.005        # [s] after its wake-up time a thread that has not run yet is served at most this long
RAN_S = 0.001           # [s] and once it ran, this long (its own work releases the GIL too: a zenoh put)
_wakes: dict[int, list] = {}      # thread ident -> [the monotonic time it wakes, when it ran since (or None)]
_due = [math.inf]                 # the earliest wake-up time (a list: read without a lock, replaced whole)
_lock = threading.Lock()


def _set(ident: int, at: float | None, ran: float | None = None) -> None:
    with _lock:
        if at is None:
            _wakes.pop(ident, None)
        else:
            _wakes[ident] = [at, ran]
        _due[0] = min((w[0] for w in _wakes.values()), default=math.inf)


def _ran() -> None:
    w = _wakes.get(threading.get_ident())
    if w is not None:
        w[1] = time.monotonic()


def checkpoint() -> None:
    """In request work's hot loops: give the GIL to a real-time thread whose wake-up time has passed — until
    it has run (several request threads each taking it back after one short sleep starved it as before),
    at most ACTIVE_S; to one that ran less than RAN_S ago, for one short sleep."""
    now = time.monotonic()
    if now < _due[0]:
        return
    until = now + ACTIVE_S
    while True:
        with _lock:
            for ident, (at, ran) in list(_wakes.items()):
                if now > at + ACTIVE_S or (ran is not None and now > ran + RAN_S):
                    del _wakes[ident]            # served (or gone): its next sleep registers it again
            _due[0] = min((w[0] for w in _wakes.values()), default=math.inf)
            due = [ran is not None for at, ran in _wakes.values() if at <= now]
        if not due:
            return
        time.sleep(HANDOFF_S)
        now = time.monotonic()
        if all(due) or now >= until:
            return


def sleep(seconds: float) -> None:
    """``time.sleep`` for a real-time thread: request work hands it the GIL when it wakes."""
    _set(threading.get_ident(), time.monotonic() + max(seconds, 0.0))
    if seconds > 0:
        time.sleep(seconds)
    _ran()


def wait(event: threading.Event, timeout: float) -> bool:
    """``event.wait(timeout)`` for a real-time thread: request work hands it the GIL when the timeout ends
    (or at once, when the event is set)."""
    _set(threading.get_ident(), time.monotonic() + max(timeout, 0.0))
    try:
        return event.wait(max(timeout, 0.0))
    finally:
        _ran()


def release() -> None:
    """A real-time thread that ends (or stops being one) is no longer waited for."""
    _set(threading.get_ident(), None)


def pending() -> int:
    """How many real-time threads are registered now (for tests)."""
    return len(_wakes)
