"""End to end over a real Zenoh session on a free loopback port, with a real SQLite file."""

import types

import msgpack
import numpy as np
import pytest

from daemon import codec, hookimpl, schemas
from daemon.client import Client, RemoteError
from daemon.codec import as_array, typed_array
from tests.conftest import reach_demo, start_daemon, wave_demo


def arr(v):
    return as_array(v, "reply", finite=False)


def call_ok(client, service, req, reply_schema):
    reply = client.call(service, req)
    assert schemas.errors(reply_schema, reply) == []
    return reply


def learn(client, msg, **params):
    demo = client.call("demos/add", msg)["id"]
    return demo, client.call("learn", {"learner": "dmp", "demos": [demo], "params": params})


def test_info_and_liveliness(client, daemon):
    info = call_ok(client, "info", {}, "Info")
    assert info["protocol"] == 1 and "dmp" in info["learners"]
    assert client.bus.alive("motiond/alive/*") == [f"motiond/alive/{daemon.cfg.name}"]


def test_demo_learn_plan_round_trip(client):
    msg = reach_demo()
    demo_id = call_ok(client, "demos/add", {**msg, "t": typed_array(msg["t"])}, "IdReply")["id"]
    got = call_ok(client, "demos/get", {"id": demo_id}, "Demo")
    assert np.array_equal(arr(got["positions"]), msg["positions"]) and got["joint_names"] == msg["joint_names"]
    listed = call_ok(client, "demos/list", {"label": "reach"}, "DemoList")["demos"]
    assert [d["id"] for d in listed] == [demo_id] and listed[0]["samples"] == 500
    learned = call_ok(client, "learn", {"learner": "dmp", "demos": [demo_id]}, "LearnReply")
    model = learned["model"]
    assert model["active"] and model["demos"] == [demo_id]
    plan = call_ok(client, "plan", {"dt": float(msg["t"][1])}, "Plan")
    t, q = arr(plan["t"]), arr(plan["positions"])
    ref = np.stack([np.interp(t, msg["t"], msg["positions"][:, j]) for j in range(7)], 1)
    rmse = np.sqrt(((q - ref) ** 2).mean(0)) / np.ptp(msg["positions"], 0)
    assert rmse.max() < 0.01 and plan["model"] == model["id"] and plan["stop_reason"] == "duration"
    assert plan["id"].startswith("p-")


def test_new_goal_twice_duration_and_wave(client):
    msg = reach_demo()
    _, learned = learn(client, msg)
    goal = (msg["positions"][-1] - 0.25).tolist()
    p = call_ok(client, "plan", {"goal": goal, "goal_tolerance": 1e-3}, "Plan")
    assert p["reached_goal"] and np.abs(arr(p["positions"])[-1] - goal).max() <= 1e-3
    p2 = call_ok(client, "plan", {"duration": 5.0, "dt": 0.01}, "Plan")
    assert arr(p2["t"])[-1] == pytest.approx(5.0)
    w = wave_demo()
    _, wl = learn(client, w)
    pw = call_ok(client, "plan", {"model": wl["model"]["id"], "dt": 0.01}, "Plan")
    qw = arr(pw["positions"])
    assert pw["reached_goal"] and np.ptp(qw, 0).min() > 0.5 * np.ptp(w["positions"], 0).min()


def test_models_list_get_activate_delete(client):
    _, a = learn(client, reach_demo())
    _, b = learn(client, wave_demo())
    ma, mb = a["model"]["id"], b["model"]["id"]
    listed = call_ok(client, "models/list", {}, "ModelList")
    assert listed["active"] == mb and {m["id"] for m in listed["models"]} == {ma, mb}
    assert call_ok(client, "models/activate", {"id": ma}, "ModelReply")["model"]["active"]
    plan = client.call("plan", {})
    assert plan["model"] == ma
    got = call_ok(client, "models/get", {"id": ma}, "ModelGet")
    assert got["data"]["weights"]["shape"][1] == 7
    call_ok(client, "models/delete", {"id": ma}, "IdReply")
    with pytest.raises(RemoteError) as e:
        client.call("plan", {})
    assert e.value.code == "bad_request" and "no model" in e.value.message


def good_demo():
    return {"joint_names": ["a", "b"], "t": [0.0, 0.5, 1.0], "positions": [[0, 0], [0.5, 0.2], [1, 0.4]]}


