"""Collision batches that give way: a batch of configurations tested on a pinocchio pool in pieces of about
BATCH_S, with a checkpoint (daemon/handoff.py) between them.

Why. pinocchio holds the GIL for a whole ``computeCollisionsInParallel`` call. Among 200 boxes a configuration
takes ~25 µs, and 3,000 at once held the GIL 64 ms: a 1 ms real-time sleeper beside it woke p99 67 ms late,
1.5 ms with the pieces (``python -m benches --only handoff``; tests/test_handoff.py).
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin

from ..handoff import checkpoint
from .constants import BATCH_S, FIRST_BATCH, MIN_BATCH, PARALLEL_MIN, PARALLEL_S


def in_collision(pool, Q: np.ndarray, applied: list, threads: int) -> np.ndarray:
    """Indices of the columns of Q (nq, M) in collision on ``pool`` as its margins and activations are set.

    ``applied`` is the gate's record of the pool (margins key, activations key, thread datas, rates); its
    ``rates`` map the seconds a configuration took last under those margins and activations (a tube's wide
    margins cost 100 µs and more a configuration, the gate's a few). Not known yet, the first piece is
    FIRST_BATCH."""
    n = Q.shape[1]
    rates, key = applied[3], hash((applied[0], applied[1]))     # (a hash: the keys are the margins' bytes)
    per = rates.get(key, 0.0)
    step = max(MIN_BATCH, int(BATCH_S / per)) if per > 0 else FIRST_BATCH
    hits = []
    for a in range(0, n, step):
        part = Q[:, a:a + step] if step < n else Q
        m = part.shape[1]
        # a short, cheap batch on one thread: a parallel region costs more than it saves below ~0.2 ms
        used = threads if m >= PARALLEL_MIN or m * per >= PARALLEL_S else 1
        t0 = time.perf_counter()
        res = pin.computeCollisionsInParallel(used, pool, part, True, False)
        if m >= MIN_BATCH:
            if len(rates) >= 64 and key not in rates:
                rates.clear()
            rates[key] = (time.perf_counter() - t0) / m
        hits.append(np.flatnonzero(res) + a)      # indices (a new array) while `res` is alive
        if a + step < n:
            checkpoint()
    return hits[0] if len(hits) == 1 else np.concatenate(hits)
