"""What the outside testers found (issue: hardened), one test each, over Zenoh against a running daemon."""

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from daemon.client import Client, RemoteError
from tests.conftest import endpoint, seed, start_daemon

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = [0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398]
HUGE = {"dtype": "float64", "shape": [2**31, 2**31], "data": b""}
NEG = {"dtype": "float64", "shape": [-1, 7], "data": b""}
DIMS65 = {"dtype": "float64", "shape": [1] * 65, "data": b"\0" * 8}


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    d, ep = start_daemon(tmp_path_factory.mktemp("hard") / "data", simulate=["panda"])
    c = Client([ep], timeout=30)
    ids = seed(c)
    try:
        yield d, c, ep, {**ids, "stroke": ids["strokes"][0]}
    finally:
        c.close()
        d.stop()


def code(c, service, msg, timeout=30):
    try:
        c.call(service, msg, timeout=timeout)
    except RemoteError as e:
        assert e.code != "internal", e.message
        return e.code, e.message
    return None, None


# ---- the 28 internal replies, by kind ----

def traj(**kw):
    return {"joint_names": PANDA, "t": [0.0, 0.1], "positions": [DEFAULT, DEFAULT], **kw}


@pytest.mark.parametrize("bad", [HUGE, NEG, DIMS65], ids=["huge", "negative", "65-dim"])
def test_odd_typed_array_shapes_are_bad_requests(ctx, bad):
    d, c, ep, ids = ctx
    cases = [("check", {"robot": "panda", "trajectory": traj(positions=bad)}, "trajectory.positions"),
             ("demos/add", {"joint_names": ["a"], "t": bad, "positions": [[0.0], [1.0]]}, "t"),
             ("execute", {"plan": traj(t=bad), "target": "panda"}, "plan.t"),
             ("ik", {"robot": "panda", "poses": {"positions": bad, "orientations": [[0, 0, 0, 1]]}}, "poses.positions"),
             ("plan", {"model": ids["model"], "goal": bad}, "goal"),
             ("recognize", {"model": ids["library"], "demo": {"joint_names": ["x", "y"], "t": bad,
                                                               "positions": [[0, 0]]}}, "t")]
    for service, msg, field in cases:
        got, message = code(c, service, msg)
        assert got == "bad_request" and field in message, (service, message)


@pytest.mark.parametrize("field,value", [("duration", math.nan), ("duration", math.inf), ("dt", -math.inf),
                                         ("goal_tolerance", math.nan), ("max_duration", math.inf)])
def test_non_finite_numbers_are_refused_naming_the_field(ctx, field, value):
    d, c, ep, ids = ctx
    got, message = code(c, "plan", {"model": ids["model"], field: value})
    assert got == "bad_request" and message.startswith(field) and "finite" in message


@pytest.mark.parametrize("field", ["goal", "start"])
def test_numbers_too_large_to_integrate_are_refused_naming_the_field(ctx, field):
    """A goal of 1e300 made the DMP's integration return NaN, which the daemon blamed on no one in particular
    ("start, goal or duration far out of range?"); a learner's NaN plan is now the learner's fault, and what can
    only overflow is refused at the door."""
    d, c, ep, ids = ctx
    got, message = code(c, "plan", {"model": ids["model"], field: [1e300] * 7})
    assert got == "bad_request" and message.startswith(f"{field}: values beyond ±1e+12"), message
    # a value that can be integrated but lies outside a joint's range is refused before planning too (issue 43.3:
    # this test once accepted [1e11] * 7 with check: false)
    got, message = code(c, "plan", {"model": ids["model"], field: [1e11] * 7, "check": False})
    assert got == "bad_request" and message.startswith(f"{field}[0]: panda_joint1 = 1e+11 is outside its range")


