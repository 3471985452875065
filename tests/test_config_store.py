import json
import sqlite3
import threading
import time

import pytest

from daemon.config import Config
from daemon.errors import ConfigError, NotFound
from daemon.store import Store


def test_defaults_are_loopback_without_scouting():
    cfg = Config.load(None)
    z = json.loads(cfg.zenoh_json())
    assert z["mode"] == "peer" and z["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert z["scouting"]["multicast"]["enabled"] is False and z["scouting"]["gossip"]["enabled"] is False


def test_toml_and_overrides(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text('namespace = "lab/cell1/motiond"\ndata_dir = "store"\nlisten = ["tcp/127.0.0.1:7600"]\n')
    cfg = Config.load(f, listen=["tcp/127.0.0.1:7601"])
    assert cfg.namespace == "lab/cell1/motiond"
    assert cfg.data_dir == (tmp_path / "store").resolve()  # relative to the file
    assert cfg.listen == ["tcp/127.0.0.1:7601"]


@pytest.mark.parametrize("text, words", [("bogus = 1\n", "unknown config key"), ('namespace = "/x"\n', "namespace"),
                                         ("max_payload = 3\n", "max_payload"), ("listen = [1]\n", "listen"),
                                         ("= broken", "m.toml"),
                                         # a rerun key that is not a table, or a table of the wrong things, was a
                                         # TypeError traceback from the viewer's start
                                         ("rerun = 3\n", "rerun: expected a table"),
                                         ('[rerun]\nmode = "film"\n', "rerun.mode"),
                                         ('[rerun]\nkeep = "all"\n', "rerun.keep"),
                                         ("[rerun]\nprot = 9876\n", "rerun: expected a table")])
def test_bad_config_names_the_key(tmp_path, text, words):
    f = tmp_path / "m.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=words):
        Config.load(f)


def test_store_is_one_wal_file_with_short_ids(tmp_path):
    s = Store(tmp_path)
    ids = {s.add_demo({"space": "joint"}, {"x": 1}) for _ in range(50)}
    assert len(ids) == 50 and all(i.startswith("d-") and len(i) == 10 for i in ids)
    s.close()
    db = sqlite3.connect(tmp_path / "motiond.db")
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    s = Store(tmp_path)
    assert len(s.list_demos()) == 50
    with pytest.raises(NotFound):
        s.get_demo("d-nope")
    with pytest.raises(NotFound):
        s.delete("zzz")



def test_ids_and_secrets_use_every_character_of_the_alphabet_evenly():
    """Ids are 8 and session secrets 32 characters of Crockford base32, each character 5 uniform bits: over
    16,000 characters every one of the 32 appears, none far from 1/32 (a chi-square bound a mapping that
    favoured some characters, e.g. a byte modulo 30, fails)."""
    from collections import Counter

    from daemon.store import _ALPHABET, new_id, new_secret
    ids = [new_id("p") for _ in range(1000)]
    secrets_ = [new_secret("r") for _ in range(250)]
    assert all(len(i) == 10 and i[:2] == "p-" for i in ids) and all(len(x) == 34 and x[:2] == "r-" for x in secrets_)
    counts = Counter("".join(i[2:] for i in ids) + "".join(x[2:] for x in secrets_))
    assert set(counts) == set(_ALPHABET)
    n = sum(counts.values())
    chi2 = sum((c - n / 32) ** 2 / (n / 32) for c in counts.values())
    assert chi2 < 70, (chi2, counts)            # 31 degrees of freedom: p < 1e-4 that a uniform draw exceeds 70
    assert len(set(ids)) == 1000
def test_the_scene_is_stored_one_row_per_obstacle_and_an_old_scene_is_moved(tmp_path):
    """Each scene/add rewrote the whole scene (60 meshes of 10,000 vertices: 21 -> 271 ms per add); now it writes
    the rows it changes. A store of schema 2 (the scene in one setting) is moved into rows, order kept."""
    import time
    import numpy as np
    from daemon.store import Store
    from tests.conftest import start_daemon
    from daemon.client import Client
    s = Store(tmp_path / "old")
    s.set_setting("scene", {"version": 7, "obstacles": [
        {"name": n, "shape": "sphere", "size": [0.05], "pose": {"position": [3.0, i, 0.0], "orientation": [0, 0, 0, 1]}}
        for i, n in enumerate(["z", "a", "m"])]})
    s.close()
    import sqlite3
    with sqlite3.connect(tmp_path / "old" / "motiond.db") as db:      # as a schema-2 store left it
        db.execute("DROP TABLE scene")
        db.execute("PRAGMA user_version = 2")
    d, ep = start_daemon(tmp_path / "old")
    try:
        with Client([ep], timeout=20) as c:
            scene = c.call("scene/get")
            assert scene["version"] == 7 and [o["name"] for o in scene["obstacles"]] == ["z", "a", "m"]
            rng = np.random.default_rng(0)
            took = []
            for i in range(30):
                V = rng.normal(size=(10_000, 3)) * 0.05 + [3.0, 0.2 * i, 0.0]
                t0 = time.perf_counter()
                c.call("scene/add", {"obstacles": [{"name": f"mesh{i}", "shape": "mesh", "vertices": V}]})
                took.append(time.perf_counter() - t0)
            assert np.median(took[-5:]) < 3 * np.median(took[:5]), took     # no growth with the scene's size
            c.call("scene/remove", {"names": ["a"]})
            c.call("scene/add", {"obstacles": [dict(scene["obstacles"][0], size=[0.1])], "replace": True})
    finally:
        d.stop()
    d, ep = start_daemon(tmp_path / "old")               # what was written is what comes back
    try:
        with Client([ep], timeout=20) as c:
            scene = c.call("scene/get")
            names = [o["name"] for o in scene["obstacles"]]
            assert names[:2] == ["z", "m"] and names[2:] == [f"mesh{i}" for i in range(30)]
            assert scene["obstacles"][0]["size"] == [0.1] and scene["version"] == 7 + 30 + 2
    finally:
        d.stop()


def test_what_a_plan_asks_of_the_store_reads_indexes_not_the_trajectories(tmp_path):
    """A plan's row holds its trajectory (~100 KB) before its kept/name columns: a query that reads those from the
    rows walks every stored trajectory's overflow pages (the retention cut cost 1.7 ms at 1,000 stored plans, on
    every plan). Each statement storing a plan, its retention and the named-plan quota run on an index; an
    older store gets the indexes when it opens."""
    import numpy as np
    st = Store(tmp_path)
    rec = {"positions": np.zeros((601, 7))}
    for _ in range(3):
        st.add_plan("m-1", lambda pid: {**rec, "id": pid}, keep=2)
    ran = []
    st._db.set_trace_callback(ran.append)
    st.add_plan("m-1", lambda pid: {**rec, "id": pid}, keep=2)
    st.add_plan("m-1", lambda pid: {**rec, "id": pid}, name="kept-one", keep=2)
    st.named_plans()
    st._db.set_trace_callback(None)
    queries = [q for q in ran if q.lstrip().upper().startswith(("SELECT", "DELETE")) and "plans" in q]
    assert len(queries) >= 3 and {q.split()[0] for q in queries} == {"SELECT", "DELETE"}   # the cut, the retention, the quota
    for q in queries:
        args = tuple(0 for _ in range(q.count("?")))
        plan = " ".join(r[3] for r in st._db.execute("EXPLAIN QUERY PLAN " + q, args).fetchall())
        assert "SCAN plans" not in plan, (q, plan)
    assert [r[0] for r in st._db.execute("SELECT COUNT(*) FROM plans WHERE kept = 0")] == [2]
    st.close()
    db = sqlite3.connect(tmp_path / "motiond.db")           # an older store: without the indexes
    db.executescript("DROP INDEX plans_retention; DROP INDEX plans_named;")
    db.close()
    st = Store(tmp_path)
    names = {r[0] for r in st._db.execute("SELECT name FROM sqlite_master WHERE type = 'index'")}
    assert {"plans_retention", "plans_named"} <= names
    st.close()


def test_a_robot_table_that_cannot_build_is_refused_at_start_naming_the_key(tmp_path):
    """Issue 45.7: a misspelled key in a [robots.*] table started fine and failed at first use as internal; a
    URDF that is not a URDF (/etc/passwd) was internal: ValueError."""
    import pytest

    from daemon.errors import StartError
    from tests.conftest import start_daemon
    bad = tmp_path / "passwd.urdf"
    bad.write_text("root:x:0:0:root:/root:/bin/bash\n")
    html = tmp_path / "page.urdf"
    html.write_text("<html><body/></html>")
    for table, words in [({"urfd": "x.urdf"}, "robots.arm.urfd: unknown key — did you mean 'urdf'?"),
                         ({"preset": "panda", "end_efector": "x"}, "robots.arm.end_efector: unknown key — did you mean 'end_effector'?"),
                         ({"urdf": str(bad)}, "is not a URDF (not XML"),
                         ({"urdf": str(html)}, "its root element is <html>, not <robot>"),
                         ({"urdf": str(tmp_path / "none.urdf")}, "no such file"),
                         ({"preset": "pandaa"}, "robots.arm: unknown preset 'pandaa'")]:
        with pytest.raises(StartError) as e:
            start_daemon(tmp_path / "d", robots={"arm": table})
        assert words in str(e.value), (table, str(e.value))


def test_a_models_summary_is_read_once_and_forgotten_when_the_model_changes_or_goes(tmp_path):
    """Every plan looks its model's summary up: the read and the fit report's decoding took 0.12 ms of a plan.
    It is kept, a copy is handed out, and an update or a delete of the model is seen at once."""
    store = Store(tmp_path)
    mid = store.add_model("dmp", "panda", {"learner": "dmp", "fit": {"rmse": [0.1]}}, {"w": [1.0]})
    reads = []
    store._db.set_trace_callback(lambda sql: reads.append(sql) if "FROM models" in sql else None)
    first = store.get_model_summary(mid)
    first["learner"] = "changed by a caller"
    again = store.get_model_summary(mid)
    assert again["learner"] == "dmp" and again["fit"] == {"rmse": [0.1]} and again["id"] == mid
    assert len(reads) == 1, reads                          # the second came from memory
    store.update_model(mid, {"learner": "dmp", "fit": {"rmse": [0.2]}}, {"w": [2.0]})
    assert store.get_model_summary(mid)["fit"] == {"rmse": [0.2]}
    store.delete(mid)
    with pytest.raises(NotFound, match=mid):
        store.get_model_summary(mid)
    store.close()


def test_a_kept_summary_is_read_while_the_database_is_busy_and_a_read_a_change_overtook_is_not_kept(tmp_path):
    """The plan writer holds the database's lock while it writes (up to 0.3 ms a plan with plans back to back); a
    plan's model lookup from memory does not wait for it. A summary read from the database before an update
    that the read did not see is not kept: the next lookup reads the updated one."""
    store = Store(tmp_path)
    mid = store.add_model("dmp", "panda", {"learner": "dmp", "fit": {"rmse": [0.1]}}, {"w": [1.0]})
    store.get_model_summary(mid)
    held, release = threading.Event(), threading.Event()

    def writer():
        with store._lock:
            held.set()
            release.wait(5)
    th = threading.Thread(target=writer)
    th.start()
    try:
        assert held.wait(5)
        t0 = time.perf_counter()
        assert store.get_model_summary(mid)["fit"] == {"rmse": [0.1]}
        assert time.perf_counter() - t0 < 0.5                 # it did not wait for the writer's lock
    finally:
        release.set()
        th.join()
    # a read that an update overtook: the summary it read (the old one) is not kept
    store.delete(mid)
    mid = store.add_model("dmp", "panda", {"learner": "dmp", "fit": {"rmse": [0.1]}}, {"w": [1.0]})
    summary, generation = store._summaries.get(mid)
    assert summary is None
    old = {"id": mid, "learner": "dmp", "fit": {"rmse": [0.1]}}
    store.update_model(mid, {"learner": "dmp", "fit": {"rmse": [0.3]}}, {"w": [3.0]})
    store._summaries.keep(mid, old, generation)               # what a slow reader would keep after the update
    assert store.get_model_summary(mid)["fit"] == {"rmse": [0.3]}
    store.close()


def test_a_plan_is_named_at_once_and_written_beside_the_reply_and_every_read_finds_it(tmp_path):
    """add_plan returns the plan's id without touching the database (a 601-point plan's row took 0.45–0.9 ms to
    write while the reply waited); the writer thread commits it. A read of the plans right after finds every
    plan, written by the reader if the writer has not yet, and a stop writes what is queued."""
    import numpy as np
    st = Store(tmp_path)
    rec = {"positions": np.zeros((601, 7))}
    busy = threading.Event()
    done = threading.Event()

    def hold():                        # the database busy for as long as the test wants (a long write, a read)
        with st._lock:
            busy.set()
            done.wait(10)
    holder = threading.Thread(target=hold)
    holder.start()
    busy.wait(5)
    t0 = time.perf_counter()
    ids = [st.add_plan("m-1", lambda pid: {**rec, "id": pid}, keep=3) for _ in range(5)]
    assert time.perf_counter() - t0 < 1.0          # (it waited for nothing: the lock is held for 10 s)
    assert all(st._plans.queued(i) for i in ids)
    done.set()
    holder.join()
    assert [p["id"] for p in st.list_plans()] == ids[::-1][:3]       # the retention applied to the batch
    assert st.get_plan(ids[-1])["id"] == ids[-1]
    more = st.add_plan("m-1", lambda pid: {**rec, "id": pid}, name="mine", keep=3)
    st.keep_plan(ids[-1])
    assert {p["id"]: p["name"] for p in st.list_plans()}[more] == "mine"
    last = st.add_plan("m-1", lambda pid: {**rec, "id": pid}, keep=3)
    st.close()                                       # queued: written by the stop
    st = Store(tmp_path)
    assert {more, last, ids[-1]} <= {p["id"] for p in st.list_plans()}
    st.close()
