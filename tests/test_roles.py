"""Fair shares per role (daemon/roles.py, issue 40): a viewer's requests run on the viewer's own threads and hold
at most the viewer's share of the long pool, so that what only an operator may call always finds room. The roles
come from the shipped allow-list recipe, read by Zenoh itself."""

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from daemon.client import Client, RemoteError
from daemon.config import Config
from daemon.errors import ConfigError, StartError
from daemon.roles import VIEWER_SERVICES, acl_services, role_of, roles
from daemon.services.table import ServiceTable
from tests.conftest import start_daemon
from tests.test_safe_execution import DEFAULT, PANDA, quintic

RECIPE = Path(__file__).resolve().parents[1] / "docs" / "recipes" / "acl-allow-list.json5"
SERVICES = [*ServiceTable.TABLE, *ServiceTable.PATTERNS]


def recipe_acl(tmp_path) -> dict:
    """The recipe's access-control section as Zenoh reads it (placeholders filled in)."""
    text = RECIPE.read_text().replace("${LISTEN}", "tcp/127.0.0.1:9")
    for ph in ("${DAEMON_PASSWORD}", "${USERS}"):
        text = text.replace(ph, "x")
    path = tmp_path / "acl.json5"
    path.write_text(text)
    return json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))


def test_the_recipes_policies_give_the_viewer_its_services_and_the_operator_every_service(tmp_path):
    """Every service is callable by the operator under the recipe (retime and executions/list were missing from
    every rule: nobody could call them), and the viewer's services are the ones the docs list."""
    may = acl_services(recipe_acl(tmp_path), SERVICES, "motiond")
    assert may["operator"] == frozenset(SERVICES), sorted(set(SERVICES) - may["operator"])
    assert may["viewer"] == VIEWER_SERVICES == may["bridge"]
    assert may["daemon"] == frozenset(SERVICES)
    found = roles(SERVICES, "motiond", acl=recipe_acl(tmp_path), limits={}, workers=4, long_slots=10)
    assert [(r.name, r.workers, r.long, r.key) for r in found] == [("bridge, viewer", 2, 5, "viewer")]
    assert role_of("plan", found) is found[0] and role_of("execute", found) is None
    assert role_of("robots/*/describe", found) is found[0] and role_of("refine", found) is None


def test_limits_set_a_roles_shares_and_a_bad_table_is_refused_naming_the_key(tmp_path):
    own = roles(SERVICES, "motiond", acl=None, limits={"viewer": {"workers": 1, "long": 3},
                                                       "auditor": {"services": ["info", "plans/get"]}},
                workers=4, long_slots=10)
    assert [(r.name, r.workers, r.long, len(r.services)) for r in own] == [("auditor", 2, 5, 2),
                                                                           ("viewer", 1, 3, len(VIEWER_SERVICES))]
    assert role_of("info", own).name == "auditor" and role_of("plan", own).name == "viewer"
    for limits, key in (({"viewer": {"workers": 0}}, "limits.viewer.workers"),
                        ({"viewer": {"long": True}}, "limits.viewer.long"),
                        ({"viewer": {"slots": 2}}, "limits.viewer"),
                        ({"viewer": {"services": "plan"}}, "limits.viewer.services"),
                        ({"viewer": 3}, "limits.viewer")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            Config.load(None, data_dir=str(tmp_path), limits=limits)
    with pytest.raises(ValueError, match=r"limits\.x\.services: \['fly'\]"):
        roles(SERVICES, "motiond", acl=None, limits={"x": {"services": ["fly"]}}, workers=4, long_slots=10)
    with pytest.raises(StartError, match=r"limits\.nobody: no role of that name"):
        start_daemon(tmp_path / "data", limits={"nobody": {"workers": 1}})


@pytest.fixture
def panda(tmp_path):
    d, ep = start_daemon(tmp_path / "data", simulate=["panda"])
    try:
        with Client([ep], timeout=60) as c:
            yield d, c
    finally:
        d.stop()


def _flood(ep, n, service, req):
    """``n`` sessions send ``service`` together; returns (threads, outcomes) with outcomes filled as they end:
    ("ok" | error code, message, monotonic end time)."""
    clients = [Client([ep], timeout=120) for _ in range(n)]
    go = threading.Barrier(n)
    outcomes = []

    def one(cc):
        go.wait()
        try:
            cc.call(service, req)
            outcomes.append(("ok", "", time.monotonic()))
        except RemoteError as e:
            outcomes.append((e.code, e.message, time.monotonic()))
        finally:
            cc.close()
    threads = [threading.Thread(target=one, args=(cc,), daemon=True) for cc in clients]
    for th in threads:
        th.start()
    return threads, outcomes


FAR = {"positions": [[5.0, 0, 0]] * 1500, "orientations": [[1.0, 0, 0, 0]] * 1500}


def test_a_viewers_ik_and_recognize_together_leave_the_operators_refine_its_long_slots(panda):
    """Issue 40: one service held at most half of the long slots, but a viewer's ik and recognize together could
    fill all ten, and the operator's refine was refused as busy. The services a viewer may call now hold the
    viewer's share together (5 of 10): the recognize beyond it is refused naming the quota, and the refine runs."""
    d, c = panda
    ep = d.cfg.listen[0]
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 1.0, 51)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    threads, outcomes = _flood(ep, 5, "ik", {"robot": "panda", "poses": FAR})
    time.sleep(0.5)
    with pytest.raises(RemoteError) as e:
        c.call("recognize", {"demo": demo})
    assert e.value.code == "conflict" and "[limits.viewer] long = 5" in e.value.message, e.value.message
    refined = c.call("refine", {"model": model, "rewards": [{"term": "effort"}], "episodes": 4, "max_seconds": 5})
    assert refined["stopped"] in ("episodes", "max_seconds"), refined
    for th in threads:
        th.join(120)
    assert [o[0] for o in outcomes] == ["ok"] * 5, outcomes


def test_a_viewers_plans_queue_on_the_viewers_threads_not_ahead_of_the_operators_scene_change(panda):
    """Issue 40: a viewer's heavy requests (coupled plans, integrated step by step: ~0.8 s each) took every
    request thread, and the operator's scene/add waited behind them. They run on the viewer's two threads now:
    scene/add is answered before the first of six plans ends."""
    d, c = panda
    ep = d.cfg.listen[0]
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 1.0, 51)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    ball = [{"name": "ball", "shape": "sphere", "size": [0.05],
             "pose": {"position": [0.5, 0.0, 0.4], "orientation": [0, 0, 0, 1]}}]
    threads, outcomes = _flood(ep, 6, "plan", {"model": model, "obstacles": ball, "coupling": True, "dt": 0.001,
                                               "duration": 10})
    time.sleep(0.3)
    c.call("scene/add", {"obstacles": [{"name": "far", "shape": "sphere", "size": [0.01],
                                        "pose": {"position": [5, 5, 5], "orientation": [0, 0, 0, 1]}}]})
    answered = time.monotonic()
    viewer = [th.name for th in threading.enumerate() if th.name.startswith("motiond-viewer")]
    for th in threads:
        th.join(120)
    assert len(outcomes) == 6 and all(o[0] == "ok" for o in outcomes), outcomes
    assert answered < min(o[2] for o in outcomes), (answered, sorted(o[2] for o in outcomes))
    assert len(viewer) == 2, viewer