def test_integers_are_integers_and_d_is_bounded(ctx):
    d, c, ep, ids = ctx
    for value in (1.0, 1.5, math.nan, True):
        got, message = code(c, "recognize", {"model": ids["library"], "demo": ids["stroke"], "d": value})
        assert got == "bad_request" and "d" in message.split(":")[0], (value, message)
    got, message = code(c, "recognize", {"model": ids["library"], "demo": ids["stroke"], "d": 99_999})
    assert got == "bad_request" and message.startswith("d:")           # no 500,000 × 500,000 allocation
    got, message = code(c, "learn", {"learner": "dmp", "demos": [ids["demo"]], "params": {"n_bases": 10.5}})
    assert got == "bad_request"


@pytest.mark.parametrize("order", [1.5, math.nan, 0, 100])
def test_smoothing_order(ctx, order):
    d, c, ep, ids = ctx
    s = c.call("record/start", {"robot": "panda", "input": "joint"})
    time.sleep(0.15)
    got, message = code(c, "record/stop", {"session": s["session"], "smoothing": {"method": "lowpass", "order": order}})
    assert got == "bad_request" and "order" in message
    c.call("record/cancel", {"session": s["session"]})


def test_wrong_types_where_a_string_or_a_map_belongs(ctx):
    d, c, ep, ids = ctx
    assert code(c, "plan", {"model": {"id": ids["model"]}})[0] == "bad_request"
    assert code(c, "plan", {"model": ids["model"], "label": {"x": 1}})[0] == "bad_request"
    assert code(c, "learn", {"learner": "dmp", "demos": [ids["demo"]], "params": None})[0] in (None, "bad_request")
    assert code(c, "learn", {"learner": "dmp", "demos": [ids["demo"]], "params": {"n_bases": None}})[0] in (
        None, "bad_request")


def test_two_sample_demos_are_refused_by_the_dmps(ctx):
    d, c, ep, ids = ctx
    two = c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0], "positions": [[0.0], [1.0]]})["id"]
    got, message = code(c, "learn", {"learner": "dmp", "demos": [two]})
    assert got == "bad_request" and "samples" in message
    pose = c.call("demos/add", {"space": "pose", "frame": "tool", "t": [0.0, 1.0], "positions": [[0, 0, 0], [1, 0, 0]],
                                "orientations": [[0, 0, 0, 1], [0, 0, 0, 1]]})["id"]
    got, message = code(c, "learn", {"learner": "cartesian_dmp", "demos": [pose]})
    assert got == "bad_request" and "samples" in message


# ---- keys ----

@pytest.mark.parametrize("source", ["#", "a?b", "a//b", "**", "*", "a" * 70_000, "$x", ""])
def test_key_breaking_sources_are_refused_and_leave_nothing_behind(ctx, source):
    d, c, ep, ids = ctx
    got, message = code(c, "record/start", {"robot": "ur5", "input": "pose", "source": source})
    assert got in ("bad_request", "too_large") and "source" in message, message
    s = c.call("record/start", {"robot": "ur5", "input": "pose", "source": "teleop"})     # not "already recorded"
    c.call("record/cancel", {"session": s["session"]})
    assert c.call("info")["protocol"] == 1                                               # not wedged


def test_a_wildcard_query_runs_no_service(ctx):
    d, c, ep, ids = ctx
    victim = c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0], "positions": [[0.0], [1.0], [2.0]]})["id"]
    for key in ("motiond/**", "motiond/demos/*", "motiond/*/delete", "motiond/demos/del$*"):
        replies = c.bus.get(key, msgpack.packb({"id": victim}), timeout=10)
        for ok, body in replies:
            assert not ok
            err = msgpack.unpackb(body)
            assert err["code"] == "bad_request" and "exact key" in err["message"]
    assert c.call("demos/get", {"id": victim})["t"] is not None       # still there
    replies = c.bus.get("motiond/robots/*/describe", b"", timeout=10)
    assert replies and all(not ok for ok, _ in replies)


def test_deep_meta_is_refused_before_it_is_stored(ctx):
    d, c, ep, ids = ctx
    meta = {}
    for _ in range(495):
        meta = {"m": meta}
    got, message = code(c, "demos/add", {"joint_names": ["a"], "t": [0.0, 1.0], "positions": [[0.0], [1.0]],
                                         "meta": meta})
    assert got == "bad_request" and "nested deeper" in message


