"""The store: the only module that imports sqlite3.

One SQLite file (``motiond.db``) in WAL mode in the data directory holds demos,
models, plans and the samples of recordings in progress. Records are msgpack
blobs (never pickle) with a few indexed columns for listing. Ids are short unique
strings with a kind prefix: ``d-3fk2m9qa`` (demo), ``m-…`` (model), ``p-…`` (plan).
"""

from __future__ import annotations

import json
import secrets
import sqlite3
import threading
import time
from collections import OrderedDict
from pathlib import Path

import msgpack

from .codec import decode_arrays, pack
from .errors import NotFound
from .plan_writes import PlanWrites

_ALPHABET = "0123456789abcdefghjkmnpqrstvwxyz"  # Crockford base32, lower case
SCHEMA = """
CREATE TABLE IF NOT EXISTS demos (
    id TEXT PRIMARY KEY, created REAL NOT NULL, robot TEXT, label TEXT, space TEXT NOT NULL,
    summary BLOB NOT NULL, data BLOB NOT NULL);
CREATE INDEX IF NOT EXISTS demos_robot ON demos(robot);
CREATE INDEX IF NOT EXISTS demos_label ON demos(label);
CREATE TABLE IF NOT EXISTS models (
    id TEXT PRIMARY KEY, created REAL NOT NULL, learner TEXT NOT NULL, robot TEXT,
    summary BLOB NOT NULL, data BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS plans (
    id TEXT PRIMARY KEY, created REAL NOT NULL, model TEXT, data BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS settings (key TEXT PRIMARY KEY, value BLOB);
CREATE TABLE IF NOT EXISTS recordings (
    session TEXT PRIMARY KEY, created REAL NOT NULL, meta BLOB NOT NULL, state TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS samples (
    session TEXT NOT NULL, seq INTEGER NOT NULL, data BLOB NOT NULL, PRIMARY KEY (session, seq));
CREATE TABLE IF NOT EXISTS cache (key TEXT PRIMARY KEY, value BLOB);
"""

TABLES = {"d": "demos", "m": "models", "p": "plans"}
SUMMARIES = 64            # model summaries kept in memory (get_model_summary)
SCHEMA_VERSION = 3
#: version -> SQL that takes a store from version - 1 to it (version 1: the tables above)
MIGRATIONS: dict[int, str] = {
    # plans are kept by a retention policy: named and executed plans are kept for good
    2: """ALTER TABLE plans ADD COLUMN kept INTEGER NOT NULL DEFAULT 0;
          ALTER TABLE plans ADD COLUMN name TEXT;
          ALTER TABLE plans ADD COLUMN ok INTEGER;
          CREATE INDEX IF NOT EXISTS plans_created ON plans(created);""",
    # the scene one row per obstacle: a scene/add writes what it adds, not the whole scene again
    3: """CREATE TABLE IF NOT EXISTS scene (name TEXT PRIMARY KEY, pos INTEGER NOT NULL, data BLOB NOT NULL);""",
}
#: indexes made when missing, after the migrations (not versioned: a store with them still opens in an older
#: motiond, which keeps them up to date without knowing). A plan's row holds its ~100 KB trajectory before its
#: ``kept`` and ``name`` columns, so a query reading those from the table walks every row's overflow pages:
#: the retention cut (the keep-th newest unkept plan) cost 1.7 ms at 1,000 stored plans, on every plan.
INDEXES = """
CREATE INDEX IF NOT EXISTS plans_retention ON plans(kept, created);
CREATE INDEX IF NOT EXISTS plans_named ON plans(name) WHERE name IS NOT NULL;
"""


class StoreDamaged(Exception):
    """The database file cannot be trusted; the daemon refuses to start over it (never on the wire)."""


#: a random byte -> a character of _ALPHABET by its low 5 bits (256 is a multiple of 32: each is equally likely)
_BYTE_TO_CHAR = bytes(_ALPHABET.encode()[b & 31] for b in range(256))


