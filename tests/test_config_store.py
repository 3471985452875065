import json
import sqlite3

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
                                         ("= broken", "m.toml")])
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