# ---- bounded work ----

def test_expensive_requests_are_bounded_and_cheap_ones_keep_answering(ctx):
    d, c, ep, ids = ctx
    got, message = code(c, "plan", {"model": ids["model"], "coupling": {"substep": 3e-5}, "obstacles": [
        {"name": "b", "shape": "sphere", "size": [0.05], "pose": {"position": [0.5, 0, 0.5], "orientation": [0, 0, 0, 1]}}]})
    assert got == "bad_request" and "coupling.substep" in message
    got, message = code(c, "recognize", {"model": ids["library"], "demo": ids["stroke"], "architecture": "groups",
                                         "groups": {"g": ["x"] * 30}})
    assert got == "bad_request" and "twice" in message
    long = c.call("demos/add", {"joint_names": ["a"], "t": np.linspace(0, 400, 4001),
                                "positions": np.sin(np.linspace(0, 400, 4001))[:, None]})["id"]
    t0 = time.perf_counter()
    r = c.call("learn", {"learner": "dmp", "demos": [long], "activate": False})
    assert r["model"]["params"]["n_bases"] <= 2000
    assert time.perf_counter() - t0 < 20
    got, message = code(c, "execute", {"plan": {"joint_names": PANDA, "t": [0.0, 1e300], "positions": [DEFAULT, DEFAULT]},
                                       "target": "panda"})
    assert got == "bad_request" and "plan.t" in message


def test_cheap_services_answer_while_heavy_ones_run(ctx):
    d, c, ep, ids = ctx
    heavy_done = []

    def heavy():
        with Client([ep], timeout=60) as h:
            try:
                # 0.6 s of CPU each here, ~3 s for the four (1e-4 took 4.7 s each, nearly all after the cheap calls were answered)
                h.call("plan", {"model": ids["model"], "coupling": {"substep": 1e-3}, "duration": 2.0, "check": False,
                                "obstacles": [{"name": "b", "shape": "sphere", "size": [0.05],
                                               "pose": {"position": [0.5, 0, 0.5], "orientation": [0, 0, 0, 1]}}]})
            except RemoteError as e:        # four at once on two cores may hit the 10 s bound: still bad_request
                assert e.code == "bad_request", e
            heavy_done.append(time.perf_counter())
    threads = [threading.Thread(target=heavy) for _ in range(d.cfg.workers)]   # every worker busy
    for th in threads:
        th.start()
    time.sleep(0.3)
    t0 = time.perf_counter()
    for service in ("info", "models/list", "demos/list", "robots/panda/describe", "scene/get"):
        c.call(service, {}, timeout=10)
    cheap = time.perf_counter() - t0
    for th in threads:
        th.join()
    assert cheap < 2.0, f"cheap services took {cheap:.2f} s behind heavy plans"
    assert min(heavy_done) > t0 + cheap, "a heavy plan ended before the cheap calls did: they were not behind it"


# ---- access, payloads, clients ----

def test_an_acl_deny_is_not_walked_around_by_a_wildcard(tmp_path):
    """A Zenoh ACL denies queries on motiond/demos/delete; before, `get motiond/**` still deleted the demo."""
    ep = endpoint()
    acl = {"mode": "peer", "listen": {"endpoints": [ep]},
           "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
           "access_control": {"enabled": True, "default_permission": "allow",
                              "rules": [{"id": "no-delete", "messages": ["query"], "flows": ["ingress", "egress"],
                                         "permission": "deny", "key_exprs": ["motiond/demos/delete"]}],
                              "subjects": [{"id": "everyone"}],
                              "policies": [{"rules": ["no-delete"], "subjects": ["everyone"]}]}}
    (tmp_path / "zenoh.json5").write_text(json.dumps(acl))
    d, _ = start_daemon(tmp_path / "data", ep=ep, zenoh_config=str(tmp_path / "zenoh.json5"))
    try:
        with Client([ep]) as c:
            demo = c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0],
                                        "positions": [[0.0], [1.0], [2.0]]})["id"]
            assert c.bus.get("motiond/demos/delete", msgpack.packb({"id": demo}), timeout=5) == []   # denied
            for key in ("motiond/**", "motiond/demos/*", "motiond/*/delete"):
                replies = c.bus.get(key, msgpack.packb({"id": demo}), timeout=5)
                assert all(not ok and msgpack.unpackb(b)["code"] == "bad_request" for ok, b in replies)
            assert c.call("demos/get", {"id": demo})["t"] is not None
    finally:
        d.stop()


