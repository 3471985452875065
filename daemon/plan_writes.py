"""Plans written to the store right after their reply, by a thread of their own.

A 601-point plan's row is its trajectory: ~100 KB. Writing it (the insert, the retention cut, the commit) took
0.45–0.9 ms, a fifth of a plan's round trip, while the reply waited. Now :meth:`PlanWrites.add` names the plan
and queues its packed row, and the writer thread commits what is queued (several plans in one transaction when
they come faster than it writes). SQLite releases the GIL while it writes, so the write runs beside the reply.

Every read of the plans (get, list, keep, the named quota, delete, close) first commits what is queued
(:meth:`flush`), in the reader's thread if the writer has not yet: an execute sent right after its plan finds
it. What a hard crash can lose is a plan whose reply went out in the last millisecond or so — plan it again (a
stop, SIGTERM included, writes everything first).
"""

from __future__ import annotations

import logging
import math
import sqlite3
import threading
import time
from collections import OrderedDict

from . import handoff

log = logging.getLogger("motiond.store")

MAX_QUEUED = 64          # plans queued at most: beyond, add() writes what is queued before it returns


class PlanWrites:
    """The plans of a :class:`daemon.store.Store` on their way to its database (``db``, guarded by ``lock``)."""

    def __init__(self, db: sqlite3.Connection, lock):
        self._db, self._lock = db, lock
        self._queued: OrderedDict[str, tuple] = OrderedDict()
        self._wake = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None

    def add(self, rid: str, row: tuple, keep: int, max_age: float) -> None:
        """Queue the row (id, created, model, data, kept, name, ok) of plan ``rid`` and what retention keeps."""
        with self._wake:
            self._queued[rid] = (row, keep, max_age)
            full = len(self._queued) >= MAX_QUEUED
            if self._thread is None and not self._closed:
                self._thread = threading.Thread(target=self._run, name="motiond-store-writer", daemon=True)
                self._thread.start()
            self._wake.notify()
        if full or self._closed:
            self.flush()

    def queued(self, rid: str) -> bool:
        with self._wake:
            return rid in self._queued

    def flush(self) -> None:
        """Commit every queued plan now, in one transaction, and apply the retention of the newest."""
        with self._lock:
            with self._wake:
                items = list(self._queued.items())
            if not items:
                return
            db = self._db
            db.execute("BEGIN")
            try:
                for rid, (row, _, _) in items:
                    try:
                        db.execute("INSERT INTO plans (id, created, model, data, kept, name, ok) "
                                   "VALUES (?,?,?,?,?,?,?)", row)
                    except sqlite3.IntegrityError:      # 40 random bits met a stored id: ~1e-9 a plan
                        log.error("plan %s not stored: its id is taken (plan again)", rid)
                _, keep, max_age = items[-1][1]
                # the newest ``keep`` unkept plans stay: the cut is the creation time of the keep-th newest, found
                # on the retention index (a NOT IN over the newest ids built a 1,000-row table at every plan)
                cut = db.execute("SELECT created FROM plans WHERE kept = 0 ORDER BY created DESC LIMIT 1 OFFSET ?",
                                 (max(int(keep), 0) - 1,)).fetchall() if keep > 0 else [(math.inf,)]
                oldest = max(time.time() - max_age, cut[0][0] if cut else -math.inf)
                db.execute("DELETE FROM plans WHERE kept = 0 AND created < ?", (oldest,))
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
            with self._wake:
                for rid, _ in items:
                    self._queued.pop(rid, None)

    def close(self) -> None:
        """Write what is queued and end the writer."""
        with self._wake:
            self._closed = True
            self._wake.notify()
            thread = self._thread
        if thread is not None:
            thread.join(10)
        self.flush()

    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._queued and not self._closed:
                    self._wake.wait()
                if self._closed and not self._queued:
                    return
            handoff.wait_quiet()           # between requests (a read of the plans writes them at once itself)
            try:
                self.flush()
            except sqlite3.Error:
                log.exception("plans could not be written (the next read of the plans tries again)")
                time.sleep(0.1)