@pytest.mark.parametrize("service, req, code, words", [
    ("demos/add", {**good_demo(), "positions": [[0, 0], [1, 1]]}, "bad_request", "positions: has 2 rows"),
    ("demos/add", {**good_demo(), "positions": [[0, 0, 0]] * 3}, "bad_request", "positions: has 3 columns"),
    ("demos/add", {**good_demo(), "positions": [[0, float("nan")]] * 3}, "bad_request", "positions[2][1]: nan is not a finite"),
    ("demos/add", {**good_demo(), "t": [0.0, 1.0, 1.0]}, "bad_request", "t: time must be strictly increasing"),
    ("demos/add", {**good_demo(), "t": [0.0, float("inf"), 2.0]}, "bad_request", "t[1]: inf is not a finite"),
    ("demos/add", {**good_demo(), "t": {"dtype": "float16", "shape": [3], "data": b"123456"}}, "bad_request", "t.dtype"),
    ("demos/add", {**good_demo(), "t": [], "positions": []}, "bad_request", "empty"),
    ("demos/add", {**good_demo(), "joint_names": None}, "bad_request", "joint_names"),
    ("demos/add", {"t": [0, 1]}, "bad_request", "positions"),
    ("demos/get", {"id": "d-nothere"}, "not_found", "d-nothere"),
    ("demos/get", {}, "bad_request", "id"),
    ("demos/delete", {"id": "m-12345678"}, "not_found", "not a demo id"),
    ("models/get", {"id": "m-nothere"}, "not_found", "m-nothere"),
    ("learn", {"learner": "nope", "demos": ["d-x"]}, "bad_request", "unknown learner 'nope'"),
    ("learn", {"learner": "dmp", "demos": ["d-missing"]}, "not_found", "d-missing"),
    ("learn", {"learner": "dmp", "demos": []}, "bad_request", "demos"),
    ("plan", {"model": "m-missing"}, "not_found", "m-missing"),
    ("plan", {"dt": -1}, "bad_request", "dt"),
])
def test_errors_are_coded_and_name_the_field(client, service, req, code, words):
    with pytest.raises(RemoteError) as e:
        client.call(service, req)
    assert e.value.code == code and words in e.value.message, e.value.message
    assert schemas.errors("Error", e.value.payload) == []
    assert client.call("info")["protocol"] == 1  # still answering


def test_undecodable_and_too_large_payloads(tmp_path):
    d, ep = start_daemon(tmp_path, max_payload=4096)
    try:
        with Client([ep]) as c:
            [(ok, payload)] = c.raw("demos/add", b"\xc1\xff\x00")
            err = msgpack.unpackb(payload)
            assert not ok and err["code"] == "bad_request" and "msgpack" in err["message"]
            [(ok, payload)] = c.raw("demos/add", codec.pack({"t": list(range(10_000))}))
            assert not ok and msgpack.unpackb(payload)["code"] == "too_large"
            [(ok, payload)] = c.raw("demos/add", codec.pack([1, 2, 3]))
            assert not ok and "map" in msgpack.unpackb(payload)["message"]
            assert c.call("info")["protocol"] == 1
    finally:
        d.stop()


class BrokenLearner:
    name = "broken"
    min_demos, max_demos = 1, 1

    def fit(self, demos, params):
        raise RuntimeError("boom")


def test_internal_error_is_reported_and_daemon_keeps_serving(daemon, client):
    mod = types.ModuleType("broken_plugin")
    mod.register_learners = hookimpl(lambda register: register(BrokenLearner, name="broken"))
    daemon.host.register_plugin(mod, "broken_plugin")
    try:
        demo = client.call("demos/add", good_demo())["id"]
        with pytest.raises(RemoteError) as e:
            client.call("learn", {"learner": "broken", "demos": [demo]})
        assert e.value.code == "internal" and "boom" in e.value.message
        assert client.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    finally:
        daemon.host.unregister_plugin("broken_plugin")


def test_demos_and_models_survive_a_restart(tmp_path):
    d, ep = start_daemon(tmp_path)
    with Client([ep]) as c:
        demo, learned = learn(c, reach_demo())
        before = arr(c.call("plan", {})["positions"])
    d.stop()
    d, ep = start_daemon(tmp_path)
    try:
        with Client([ep]) as c:
            assert [x["id"] for x in c.call("demos/list")["demos"]] == [demo]
            assert c.call("models/list")["active"] == learned["model"]["id"]
            assert np.array_equal(arr(c.call("plan", {})["positions"]), before)
    finally:
        d.stop()


def test_events_are_published(daemon, client):
    import threading
    got, seen = [], threading.Event()

    def on(payload, key):
        got.append(msgpack.unpackb(payload))
        seen.set()
    client.bus.subscribe("motiond/events", on)
    import time
    time.sleep(0.3)
    client.call("demos/add", good_demo())
    assert seen.wait(5) and got[0]["event"] == "demo_added"