def test_an_oversized_payload_is_refused(ctx):
    d, c, ep, ids = ctx
    big = b"\0" * (d.cfg.max_payload + 1)
    replies = c.raw("demos/add", big, timeout=30)
    assert replies and not replies[0][0] and msgpack.unpackb(replies[0][1])["code"] == "too_large"


def test_observed_takes_a_demo_id_as_recognize_does(ctx):
    d, c, ep, ids = ctx
    demo = c.call("demos/get", {"id": ids["stroke"]})
    by_id = c.call("plan", {"model": ids["library"], "observed": ids["stroke"], "fraction": 0.5})
    inline = c.call("plan", {"model": ids["library"], "observed": {"t": demo["t"], "positions": demo["positions"]},
                             "fraction": 0.5})
    from daemon.codec import as_array
    assert np.array_equal(as_array(by_id["positions"], "p"), as_array(inline["positions"], "p"))


def test_the_readme_json_call_works(ctx):
    import zenoh
    d, c, ep, ids = ctx
    z = c.bus.session
    reply = next(iter(z.get("motiond/demos/get", payload=json.dumps({"id": ids["stroke"]}),
                            encoding=zenoh.Encoding("application/json"), timeout=10)))
    demo = json.loads(reply.ok.payload.to_bytes())
    assert demo["joint_names"] == ["x", "y"] and len(demo["positions"]) == 40


def test_zenoh_cli_drives_the_daemon_in_json(ctx, tmp_path):
    """An independent client from the package registry (zenoh-cli) with its JSON codec: the README's call."""
    import shutil
    d, c, ep, ids = ctx
    zenoh_cli = shutil.which("zenoh", path=str(Path(sys.executable).parent))
    assert zenoh_cli, "zenoh-cli is a test dependency (pyproject [test])"
    conf = tmp_path / "client.json5"
    conf.write_text('{mode: "client", scouting: {multicast: {enabled: false}, gossip: {enabled: false}}}')

    def cli(service, value):
        return subprocess.run([zenoh_cli, "--config", str(conf), "--connect", ep, "get", "-s", f"motiond/{service}",
                               "-v", value, "--encoder", "json", "--decoder", "json"],
                              capture_output=True, text=True, timeout=60)
    out = cli("demos/add", '{"joint_names": ["a"], "t": [0, 1, 2], "positions": [[0], [1], [2]]}')
    assert out.returncode == 0 and json.loads(out.stdout)["id"].startswith("d-"), out.stderr
    out = cli("demos/get", json.dumps({"id": json.loads(out.stdout)["id"]}))
    assert json.loads(out.stdout)["positions"] == [[0.0], [1.0], [2.0]]
    out = cli("plan", '{"dt": "fast"}')                 # the error reply is JSON too, naming the field
    assert '"code": "bad_request"' in out.stderr and "dt:" in out.stderr


