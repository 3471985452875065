"""Self-collision verdicts shipped with the presets, so no robot's first call pays for them.

A preset without an SRDF (tiago) needs its pair matrix computed, and every preset's disabled pairs are
verified by sampling (``daemon.safety.verify_disabled_pairs``): 1–3 s a robot, which the first ``describe``
or ``plan`` of a fresh daemon used to pay (tiago: 3.3 s, past a client's patience). The results are the
same every run (seeded), so they are computed once here and shipped in ``pair_verdicts.json``, keyed by the
daemon's cache key — the robot model's fingerprint (URDF and SRDF bytes, hulls or meshes) and the margin.
A URDF that changes (a new example-robot-data) or another margin matches no key and is computed as before.

Regenerate after upgrading example-robot-data or changing the verification::

    python -m plugins.robots.pair_verdicts          # writes plugins/robots/pair_verdicts.json

``tests/test_safety.py`` recomputes the verdicts and compares them with this file.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

FILE = Path(__file__).with_name("pair_verdicts.json")


@lru_cache(maxsize=1)
def _table() -> dict:
    try:
        return json.loads(FILE.read_text())
    except (OSError, ValueError):
        return {}


def shipped(key: str):
    """The verdict stored under the daemon's cache ``key``, or None."""
    return _table().get(key)


def compute(names=None, margin: float | None = None) -> dict:
    """{cache key: verdict} of the presets ``names`` (all by default), computed as the daemon computes them."""
    import tempfile

    from daemon.config import Config
    from daemon.plugins import PluginHost
    from daemon.robots import RobotManager
    from daemon.store import Store

    from . import PRESETS
    host = PluginHost()
    host.load_entry_points()
    with tempfile.TemporaryDirectory() as d:
        cfg = Config.load(None, data_dir=d)
        if margin is not None:
            cfg.margin = margin
        store = Store(Path(d))
        robots = RobotManager(host, cfg, store, shipped=False)
        for name in names or PRESETS:
            robots.get(name)
        out = {k: v for k, v in store.cache_items() if k.startswith(("selfcollision:", "verifiedpairs:"))}
        store.close()
    return out


if __name__ == "__main__":
    table = compute()
    rows = (f"{json.dumps(k)}: {json.dumps(v, separators=(',', ':'))}" for k, v in sorted(table.items()))
    FILE.write_text("{\n" + ",\n".join(rows) + "\n}\n")
    print(f"{FILE}: {len(table)} verdicts")