def _random_chars(n: int) -> str:
    """n characters of _ALPHABET, 5 bits of the OS's randomness each: one ``token_bytes`` call (a ``secrets.choice``
    per character read the OS's randomness 8 times; 41 of a plan's 670 µs in the store)."""
    return secrets.token_bytes(n).translate(_BYTE_TO_CHAR).decode("ascii")


def new_id(prefix: str) -> str:
    return prefix + "-" + _random_chars(8)


def new_secret(prefix: str) -> str:
    """A session id that is its owner's capability: 24 more characters (~124 bits) after what :func:`public`
    shows. Only the client that opened the session is told it; events and messages name ``public(id)``."""
    return new_id(prefix) + _random_chars(24)


def public(session_id: str) -> str:
    """The part of a session id that events may carry (its first 10 characters: ``r-3fk2m9qa``)."""
    return session_id[:10]


_pack = pack


def _unpack(b: bytes):
    return decode_arrays(msgpack.unpackb(b, raw=False))


class Summaries:
    """The model summaries :meth:`Store.get_model_summary` keeps (the last SUMMARIES asked for), under a lock of
    their own: a plan's model lookup does not wait for the database's lock, which the plan writer holds while it
    writes (up to 0.3 ms a plan with plans back to back). A change forgets its model's summary; a summary read
    from the database before a change it did not see is not kept (the generation moved on)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._kept: OrderedDict[str, dict] = OrderedDict()
        self._generation = 0

    def get(self, model_id: str) -> tuple[dict | None, int]:
        """A copy of the kept summary (or None) and the generation to :meth:`keep` a read under."""
        with self._lock:
            summary = self._kept.get(model_id)
            if summary is not None:
                self._kept.move_to_end(model_id)
                summary = dict(summary)
            return summary, self._generation

    def keep(self, model_id: str, summary: dict, generation: int) -> None:
        with self._lock:
            if generation == self._generation:
                self._kept[model_id] = summary
                while len(self._kept) > SUMMARIES:
                    self._kept.popitem(last=False)

    def forget(self, model_id: str) -> None:
        with self._lock:
            self._kept.pop(model_id, None)
            self._generation += 1


class Store:
    def __init__(self, data_dir: Path):
        data_dir = Path(data_dir)
        data_dir.mkdir(parents=True, exist_ok=True)
        self.path = data_dir / "motiond.db"
        fresh = not self.path.exists()
        if not fresh and self.path.stat().st_size == 0:
            raise StoreDamaged(f"{self.path} is empty (0 bytes) but exists: it was truncated. motiond will not start "
                               "empty over it; restore a backup, or move it away to start with an empty store")
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=10)
            self._lock = threading.RLock()
            self._summaries = Summaries()                                  # get_model_summary's
            self._plans = PlanWrites(self._db, self._lock)
            with self._lock:
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=NORMAL")
                if not fresh:
                    self._check()
                self._db.executescript(SCHEMA)
                self._migrate(fresh)
                self._check_counts()
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")    # the tables are in the main file
        except sqlite3.DatabaseError as e:
            raise StoreDamaged(f"{self.path} is damaged ({e}); restore a backup, or move it away (with its -wal "
                               "and -shm files) to start with an empty store") from None

    def _check(self) -> None:
        """SQLite's quick check, and the tables a motiond store has: a file that fails either is refused."""
        rows = self._db.execute("PRAGMA quick_check").fetchall()
        if [r[0] for r in rows] != ["ok"]:
            raise StoreDamaged(f"{self.path} is damaged (quick_check: {'; '.join(str(r[0]) for r in rows[:3])}); "
                               "restore a backup, or move it away (with its -wal and -shm files) to start empty")
        have = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not {"demos", "models", "settings"} <= have:
            raise StoreDamaged(f"{self.path} is not a motiond store (tables: {sorted(have) or 'none'}); motiond will "
                               "not start empty over it: move it away, or point --data-dir elsewhere")

    # ---- a witness of what the store holds, outside the database ----
    @property
    def _counts_path(self) -> Path:
        return self.path.with_name("motiond.db.counts")

    def _counts(self) -> dict:
        return {t: self._db.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in ("demos", "models")}

    def _check_counts(self) -> None:
        """A truncated WAL (or a replaced database) loses committed rows silently; the counts written beside
        the database after every change say how many there were."""
        p = self._counts_path
        if p.exists():
            try:
                want = json.loads(p.read_text())
            except ValueError:
                want = {}
            have = self._counts()
            missing = {t: int(want[t]) - have[t] for t in have if isinstance(want.get(t), int) and want[t] > have[t]}
            if missing:
                raise StoreDamaged(f"{self.path} holds fewer records than it did ({', '.join(f'{n} {t}' for t, n in missing.items())} "
                                   "missing: was its -wal file truncated or deleted?); restore a backup, or delete "
                                   f"{p.name} to start with what is left")
        self._write_counts()

    def _write_counts(self) -> None:
        tmp = self._counts_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self._counts()))
        tmp.replace(self._counts_path)

    def _migrate(self, fresh: bool) -> None:
        version = self._db.execute("PRAGMA user_version").fetchone()[0]
        if fresh or version == 0:
            version = max(version, 1)     # version 1: the original tables (stores from before versions are 1)
        if version > SCHEMA_VERSION:
            raise StoreDamaged(f"{self.path} has schema version {version}, newer than this motiond's "
                               f"{SCHEMA_VERSION}: upgrade motiond")
        for v in range(version + 1, SCHEMA_VERSION + 1):
            self._db.executescript(MIGRATIONS[v])
        self._db.executescript(INDEXES)
        self._db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        self.version = SCHEMA_VERSION

    def close(self) -> None:
        self._plans.close()
        with self._lock:
            try:
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")   # a clean stop leaves nothing in the WAL
            except sqlite3.DatabaseError:
                pass
            self._db.close()

    def _exec(self, sql: str, args=()):
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    def _insert_new(self, prefix: str, sql: str, args: tuple) -> str:
        for _ in range(8):
            rid = new_id(prefix)
            try:
                self._exec(sql, (rid, time.time(), *args))
                return rid
            except sqlite3.IntegrityError:
                continue
        raise RuntimeError("could not allocate a unique id")

    # ---- demos ----
    def add_demo(self, summary: dict, data: dict) -> str:
        rid = self._insert_new("d", "INSERT INTO demos VALUES (?,?,?,?,?,?,?)",
                               (summary.get("robot"), summary.get("label"), summary["space"],
                                _pack(summary), _pack(data)))
        with self._lock:
            self._write_counts()
        return rid

    def list_demos(self, robot: str | None = None, label: str | None = None) -> list[dict]:
        sql, args = "SELECT id, created, summary FROM demos WHERE 1=1", []
        if robot is not None:
            sql += " AND robot = ?"
            args.append(robot)
        if label is not None:
            sql += " AND label = ?"
            args.append(label)
        rows = self._exec(sql + " ORDER BY created, id", args)
        return [{"id": r[0], "created": r[1], **_unpack(r[2])} for r in rows]

    def demo_summary(self, demo_id: str) -> dict:
        rows = self._exec("SELECT id, created, summary FROM demos WHERE id = ?", (demo_id,))
        if not rows:
            raise NotFound(f"demo {demo_id!r} does not exist")
        return {"id": rows[0][0], "created": rows[0][1], **_unpack(rows[0][2])}

    def get_demo(self, demo_id: str) -> dict:
        rows = self._exec("SELECT data FROM demos WHERE id = ?", (demo_id,))
        if not rows:
            raise NotFound(f"demo {demo_id!r} does not exist")
        return _unpack(rows[0][0])

    # ---- models ----
    def add_model(self, learner: str, robot: str | None, summary: dict, data: dict) -> str:
        rid = self._insert_new("m", "INSERT INTO models VALUES (?,?,?,?,?,?)",
                               (learner, robot, _pack(summary), _pack(data)))
        with self._lock:
            self._write_counts()
        return rid

    def update_model(self, model_id: str, summary: dict, data: dict) -> None:
        """Replace a model's summary and data in one transaction (recursive updates)."""
        self.get_model(model_id)
        with self._lock:
            self._exec("UPDATE models SET summary = ?, data = ? WHERE id = ?", (_pack(summary), _pack(data), model_id))
            self._summaries.forget(model_id)

    def list_models(self) -> list[dict]:
        rows = self._exec("SELECT id, created, summary FROM models ORDER BY created, id")
        return [{"id": r[0], "created": r[1], **_unpack(r[2])} for r in rows]

    def get_model_summary(self, model_id: str) -> dict:
        """A model's summary without its data (a motion library's data is megabytes); a copy of the top level.
        Kept for the last SUMMARIES models asked for: every plan looks its model up, and the read and decoding
        of the fit report took 0.12 ms of it. This store is the only writer (the data directory's lock), and
        update_model and delete forget what they change (:class:`Summaries`)."""
        summary, generation = self._summaries.get(model_id)
        if summary is not None:
            return summary
        rows = self._exec("SELECT created, summary FROM models WHERE id = ?", (model_id,))
        if not rows:
            raise NotFound(f"model {model_id!r} does not exist")
        summary = {"id": model_id, "created": rows[0][0], **_unpack(rows[0][1])}
        self._summaries.keep(model_id, summary, generation)
        return dict(summary)

    def get_model(self, model_id: str) -> tuple[dict, dict]:
        rows = self._exec("SELECT created, summary, data FROM models WHERE id = ?", (model_id,))
        if not rows:
            raise NotFound(f"model {model_id!r} does not exist")
        return {"id": model_id, "created": rows[0][0], **_unpack(rows[0][1])}, _unpack(rows[0][2])

    # ---- plans ----
    def add_plan(self, model: str | None, data_fn, name: str | None = None, ok: bool | None = None,
                 keep: int = 1000, max_age: float = 7 * 86400.0) -> str:
        """Store a plan; ``data_fn(id)`` builds the record once the id is known. Unnamed, unexecuted plans
        beyond the newest ``keep`` or older than ``max_age`` seconds are deleted (config ``[plans]``). The row is
        written right after, by the writer thread (:mod:`daemon.plan_writes`); every read of the plans waits for
        it."""
        rid = new_id("p")
        while self._plans.queued(rid):
            rid = new_id("p")
        row = (rid, time.time(), model, _pack(data_fn(rid)), int(name is not None), name, None if ok is None else int(ok))
        self._plans.add(rid, row, keep, max_age)
        return rid

    def named_plans(self) -> tuple[int, int]:
        """(count, stored bytes) of the named plans (what the ``[plans] named_max*`` quota counts)."""
        self._plans.flush()
        rows = self._exec("SELECT COUNT(*), COALESCE(SUM(LENGTH(data)), 0) FROM plans WHERE name IS NOT NULL")
        return int(rows[0][0]), int(rows[0][1])

    def keep_plan(self, plan_id: str) -> None:
        """An executed plan is kept whatever the retention policy says."""
        self._plans.flush()
        self._exec("UPDATE plans SET kept = 1 WHERE id = ?", (plan_id,))

    def list_plans(self, model: str | None = None, limit: int = 100) -> list[dict]:
        self._plans.flush()
        sql, args = "SELECT id, created, model, name, kept, ok FROM plans", []
        if model is not None:
            sql += " WHERE model = ?"
            args.append(model)
        rows = self._exec(sql + " ORDER BY created DESC, id LIMIT ?", (*args, limit))
        return [{"id": r[0], "created": r[1], "model": r[2], "name": r[3], "kept": bool(r[4]),
                 "ok": None if r[5] is None else bool(r[5])} for r in rows]

    def get_plan(self, plan_id: str) -> dict:
        self._plans.flush()
        rows = self._exec("SELECT data FROM plans WHERE id = ?", (plan_id,))
        if not rows:
            raise NotFound(f"plan {plan_id!r} does not exist")
        return _unpack(rows[0][0])

    # ---- common ----
    def delete(self, rid: str) -> None:
        table = TABLES.get(rid.split("-", 1)[0]) if isinstance(rid, str) and "-" in rid else None
        if table is None:
            raise NotFound(f"{rid!r} is not a demo, model or plan id")
        if table == "plans":
            self._plans.flush()
        with self._lock:
            gone = self._db.execute(f"DELETE FROM {table} WHERE id = ?", (rid,)).rowcount
            self._summaries.forget(rid)
            if gone == 0:
                raise NotFound(f"{table[:-1]} {rid!r} does not exist")
            if table != "plans":
                self._write_counts()

    def get_setting(self, key: str, default=None):
        rows = self._exec("SELECT value FROM settings WHERE key = ?", (key,))
        return _unpack(rows[0][0]) if rows else default

    def set_setting(self, key: str, value) -> None:
        self._exec("INSERT OR REPLACE INTO settings VALUES (?, ?)", (key, _pack(value)))

    def cache_get(self, key: str):
        rows = self._exec("SELECT value FROM cache WHERE key = ?", (key,))
        return _unpack(rows[0][0]) if rows else None

    def cache_put(self, key: str, value) -> None:
        self._exec("INSERT OR REPLACE INTO cache VALUES (?, ?)", (key, _pack(value)))

    def cache_items(self) -> list[tuple[str, object]]:
        """Every (key, value) of the cache, by key."""
        return [(k, _unpack(v)) for k, v in self._exec("SELECT key, value FROM cache ORDER BY key")]

    # ---- the scene (one row per obstacle, its version in settings) ----
    def scene_load(self) -> tuple[int, list[dict]]:
        """(version, obstacles in order). A store from before schema 3 kept the scene in one setting: it is
        moved into rows here, once."""
        old = self.get_setting("scene")
        if old is not None:
            self.scene_write(int(old["version"]), list(enumerate(old["obstacles"])), [], clear=True)
            self._exec("DELETE FROM settings WHERE key = 'scene'")
        version = self.get_setting("scene_version", 0)
        rows = self._exec("SELECT data FROM scene ORDER BY pos")
        return int(version), [_unpack(r[0]) for r in rows]

    def scene_write(self, version: int, upsert: list[tuple[int, dict]], delete: list[str],
                    clear: bool = False) -> None:
        """One transaction: ``clear`` the scene, delete ``delete`` (names), write ``upsert`` (position,
        obstacle) and the version."""
        with self._lock:
            self._db.execute("BEGIN")
            try:
                if clear:
                    self._db.execute("DELETE FROM scene")
                self._db.executemany("DELETE FROM scene WHERE name = ?", [(n,) for n in delete])
                self._db.executemany("INSERT OR REPLACE INTO scene VALUES (?,?,?)",
                                     [(o["name"], int(pos), _pack(o)) for pos, o in upsert])
                self._db.execute("INSERT OR REPLACE INTO settings VALUES (?, ?)", ("scene_version", _pack(version)))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    # ---- recordings (samples written as they arrive) ----
    def start_recording(self, session: str, meta: dict) -> None:
        self._exec("INSERT INTO recordings VALUES (?,?,?,?)", (session, time.time(), _pack(meta), "recording"))

    def append_samples(self, session: str, first_seq: int, samples: list) -> None:
        with self._lock:
            self._db.execute("BEGIN")
            self._db.executemany("INSERT INTO samples VALUES (?,?,?)",
                                 [(session, first_seq + i, _pack(s)) for i, s in enumerate(samples)])
            self._db.execute("COMMIT")

    def recording_samples(self, session: str) -> list:
        rows = self._exec("SELECT data FROM samples WHERE session = ? ORDER BY seq", (session,))
        return [_unpack(r[0]) for r in rows]

    def open_recordings(self) -> list[tuple[str, dict]]:
        rows = self._exec("SELECT session, meta FROM recordings WHERE state = 'recording'")
        return [(r[0], _unpack(r[1])) for r in rows]

    def mark_recording(self, session: str, state: str) -> None:
        self._exec("UPDATE recordings SET state = ? WHERE session = ?", (state, session))

    def end_recording(self, session: str) -> None:
        with self._lock:
            self._db.execute("DELETE FROM samples WHERE session = ?", (session,))
            self._db.execute("DELETE FROM recordings WHERE session = ?", (session,))