def test_every_service_in_the_table_has_schemas():
    from daemon.services import Services
    for name, (req, rep, method) in Services.TABLE.items():
        assert req in schemas.names() and rep in schemas.names() and hasattr(Services, method)


def test_json_on_the_wire(daemon, client):
    """A request in JSON (encoding application/json, or a payload that is a JSON object) is answered in JSON,
    typed arrays as nested lists; errors too."""
    import json as _json
    demo = {"joint_names": ["a"], "t": [0.0, 0.5, 1.0, 1.5], "positions": [[0.0], [0.2], [0.6], [1.0]]}
    ok, body = client.bus.get("motiond/demos/add", _json.dumps(demo).encode(), json=True)[0]
    assert ok and _json.loads(body)["id"].startswith("d-")
    did = _json.loads(body)["id"]
    ok, body = client.bus.get("motiond/demos/get", _json.dumps({"id": did}).encode())[0]     # no encoding: sniffed
    got = _json.loads(body)
    assert ok and got["positions"] == [[0.0], [0.2], [0.6], [1.0]] and got["t"][-1] == 1.5
    ok, body = client.bus.get("motiond/plan", b'{"dt": "fast"}', json=True)[0]
    err = _json.loads(body)
    assert not ok and err["code"] == "bad_request" and err["message"].startswith("dt")
    ok, body = client.bus.get("motiond/info", b"{not json", json=True)[0]
    assert not ok and "not valid JSON" in _json.loads(body)["message"]


def test_a_learner_reply_is_checked_at_the_door(daemon, client):
    """A plan with fewer columns than joint names, or velocities None, is the plugin's bug: named, never sent."""
    from daemon.learning import Learner, Model, PlanResult

    class Sloppy(Model):
        learner, joint_names, duration, space, robot = "sloppy", ["a", "b"], 1.0, "joint", None

        def plan(self, req):
            t = np.linspace(0, 1, 5)
            return PlanResult(t=t, positions=np.zeros((5, 1)), velocities=None, accelerations=np.zeros((5, 2)),
                              reached_goal=True, stop_reason="duration", goal_error=0.0)

        def to_data(self):
            return {"version": 1}

    class SloppyLearner(Learner):
        name = "sloppy"

        def fit(self, demos, params):
            return Sloppy(), {}

        def load(self, data):
            return Sloppy()
    mod = types.ModuleType("sloppy_plugin")
    mod.register_learners = hookimpl(lambda register: register(SloppyLearner, name="sloppy"))
    daemon.host.register_plugin(mod, "sloppy_plugin")
    try:
        demo = client.call("demos/add", good_demo())["id"]
        model = client.call("learn", {"learner": "sloppy", "demos": [demo]})["model"]["id"]
        with pytest.raises(RemoteError) as e:
            client.call("plan", {"model": model})
        assert "learner 'sloppy'" in e.value.message and "(5, 2)" in e.value.message
    finally:
        daemon.host.unregister_plugin("sloppy_plugin")


def test_json_clients_get_every_refusal_in_json(daemon):
    """A wildcard refusal and too_large went back as msgpack to a JSON request; a JSON body with leading whitespace
    and no encoding was parsed as msgpack."""
    import json
    import zenoh
    from daemon.bus import Bus
    bus = Bus.for_client(daemon.cfg.listen)
    try:
        replies = list(bus.session.get("motiond/demos/*", payload=b'{}', encoding=zenoh.Encoding("application/json"),
                                       timeout=5))
        assert replies and all(r.err is not None for r in replies)
        for r in replies:
            assert json.loads(r.err.payload.to_bytes())["code"] == "bad_request"
        big = b'{"x": "' + b"a" * (daemon.cfg.max_payload + 10) + b'"}'
        r = next(iter(bus.session.get("motiond/info", payload=big, encoding=zenoh.Encoding("application/json"),
                                      timeout=10)))
        assert json.loads(r.err.payload.to_bytes())["code"] == "too_large"
        r = next(iter(bus.session.get("motiond/info", payload=b'  \n {}', timeout=5)))
        assert r.ok is not None, __import__("msgpack").unpackb(r.err.payload.to_bytes())
        assert json.loads(r.ok.payload.to_bytes())["protocol"] == 1
    finally:
        bus.close()


def test_a_time_stamp_out_of_order_is_said_in_plain_numbers(client):
    """The message showed numpy reprs: 't[2] = np.float64(0.01) follows …'."""
    from daemon.client import RemoteError
    with pytest.raises(RemoteError) as e:
        client.call("demos/add", {"joint_names": ["a"], "t": [0.0, 0.01, 0.01], "positions": [[0.0], [1.0], [2.0]]})
    assert e.value.message == "t: time must be strictly increasing; t[2] = 0.01 follows t[1] = 0.01", e.value.message
