"""The logging process's CPU priority: idle while the daemon is busy, normal while someone waits for the
recording."""

from __future__ import annotations

import os



def priority() -> bool:
    """This process's priority: on a busy machine the daemon's services go first and logging catches up when idle.

    nice 10 always; and SCHED_IDLE (run only on a core nothing else wants) where the daemon may take it out of it
    again (root, or an RLIMIT_NICE allowing nice 10): nice 10 alone still took its share of a core — a plan's round
    trip with rerun saving was 0.9–1.4 ms longer than without on 2 cores, under SCHED_IDLE 0.2–0.6 ms. A flush
    (a test, the demo, the stop) puts every thread back to the normal policy (the daemon does, :meth:`Viewer.flush`)
    and this process returns to idle once it has acknowledged it. Returns whether SCHED_IDLE was taken."""
    try:
        os.nice(10)
    except OSError:
        return False
    try:
        import resource
        reversible = os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_NICE)[0] >= 20 - os.nice(0)
    except (ImportError, OSError):
        return False
    return reversible and idle_policy()


def idle_policy(pid: int | None = None) -> bool:
    """Every thread of process ``pid`` (this one by default) under SCHED_IDLE; whether it could be set."""
    return _policy(pid, "SCHED_IDLE")


def normal_policy(pid: int | None = None) -> bool:
    """Every thread of process ``pid`` (this one by default: rerun's encoder and writer too) under SCHED_OTHER,
    its nice value kept."""
    return _policy(pid, "SCHED_OTHER")


def _policy(pid, name: str) -> bool:
    policy = getattr(os, name, None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        return False
    where = f"/proc/{pid if pid is not None else 'self'}/task"
    try:
        tids = [int(t) for t in os.listdir(where)]
    except OSError:
        return False
    ok = True
    for tid in tids:
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(0))
        except OSError:
            ok = False
    return ok