def test_a_json_only_client_follows_events_executions_and_joint_states(tmp_path):
    """Every topic was msgpack only: a JSON-only client (zenoh-pico without a msgpack library) could call the
    services but not follow an execution. With ``json_topics`` the daemon publishes a JSON copy under
    ``<ns>/json/...``; it is off by default (nothing under json/ without it)."""
    import zenoh
    from tests.test_safe_execution import DEFAULT, PANDA, quintic
    d, ep = start_daemon(tmp_path / "data", simulate=["panda"], json_topics=["events", "executions", "joint_states"])
    try:
        with Client([ep], timeout=20) as c:
            got = []
            c.bus.session.declare_subscriber("motiond/json/**", lambda s: got.append(
                (str(s.key_expr), str(s.encoding), json.loads(s.payload.to_bytes()))))
            time.sleep(0.3)
            t, X, V = quintic(np.array(DEFAULT), np.array(DEFAULT) + [0.2, 0, 0, 0, 0, 0, 0], 0.5, 26)
            eid = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                                     "target": "panda"})["execution"]
            deadline = time.time() + 10           # the progress and the events travel apart: wait for both
            while time.time() < deadline and not (any(k.endswith(eid) and m.get("state") == "done" for k, _, m in got)
                                                  and any(k == "motiond/json/events" for k, _, _ in got)):
                time.sleep(0.1)
            assert all(enc.startswith("application/json") for _, enc, _ in got)
            progress = [m for k, _, m in got if k == f"motiond/json/executions/{eid}"]
            assert progress and progress[-1]["state"] == "done", progress[-3:]
            states = [m for k, _, m in got if k == "motiond/json/robots/panda/joint_states"]
            assert states and len(states[-1]["positions"]) == len(states[-1]["names"]) >= 7
            assert isinstance(states[-1]["positions"][0], float)
            assert any(k == "motiond/json/events" for k, _, _ in got)
    finally:
        d.stop()
    d, ep = start_daemon(tmp_path / "data2", simulate=["panda"])
    try:
        with Client([ep], timeout=20) as c:
            got = []
            c.bus.session.declare_subscriber("motiond/json/**", lambda s: got.append(str(s.key_expr)))
            time.sleep(0.5)
            c.call("info")
            assert got == []
    finally:
        d.stop()


def test_a_constrained_client_asks_for_a_small_reply(ctx):
    """zenoh-pico's default build drops replies over its batch size silently (every plan reply); nothing let a
    client ask for less. ``fields`` keeps only the reply fields named (and id)."""
    d, c, ep, ids = ctx
    full = msgpack.packb(c.call("plan", {"model": ids["model"]}), use_bin_type=True)
    small = c.call("plan", {"model": ids["model"], "fields": ["check.ok", "check.first_failure", "reached_goal"]})
    assert set(small) == {"id", "check", "reached_goal"} and set(small["check"]) <= {"ok", "first_failure"}
    assert small["check"]["ok"] is True and len(msgpack.packb(small, use_bin_type=True)) < 200 < len(full)
    again = c.call("plans/get", {"id": small["id"], "fields": ["t"]})       # the whole plan stays stored
    assert set(again) == {"id", "t"}
    for bad, words in ((["chek.ok"], "fields[0]: 'chek'"), (["check.okay"], "fields[0]: 'okay' is not a field of check")):
        got, message = code(c, "plan", {"model": ids["model"], "fields": bad})
        assert got == "bad_request" and message.startswith(words), message
    # every service takes fields now (issue 45.8: describe was 7.2 KB, past a default zenoh-pico's 4 KB)
    demo = c.call("demos/get", {"id": ids["demo"], "fields": ["t", "label"]})
    assert set(demo) <= {"id", "t", "label"} and "t" in demo
    describe = c.call("robots/panda/describe", {"fields": ["joint_names", "end_effector"]})
    assert set(describe) == {"joint_names", "end_effector"}
    assert len(msgpack.packb(describe, use_bin_type=True)) < 4096 < len(msgpack.packb(
        c.call("robots/panda/describe", {"detail": True}), use_bin_type=True))
    assert set(c.call("info", {"fields": ["name", "protocol"]})) == {"name", "protocol"}
    # in a list a dot picks from each item (a constrained client lists its demos in 4 KB)
    whole = c.call("demos/list", {})
    ids_only = c.call("demos/list", {"fields": ["demos.id", "demos.label"]})
    assert [set(x) for x in ids_only["demos"]] == [{"id", "label"}] * len(whole["demos"]) and whole["demos"]
    assert [x["id"] for x in ids_only["demos"]] == [x["id"] for x in whole["demos"]]
    per_demo = len(msgpack.packb(ids_only["demos"][0], use_bin_type=True))
    assert per_demo < 40 and len(msgpack.packb(whole["demos"][0], use_bin_type=True)) > 3 * per_demo
    got, message = code(c, "demos/list", {"fields": ["demos.nope"]})
    assert got == "bad_request" and message.startswith("fields[0]: 'nope' is not a field of demos"), message
    got, message = code(c, "info", {"fields": ["nmae"]})
    assert got == "bad_request" and message.startswith("fields[0]: 'nmae' is not a field of Info"), message




def test_describe_of_a_robot_of_many_joints_fits_a_default_zenoh_pico_client(tmp_path):
    """Issue 45.8: tiago's and talos's describe were 7.3 and 7.0 KB, past the 4 KB a default zenoh-pico client
    reassembles (it gets nothing). Without detail the reply now fits: every required field, the optional ones in
    their order while they fit (the rest named in omitted), and as many frames as fit, the end effector always."""
    d, ep = start_daemon(tmp_path / "d", robots={"tiago": {"preset": "tiago"}, "talos": {"preset": "talos"}})
    c = Client([ep], timeout=60)
    try:
        for robot in ("tiago", "talos", "panda"):
            raw = c.bus.get(f"motiond/robots/{robot}/describe", msgpack.packb({}), timeout=60)
            assert raw and raw[0][0], raw
            small = msgpack.unpackb(raw[0][1])
            full = c.call(f"robots/{robot}/describe", {"detail": True})
            assert len(raw[0][1]) <= 4096, (robot, len(raw[0][1]))
            for k in ("name", "joint_names", "position_limits", "velocity_limits", "default", "end_effector"):
                assert small[k] == full[k], (robot, k)
            assert small["end_effector"] in small["frames"] and set(small["frames"]) <= set(full["frames"])
            assert small.get("frames_count", len(small["frames"])) == len(full["frames"])
            assert set(small) | set(small.get("omitted", [])) >= set(full) - {"self_collision"}, robot
            assert "joint_kinds" in small and "acceleration_limits" in small      # the first optional ones
            if robot == "panda":
                assert "omitted" not in small and small["frames"] == full["frames"]   # it fits as it is
            else:
                assert small["omitted"] and small["frames_count"] > len(small["frames"]), robot
                chosen = c.call(f"robots/{robot}/describe", {"fields": ["frames", small["omitted"][0]]})
                assert chosen["frames"] == full["frames"] and small["omitted"][0] in chosen   # fields: all of them
    finally:
        c.close()
        d.stop()


@pytest.mark.parametrize("shape,dtype", [([0, 2 ** 62], "float64"), ([0, 2 ** 64 - 1], "float64"),
                                         ([2 ** 64 - 1, 0], "float64"), ([2 ** 40, 2 ** 40, 0], "float64"),
                                         ([3], []), ([3], ["x"])])
def test_typed_arrays_at_the_edges_of_their_type_are_bad_requests_naming_the_field(ctx, shape, dtype):
    """Issue 45.14 and 45.16: a zero dimension beside a huge one (empty data passes the size check) or an unhashable
    dtype made internal errors in check, demos/add, plan, ik, recognize; inside a demo's meta such a map was stored
    and made the demo unreadable for good. One door now checks every typed array of a request."""
    d, c, ep, ids = ctx
    edge = {"dtype": dtype, "shape": shape, "data": b""}
    cases = [("plan", {"model": ids["model"], "start": edge}, "start"),
             ("check", {"robot": "panda", "trajectory": {"joint_names": ["panda_joint1"], "t": edge,
                                                         "positions": [[0.0]]}}, "trajectory.t"),
             ("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0], "positions": [[0.0], [1.0]],
                            "meta": {"x": edge}}, "meta.x")]
    for service, req, field in cases:
        got, message = code(c, service, req)
        assert got == "bad_request" and message.startswith(field), (service, message)
    assert len(c.call("demos/list")["demos"]) >= 0          # and every stored demo still reads
    for demo in c.call("demos/list")["demos"]:
        c.call("demos/get", {"id": demo["id"]})
