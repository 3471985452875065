"""Hostile or careless clients on the bus (issue 23): spoofed robot state, geometry that crashed the daemon, obstacles
refinement ignored, scene names that bricked a robot, and single requests with unbounded cost. Each test was a finding."""

import subprocess
import sys
import textwrap
import threading
import time

import msgpack
import numpy as np
import pytest

from daemon import codec
from daemon.client import RemoteError
from tests.test_record_execute import sim  # noqa: F401 - a daemon with a simulated panda at 100 Hz
from tests.test_safe_execution import DEFAULT, PANDA, Progress, ee, put, quintic, sphere


# ---- whose joint states count ----

def test_spoofed_joint_states_do_not_start_or_steer_an_execution(sim):
    d, c = sim
    put(d, DEFAULT)
    start = DEFAULT.copy()
    start[0] += 0.6                         # where the spoofer claims the robot is
    t, X, V = quintic(start, start + [0.3, 0, 0, 0, 0, 0, 0], 1.0, 51)
    names = d.simulators["panda"].joint_state()["names"]
    spoof = np.asarray(d.simulators["panda"].joint_state()["positions"], float)
    spoof[:7] = start
    done = threading.Event()

    def flood():                            # a client floods the robot's state key with the plan's start, 1 kHz
        while not done.is_set():
            c.bus.publish("motiond/robots/panda/joint_states",
                          msgpack.packb({"t": time.time(), "names": names, "positions": spoof.tolist()}))
            time.sleep(0.001)
    spoofer = threading.Thread(target=flood, daemon=True)
    spoofer.start()
    try:
        time.sleep(0.3)
        for _ in range(3):
            with pytest.raises(RemoteError) as e:
                c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                                   "target": "panda"})
            assert e.value.code == "unsafe" and e.value.payload["reason"] == "start_mismatch"
            assert "0.6" in e.value.message                 # measured where it really is
    finally:
        done.set()
        spoofer.join()
    info = c.call("info", {})
    foreign = {r["robot"]: r for r in info["joint_state_sources"]}["panda"]
    assert foreign["source"] == "simulator" and foreign["foreign"] > 50
    assert np.abs(d.simulators["panda"].state()["positions"][:7] - DEFAULT).max() < 1e-9


def test_commands_on_the_bus_do_not_move_a_simulated_robot(sim):
    d, c = sim
    put(d, DEFAULT)
    for key in ("motiond/robots/panda/command", "motiond/robots/**", "motiond/**"):
        c.bus.publish(key, msgpack.packb({"names": ["panda_joint1"], "positions": [DEFAULT[0] + 0.3]}))
    time.sleep(0.3)
    assert np.abs(d.simulators["panda"].state()["positions"][:7] - DEFAULT).max() < 1e-9
    # the executor's own commands still move it
    t, X, V = quintic(DEFAULT, DEFAULT + [0.2, 0, 0, 0, 0, 0, 0], 0.5, 26)
    progress = Progress(c)
    c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})
    assert progress.final(10)["state"] == "done"
    assert abs(d.simulators["panda"].state()["positions"][0] - X[-1, 0]) < 0.011


# ---- geometry that cannot crash the process ----

def test_a_nearly_flat_mesh_is_refused_not_a_crash():
    """Coplanar vertices but one, 1e-8 m off the plane, made coal's hull segfault the daemon. Run in a child process
    so that a crash fails this test instead of ending the test run."""
    code = textwrap.dedent('''
        import numpy as np
        from daemon.errors import BadRequest
        from daemon.safety import obstacle_geometry
        rng = np.random.default_rng(0)
        V = np.c_[rng.random((40, 2)), np.zeros(40)]
        V[7, 2] = 1e-8
        try:
            obstacle_geometry({"name": "sheet", "shape": "mesh", "vertices": V.tolist(),
                               "pose": {"position": [0.5, 0, 0.3]}}, 0)
            print("accepted")
        except BadRequest as e:
            print("refused:", e.message)
    ''')
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, (out.returncode, out.stderr[-500:])
    assert out.stdout.startswith("refused: obstacles[0].vertices") and "flat" in out.stdout, out.stdout



def test_no_mesh_can_crash_the_hull_code():
    """Degenerate meshes of every kind the thickness check lets through or refuses (collinear, duplicated,
    nearly flat at every scale, needles, huge and tiny) are each built or refused, never a crash: the hull is
    scipy's Qhull (it raises), not coal's (it segfaulted). A child process so a crash fails only this test."""
    code = textwrap.dedent('''
        import numpy as np
        from daemon.errors import BadRequest
        from daemon.safety import obstacle_geometry
        rng = np.random.default_rng(1)
        meshes = []
        for scale in (1e-3, 1.0, 100.0):
            for off in (0.0, 1e-12, 1e-8, 1e-5, 1e-4, 3e-4, 1e-2):
                V = np.c_[rng.random((30, 2)) * scale, np.zeros(30)]
                V[rng.integers(30), 2] = off
                meshes.append(V)
                meshes.append(np.repeat(V[:4], 5, axis=0) + off)            # duplicates
        meshes.append(np.outer(np.linspace(0, 1, 20), [1.0, 2.0, 3.0]))     # collinear
        meshes.append(np.zeros((10, 3)))                                    # one point
        meshes.append(np.c_[rng.random((50, 1)), 1e-3 * rng.random((50, 2))])  # a needle
        meshes.append(rng.normal(size=(5000, 3)) * 50.0)                    # big and many
        for _ in range(100):                                                # random small clouds
            meshes.append(rng.normal(size=(rng.integers(4, 9), 3)) * 10.0 ** rng.uniform(-4, 1))
        built = refused = 0
        for V in meshes:
            try:
                obstacle_geometry({"name": "m", "shape": "mesh", "vertices": V.tolist()}, 0)
                built += 1
            except BadRequest:
                refused += 1
        print(built, refused)
    ''')
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, (out.returncode, out.stderr[-500:])
    built, refused = map(int, out.stdout.split())
    assert built > 50 and refused > 10

# ---- refinement checks the client's obstacles ----

def test_refine_checks_the_request_obstacles(sim):
    d, c = sim
    panda = d.robots.get("panda")
    t, X, _ = quintic(DEFAULT, DEFAULT + [0.6, 0.3, 0, 0.3, 0, 0, 0], 1.0, 51)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [demo], "params": {"n_bases": 10}})["model"]["id"]
    plan = c.call("plan", {"model": model})
    from daemon.codec import as_array
    P = ee(panda, PANDA, as_array(plan["positions"], "p"))
    ball = sphere("ball", P[len(P) // 2], 0.05)
    first = c.call("refine/start", {"model": model, "rollouts": 4, "seed": 1, "request": {"obstacles": [ball]},
                                    "rewards": [{"term": "jerk"}]})
    cands = first["candidates"]
    assert cands and not any(k["safe"] for k in cands)
    assert all("ball" in k["check"]["obstacles"] for k in cands if k.get("check"))
    c.call("refine/tell", {"session": first["session"], "returns": [0.0] * len(cands)})
    c.call("refine/stop", {"session": first["session"]})


# ---- names in their own namespace ----

def test_a_scene_obstacle_named_like_a_robot_geometry_does_not_brick_the_robot(sim):
    d, c = sim
    put(d, DEFAULT)
    far = {"name": "panda_link0_0", "shape": "box", "size": [0.1, 0.1, 0.1],
           "pose": {"position": [5.0, 5.0, 5.0], "orientation": [0, 0, 0, 1]}}
    c.call("scene/add", {"obstacles": [far]})
    t, X, V = quintic(DEFAULT, DEFAULT + [0.2, 0, 0, 0, 0, 0, 0], 0.5, 26)
    traj = {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}
    rep = c.call("check", {"robot": "panda", "trajectory": traj})
    assert rep["ok"] and "panda_link0_0" in rep["obstacles"]
    near = dict(far, name="panda_hand_0", pose={"position": ee(d.robots.get("panda"), PANDA, X[-1])[0].tolist(),
                                                 "orientation": [0, 0, 0, 1]})
    rep = c.call("check", {"robot": "panda", "trajectory": traj, "obstacles": [near]})
    assert not rep["ok"] and any("panda_hand_0" in (x["a"], x["b"]) for x in rep["collisions"])
    c.call("scene/remove", {"names": ["panda_link0_0"]})


# ---- bounded work ----

def test_smoothing_that_would_make_millions_of_samples_is_refused_and_loses_nothing(sim):
    d, c = sim
    put(d, DEFAULT)
    session = c.call("record/start", {"robot": "panda", "input": "joint"})["session"]
    time.sleep(0.6)
    with pytest.raises(RemoteError) as e:                    # 1 ns: refused before the session is touched
        c.call("record/stop", {"session": session, "smoothing": {"method": "resample", "dt": 1e-9}})
    assert e.value.code == "bad_request" and e.value.message.startswith("smoothing.dt")
    # 2 µs over ~0.6 s would be ~300,000 samples: the raw recording is kept as the demo, and the reply says why
    out = c.call("record/stop", {"session": session, "smoothing": {"method": "resample", "dt": 2e-6,
                                                                   "trim": False}})["demo"]
    assert out["smoothing_refused"].startswith("smoothing.dt") and "at most 200000" in out["smoothing_refused"]
    demo = c.call("demos/get", {"id": out["id"]})
    assert 20 < demo["positions"]["shape"][0] < 200          # the raw 100 Hz samples


def test_joint_states_with_many_new_names_cannot_grow_the_daemon(sim):
    d, c = sim
    names = [f"j{i}" for i in range(100_000)]
    bad0 = d.executor.states.bad
    for k in range(3):
        # a put is dropped when the transport's queue is full (zenoh's default congestion control), as one of the
        # three 300 kB messages once was in the parallel suite: each is sent again until the daemon has counted it
        for _ in range(5):
            c.bus.publish("motiond/robots/ur5/joint_states", msgpack.packb({"names": names[k::3][:30_000],
                                                                           "positions": [0.0] * 30_000}))
            deadline = time.monotonic() + 3
            while d.executor.states.bad < bad0 + k + 1 and time.monotonic() < deadline:
                time.sleep(0.02)
            if d.executor.states.bad >= bad0 + k + 1:
                break
    for k in range(20):
        c.bus.publish("motiond/robots/ur5/joint_states", msgpack.packb({"names": names[k * 200:(k + 1) * 200],
                                                                       "positions": [0.0] * 200}))
    time.sleep(0.3)                             # the 20 small ones after them
    table = d.executor.states._latest.get("ur5", {})
    assert len(table) <= 256 and d.executor.states.bad >= bad0 + 3


def test_ik_of_unreachable_poses_is_bounded(sim):
    d, c = sim
    far = {"positions": [[3.0, 0.0, 0.5]] * 40, "orientations": [[0, 0, 0, 1.0]] * 40}
    out = c.call("ik", {"robot": "panda", "poses": far}, timeout=120)
    assert out["solved"] == 0
    # 40 unreachable poses × 30 restarts each: 1200 cold descents (~12 s); the request's budget is 300
    assert d.robots.ik("panda", None).restarts_used == 300
    with pytest.raises(RemoteError) as e:
        c.call("ik", {"robot": "panda", "poses": {"positions": [[0.3, 0, 0.5]] * 2001,
                                                  "orientations": [[0, 0, 0, 1.0]] * 2001}})
    assert e.value.code == "bad_request" and e.value.message.startswith("poses:")


def test_one_joints_publisher_cannot_keep_a_dead_bridges_robot_fresh(sim):
    """A bridged robot (ur5: no simulator here): its bridge dies mid-execution, and another node keeps publishing
    one joint (and empty messages) at 50 Hz. Every commanded joint must be fresh, so the execution stops as stale."""
    d, c = sim
    ur5 = d.robots.get("ur5")
    names = ur5.joint_names
    q = {"v": ur5.default_values().tolist()}
    alive = threading.Event()
    alive.set()

    def on_command(p, k):
        m = msgpack.unpackb(p)
        if "positions" in m:
            q["v"] = list(m["positions"])
    c.bus.subscribe("motiond/robots/ur5/command", on_command)
    stop = threading.Event()

    def bridge():                           # an echo bridge at 100 Hz, until it dies
        while not stop.is_set():
            if alive.is_set():
                c.bus.publish("motiond/robots/ur5/joint_states",
                              msgpack.packb({"t": time.time(), "names": names, "positions": q["v"]}))
            else:                           # ... and somebody else's node, publishing one joint or nothing
                c.bus.publish("motiond/robots/ur5/joint_states",
                              msgpack.packb({"t": time.time(), "names": names[:1], "positions": q["v"][:1]}))
                c.bus.publish("motiond/robots/ur5/joint_states",
                              msgpack.packb({"t": time.time(), "names": [], "positions": []}))
            time.sleep(0.01 if alive.is_set() else 0.02)
    th = threading.Thread(target=bridge, daemon=True)
    th.start()
    try:
        time.sleep(0.3)
        q0 = np.array(q["v"])
        t, X, V = quintic(q0, q0 + np.r_[0.4, np.zeros(len(names) - 1)], 1.5, 76)
        progress = Progress(c)
        c.call("execute", {"plan": {"joint_names": names, "t": t, "positions": X, "velocities": V}, "target": "ur5"})
        time.sleep(0.4)
        alive.clear()                       # the bridge dies
        final = progress.final(10)
        assert final["state"] == "aborted" and "went stale" in final["reason"], final
    finally:
        stop.set()
        th.join()



@pytest.mark.parametrize("spoof", ["none", "before", "during"])
def test_a_second_publisher_on_a_bridged_robots_state_is_detected(sim, spoof):
    """A bridged robot (ur5) and a second session publishing on its state key the plan's start, 0.6 rad away:
    its states jump between the two further than the robot can move, so execute is refused (conflicting_states)
    or the running execution stops; the honest bridge alone (0.1 mrad noise) runs to done."""
    d, c = sim
    ur5 = d.robots.get("ur5")
    names = ur5.joint_names
    q = {"v": ur5.default_values().tolist()}
    rng = np.random.default_rng(0)

    def on_command(p, k):
        m = msgpack.unpackb(p)
        if "positions" in m:
            q["v"] = list(m["positions"])
    c.bus.subscribe("motiond/robots/ur5/command", on_command)
    stop, spoofing = threading.Event(), threading.Event()
    if spoof == "before":
        spoofing.set()
    claim = (np.array(q["v"]) + np.r_[0.6, np.zeros(len(names) - 1)]).tolist()

    def publish():
        while not stop.is_set():
            noisy = (np.array(q["v"]) + rng.normal(0, 1e-4, len(names))).tolist()
            c.bus.publish("motiond/robots/ur5/joint_states",
                          msgpack.packb({"t": time.time(), "names": names, "positions": noisy}))
            if spoofing.is_set():
                c.bus.publish("motiond/robots/ur5/joint_states",
                              msgpack.packb({"t": time.time(), "names": names, "positions": claim}))
            time.sleep(0.01)
    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        time.sleep(0.4)
        q0 = np.array(ur5.default_values())
        t, X, V = quintic(q0, q0 + np.r_[0.4, np.zeros(len(names) - 1)], 1.5, 76)
        plan = {"joint_names": names, "t": t, "positions": X, "velocities": V}
        if spoof == "before":
            with pytest.raises(RemoteError) as e:
                c.call("execute", {"plan": plan, "target": "ur5"})
            assert e.value.code == "unsafe" and "jumped" in e.value.message, e.value.message
            src = {s["robot"]: s for s in c.call("info")["joint_state_sources"]}
            assert src["ur5"]["conflicts"] > 0
            return
        progress = Progress(c)
        c.call("execute", {"plan": plan, "target": "ur5"})
        if spoof == "during":
            time.sleep(0.4)
            spoofing.set()
            final = progress.final(10)
            assert final["state"] == "aborted" and "jumped" in final["reason"], final
        else:
            assert progress.final(10)["state"] == "done"
    finally:
        stop.set()
        th.join()

# ---- strict requests (issue 24) ----

@pytest.mark.parametrize("service,req,field,near", [
    ("plan", {"goal_tolerence": 0.01}, "goal_tolerence", "goal_tolerance"),
    ("learn", {"learner": "dmp", "demos": ["d-00000000"], "activte": False}, "activte", "activate"),
    ("check", {"robot": "panda", "trajectory": {"joint_names": ["panda_joint1"], "t": [0.0], "positions": [[0.0]]},
               "chek": True}, "chek", None),
    ("check", {"robot": "panda", "trajectory": {"joint_names": ["panda_joint1"], "t": [0.0], "positions": [[0.0]]},
               "obstacles": [{"name": "b", "shape": "sphere", "size": [0.1], "fram": "world",
                              "pose": {"position": [1, 1, 1], "orientation": [0, 0, 0, 1]}}]},
     "obstacles[0].fram", "frame"),
])
def test_a_misspelled_field_is_refused_naming_it_and_the_nearest_known_one(sim, service, req, field, near):
    d, c = sim
    with pytest.raises(RemoteError) as e:
        c.call(service, req)
    assert e.value.code == "bad_request" and e.value.message.startswith(f"{field}: unknown field"), e.value.message
    if near:
        assert f"did you mean {near!r}" in e.value.message


def test_refinement_sessions_are_bounded_in_size_and_expire(sim, monkeypatch):
    d, c = sim
    t, X, _ = quintic(DEFAULT, DEFAULT + [0.3, 0, 0, 0, 0, 0, 0], 1.0, 51)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [demo], "params": {"n_bases": 10}})["model"]["id"]
    task = {"model": model, "rewards": [{"term": "jerk"}]}
    # 64 candidates of a 60 s plan at 1 ms were a 161 MB reply each
    with pytest.raises(RemoteError) as e:
        c.call("refine/start", {**task, "rollouts": 64, "request": {"duration": 60.0, "dt": 0.001}}, timeout=60)
    assert e.value.code == "bad_request" and e.value.message.startswith("rollouts:")
    # issue 40: a session kept every candidate's plan (three arrays) and model between requests, ~48 MB at the
    # largest reply; it now keeps θ until the client tells (the reply held the plans)
    big = c.call("refine/start", {**task, "rollouts": 8, "request": {"duration": 10.0, "dt": 0.002}}, timeout=60)
    session = d.services._refining[big["session"]]
    sent = sum(np.asarray(codec.decode_arrays(cand["plan"])["positions"]).nbytes * 3 for cand in big["candidates"])
    # what stays: the movement refined (its positions, the reward's reference) and the θ
    assert session.held_bytes() <= session.reference.nbytes + 65536 and session.held_bytes() < 0.05 * sent, \
        (session.held_bytes(), sent)
    after = c.call("refine/tell", {"session": big["session"], "returns": [1.0] * 8}, timeout=60)
    assert after["episodes"] == 8 and len(after["candidates"]) == 8
    c.call("refine/stop", {"session": big["session"]}, timeout=60)
    import daemon.refine as refine
    monkeypatch.setattr(refine, "SESSION_IDLE_S", 0.5)
    sid = c.call("refine/start", {**task, "rollouts": 2})["session"]
    time.sleep(0.8)                          # nobody told it anything: it is closed, its memory released
    with pytest.raises(RemoteError) as e:
        c.call("refine/tell", {"session": sid, "returns": [1.0, 1.0]})
    assert e.value.code == "not_found" and "idle" in e.value.message


def test_poisoned_samples_cannot_destroy_or_shrink_a_recording(sim):
    """One sample with duplicate names, one with only unknown names (both stamped earliest) made record/stop answer
    bad_request and delete the recording; one naming only joint 1 shrank the demo to one joint."""
    d, c = sim
    put(d, DEFAULT)
    session = c.call("record/start", {"robot": "panda", "input": "joint"})["session"]
    time.sleep(0.3)
    early = time.time() - 100
    for names in (["panda_joint1", "panda_joint1"], ["nobody"], ["panda_joint1"]):
        c.bus.publish("motiond/robots/panda/joint_states",
                      msgpack.packb({"t": early, "names": names, "positions": [0.0] * len(names)}))
    time.sleep(0.3)
    out = c.call("record/stop", {"session": session, "smoothing": "none"})["demo"]
    assert out["rejected"] == 2
    demo = c.call("demos/get", {"id": out["id"]})
    assert demo["joint_names"][:7] == PANDA and len(demo["joint_names"]) == 8


# ---- imported models validated whole ----

def mutations(data: dict):
    """Crafted variants of a DMP's exported data, of the kinds that reached plan and refine/start as internal
    replies: duplicate joints, wrong lengths, extra columns, 3-D arrays, NaN/inf/zero scalars."""
    from daemon.codec import decode_arrays
    d = decode_arrays(data)
    n = len(d["joint_names"])
    yield "duplicate joint_names", {**d, "joint_names": [d["joint_names"][0]] * n}
    for key in ("y0", "goal"):
        yield f"empty {key}", {**d, key: np.zeros(0)}
        yield f"{key} with an extra value", {**d, key: np.r_[d[key], 0.0]}
    yield "3-D weights", {**d, "weights": np.asarray(d["weights"])[None]}
    for key in ("tau", "K", "alpha_s"):
        for bad in (float("nan"), float("inf"), 0.0, -1.0, 1e308):
            yield f"{key} = {bad}", {**d, key: bad}
    yield "weights with a NaN", {**d, "weights": np.where(np.arange(np.size(d["weights"])).reshape(
        np.shape(d["weights"])) == 3, np.nan, d["weights"])}


def test_crafted_imported_models_are_refused_or_plan_never_internal(sim):
    d, c = sim
    t, X, _ = quintic(DEFAULT, DEFAULT + [0.3, 0.2, 0, 0.2, 0, 0, 0], 1.0, 51)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [demo], "params": {"n_bases": 8}})["model"]["id"]
    exported = c.call("models/get", {"id": model})
    summary = {k: v for k, v in exported.items() if k != "data"}
    outcomes = {}
    for what, data in mutations(exported["data"]):
        try:
            put = c.call("models/put", {"model": summary, "data": data})
        except RemoteError as e:
            assert e.code == "bad_request", (what, e.code, e.message)
            outcomes[what] = "refused"
            continue
        mid = put["model"]["id"]
        for service, req in (("plan", {"model": mid}),
                             ("refine/start", {"model": mid, "rollouts": 2, "rewards": [{"term": "jerk"}]})):
            try:
                c.call(service, req)
            except RemoteError as e:
                assert e.code != "internal", (what, service, e.message)
        outcomes[what] = "accepted"
    assert outcomes["duplicate joint_names"] == "refused" and outcomes["tau = nan"] == "refused"
    assert list(outcomes.values()).count("refused") >= 15, outcomes


# ---- JSON edge cases and the validator's cost (issue 27) ----

def _json(c, service, text):
    replies = c.bus.get("motiond/" + service, text.encode(), timeout=30, json=True)
    assert len(replies) == 1
    ok, payload = replies[0]
    import json
    return ok, json.loads(payload)


@pytest.mark.parametrize("service, text, field", [
    ("plans/list", '{"limit": 123456789012345678901234567890}', "limit"),   # beyond 64 bits: was OverflowError
    ("demos/list", '{"label": "\\ud800"}', "label"),                         # a lone surrogate: UnicodeEncodeError
    ("demos/list", '{"label": ' + "[" * 1500 + "]" * 1500 + "}", "payload"),  # deep nesting: RecursionError
])
def test_json_edge_cases_are_bad_requests_naming_the_field(sim, service, text, field):
    d, c = sim
    ok, reply = _json(c, service, text)
    assert not ok and reply["code"] == "bad_request" and reply["message"].startswith(field), reply


def test_a_msgpack_extension_type_is_refused_naming_the_field(sim):
    d, c = sim
    demo = {"joint_names": ["a"], "t": [0.0, 1.0], "positions": [[0.0], [1.0]], "meta": {"when": msgpack.Timestamp(1, 0)}}
    with pytest.raises(RemoteError, match=r"^bad_request: meta.when: a msgpack Timestamp"):
        c.call("demos/add", demo)        # stored, it was a demo no JSON client could ever be sent


def test_validation_stops_at_the_first_wrong_item(sim):
    """A 1 MB plan request of a million wrong via points cost 37 s of schema validation (every item checked, and
    SIGTERM waited for it); the first wrong item, or the list's length, ends it."""
    d, c = sim
    for via in ([0] * 1_000_000, [{"t": 0.5, "positions": "x"}] * 200_000):
        t0 = time.monotonic()
        with pytest.raises(RemoteError, match=r"^bad_request: via_points"):
            c.call("plan", {"model": "m-none", "via_points": via}, timeout=60)
        assert time.monotonic() - t0 < 10


def test_named_plans_count_against_a_quota(tmp_path):
    """Named plans are kept for good; a viewer may plan: past ``[plans] named_max`` a named plan is refused
    (too_large, naming the field and the way out) and an unnamed one still works."""
    from daemon.client import Client
    from tests.conftest import start_daemon
    d, ep = start_daemon(tmp_path / "data", plans={"named_max": 3})
    try:
        with Client([ep], timeout=20) as c:
            t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 1.0, 51)
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
            model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
            kept = [c.call("plan", {"model": model, "name": f"keep-{i}"})["id"] for i in range(3)]
            with pytest.raises(RemoteError, match=r"^too_large: name: 3 named plans .* quota is 3"):
                c.call("plan", {"model": model, "name": "one-too-many"})
            assert c.call("plan", {"model": model})["id"]                  # unnamed plans are pruned, not counted
            c.call("plans/delete", {"id": kept[0]})
            assert c.call("plan", {"model": model, "name": "one-too-many"})["id"]
    finally:
        d.stop()


def test_sessions_belong_to_whoever_opened_them(sim, monkeypatch):
    """Any client could evict another's refinement session by opening 16 more, and tell/stop it with the id the
    events broadcast; every recording cost a thread (1,000 recordings: 1,048 threads, then `internal`)."""
    import daemon.recorder as recorder
    import daemon.refine as refine
    d, c = sim
    events = []
    c.bus.subscribe("motiond/events", lambda b, k: events.append(msgpack.unpackb(b)))
    t, X, _ = quintic(DEFAULT, DEFAULT + [0.3, 0, 0, 0, 0, 0, 0], 1.0, 51)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [demo], "params": {"n_bases": 10}})["model"]["id"]
    task = {"model": model, "rewards": [{"term": "jerk"}], "rollouts": 2}
    monkeypatch.setattr(refine, "MAX_SESSIONS", 3)
    mine = c.call("refine/start", task)["session"]
    others = [c.call("refine/start", task)["session"] for _ in range(2)]
    with pytest.raises(RemoteError, match=r"^conflict: session: 3 refinement sessions are open"):
        c.call("refine/start", task)                      # refused: nobody's session is evicted
    assert c.call("refine/tell", {"session": mine, "returns": [1.0, 2.0]})["session"] == mine
    time.sleep(0.3)
    said = {e.get("session") for e in events if e.get("session")}
    assert said and all(len(s) == 10 for s in said) and mine not in said   # events name a public prefix only
    with pytest.raises(RemoteError) as e:                  # which is not the session
        c.call("refine/stop", {"session": mine[:10]})
    assert e.value.code == "not_found"
    assert len(mine) >= 32                                 # ~124 secret bits: not guessable
    for sid in others:
        c.call("refine/tell", {"session": sid, "returns": [1.0, 2.0]})
    for sid in [mine] + others:
        c.call("refine/stop", {"session": sid})
    # recordings: no thread each, and a cap with a clear refusal
    monkeypatch.setattr(recorder, "MAX_RECORDINGS", 40)
    threads = threading.active_count()
    opened = [c.call("record/start", {"robot": "panda", "input": "pose", "source": f"s{i}"})["session"]
              for i in range(40)]
    assert threading.active_count() - threads < 5
    with pytest.raises(RemoteError, match=r"^conflict: input: 40 recordings are open"):
        c.call("record/start", {"robot": "panda", "input": "pose", "source": "one-more"})
    for sid in opened:
        c.call("record/cancel", {"session": sid})


def test_an_execute_whose_client_gave_up_is_not_started(tmp_path):
    """All heavy workers busy: an execute whose client had timed out still started 23.7 s after it was sent.
    The client's timeout travels in the selector (``?timeout=``); work queued past it is not started."""
    from daemon.client import Client, NoReply
    from tests.conftest import start_daemon
    # check on the execute's one worker: the viewer's role (whose check runs on threads of its own) is only info
    d, ep = start_daemon(tmp_path / "data", workers=1, simulate=["panda"], limits={"viewer": {"services": ["info"]}})
    try:
        with Client([ep], timeout=30) as c:
            put(d, DEFAULT)
            t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 1.0, 51)
            demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
            model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
            # a check holds the one worker until this test lets it go (it burned 5 CPU-s on a 300,001-point
            # trajectory inside a ball to be slow enough, and a faster machine would have made it too short)
            release, real_check = threading.Event(), d.check_trajectory

            def held_check(*a, **kw):
                release.wait(30)
                return real_check(*a, **kw)
            d.check_trajectory = held_check
            busy = threading.Thread(target=lambda: c.call("check", {
                "robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X}}, timeout=60),
                daemon=True)
            busy.start()
            time.sleep(0.5)
            before = np.array(d.simulators["panda"].joint_state()["positions"][:7])
            with pytest.raises(NoReply):
                c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X}, "target": "panda"},
                       timeout=1.0)
            assert busy.is_alive(), "the check ended before the execute's client gave up: nothing was queued"
            release.set()
            busy.join(30)
            d.check_trajectory = real_check
            time.sleep(1.5)                   # it would have run by now
            after = np.array(d.simulators["panda"].joint_state()["positions"][:7])
            assert np.abs(after - before).max() < 1e-6, "an execute nobody waited for moved the robot"
            assert c.call("info")["protocol"] == 1
    finally:
        d.stop()


def test_an_idle_recording_expires_and_keeps_what_it_holds(sim, monkeypatch):
    """A recording nobody stops held its subscription and buffer for good; idle past RECORDING_IDLE_S it ends,
    and what it received becomes an incomplete demo (never lost)."""
    import daemon.recorder as recorder
    d, c = sim
    events = []
    c.bus.subscribe("motiond/events", lambda b, k: events.append(msgpack.unpackb(b)))
    monkeypatch.setattr(recorder, "RECORDING_IDLE_S", 0.6)
    session = c.call("record/start", {"robot": "panda", "input": "pose", "source": "pen"})["session"]
    for i in range(5):
        c.bus.publish("motiond/inputs/pen/pose", msgpack.packb({"t": time.time(), "position": [0.4, 0.1 * i, 0.4],
                                                                "orientation": [1.0, 0.0, 0.0, 0.0]}))
        time.sleep(0.02)
    deadline = time.time() + 5
    while time.time() < deadline and not any(e.get("event") == "recording_expired" for e in events):
        time.sleep(0.1)
    expired = [e for e in events if e.get("event") == "recording_expired"]
    assert expired and expired[0]["session"] == session[:10]
    with pytest.raises(RemoteError) as e:
        c.call("record/stop", {"session": session})
    assert e.value.code == "not_found"
    assert expired[0]["demo"] and c.call("demos/get", {"id": expired[0]["demo"]})["incomplete"]


def test_long_requests_cannot_starve_plan_scene_and_execute(sim):
    """Four refines (episodes 5000) made plan, scene/add and execute time out for 10 s: long work has its own
    threads and a bounded queue, and what does not fit is refused at once (conflict busy), never queued for
    minutes."""
    d, c = sim
    from daemon.client import Client
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 1.0, 51)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    ep = d.cfg.listen
    outcomes = []

    clients = [Client(ep, timeout=60) for _ in range(12)]     # sessions open first: the twelve are sent at once
    go = threading.Barrier(12)

    def refine(cc):
        go.wait()
        try:
            outcomes.append(cc.call("refine", {"model": model, "rewards": [{"term": "effort"}],
                                               "episodes": 5000, "max_seconds": 1})["stopped"])
        except RemoteError as e:
            outcomes.append(e.code)
        finally:
            cc.close()
    refines = [threading.Thread(target=refine, args=(cc,), daemon=True) for cc in clients]
    for th in refines:
        th.start()
    time.sleep(1.0)
    took = {}
    for service, req in (("plan", {"model": model}), ("scene/add", {"obstacles": [sphere("far", [5, 5, 5], 0.01)]}),
                         ("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X}}),
                         ("scene/remove", {"names": ["far"]})):
        t0 = time.monotonic()
        c.call(service, req, timeout=10)
        took[service] = time.monotonic() - t0
    assert max(took.values()) < 3.0, took                 # answered while the long pool is full
    for th in refines:
        th.join(60)
    # one service holds at most half of the 10 long slots (2 running + 8 queued): 5 refines in, 7 refused at once
    assert outcomes.count("conflict") == 7, outcomes
    assert set(outcomes) <= {"max_seconds", "conflict", "episodes"}


def test_a_viewers_ik_flood_leaves_the_operators_learn_and_record_stop_their_slots(sim):
    """Issue 40: ten concurrent viewer ik requests of 2,000 unreachable poses filled the long-request pool (p50
    18.7 s) and the operator's learn and record/stop were refused at once as busy. ik now holds at most half of
    the long slots, and teaching (learn, record/stop, models/update) has a thread and queue of its own: the
    operator's learn is answered while the flood runs, and the ik beyond its share is refused naming it."""
    d, c = sim
    from daemon.client import Client
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 1.0, 51)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    far = {"positions": [[5.0, 0, 0]] * 2000, "orientations": [[1.0, 0, 0, 0]] * 2000}
    outcomes, messages = [], []
    clients = [Client(d.cfg.listen, timeout=120) for _ in range(10)]
    go = threading.Barrier(10)

    def flood(cc):
        go.wait()
        try:
            cc.call("ik", {"robot": "panda", "poses": far})
            outcomes.append("ok")
        except RemoteError as e:
            outcomes.append(e.code)
            messages.append(e.message)
        finally:
            cc.close()
    threads = [threading.Thread(target=flood, args=(cc,), daemon=True) for cc in clients]
    for th in threads:
        th.start()
    time.sleep(1.0)
    learned = c.call("learn", {"learner": "dmp", "demos": [demo]}, timeout=60)      # not refused, not queued
    assert learned["model"]["id"]
    session = c.call("record/start", {"robot": "panda", "input": "joint"})["session"]
    time.sleep(0.3)
    stopped = c.call("record/stop", {"session": session}, timeout=60)
    assert stopped["demo"], stopped
    for th in threads:
        th.join(120)
    assert outcomes.count("conflict") == 5 and outcomes.count("ok") == 5, outcomes
    assert all("ik holds its share" in m or "motiond/ik holds its share" in m for m in messages), messages


def test_a_small_service_refuses_a_payload_of_millions_of_tiny_maps_at_once_and_the_motion_goes_on(sim):
    """Issue 40: a viewer's ``info`` with 2 MB of two million empty maps took 5 s to decode and validate, and
    aborted the operator's running execution 3 of 3 times ("joint states went stale"). A service whose request
    holds no bulk data refuses it as too_large before decoding; the execution ends done."""
    d, c = sim
    put(d, DEFAULT)
    t, X, V = quintic(DEFAULT, DEFAULT + [0.6, 0, 0, 0, 0, 0, 0], 1.5, 76)
    progress = Progress(c)
    c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})
    payload = msgpack.packb({"x": [{}] * 2_000_000})
    took = []
    for _ in range(3):
        t0 = time.perf_counter()
        (ok, reply), = c.raw("info", payload)
        took.append(time.perf_counter() - t0)
        err = msgpack.unpackb(reply)
        assert not ok and err["code"] == "too_large" and "info takes at most 65536" in err["message"], err
    assert min(took) < 0.05, took
    final = progress.final(10)
    assert final["state"] == "done", final
    assert c.call("info")["name"]                          # and a small info is answered as ever


def test_request_work_that_holds_the_process_up_does_not_look_like_a_silent_robot(sim):
    """Issue 40: a viewer's allowed request aborted the operator's execution 3 of 3 times ("joint states went
    stale"): request work held the interpreter (a C call keeps the GIL), the watch woke to a state hundreds of
    milliseconds old and blamed the robot. The watch now judges on its own clock too: a hold-up of the loop itself
    is this daemon's silence. Two hold-ups of 0.3 s or more during a 1.5 s execution: it ends done."""
    d, c = sim
    put(d, DEFAULT)
    n = 2_500_000
    for _ in range(3):                                   # sized on this machine: a hold-up of at least 0.2 s
        blob = msgpack.packb([{}] * n)
        t0 = time.perf_counter()
        msgpack.unpackb(blob)
        hold = time.perf_counter() - t0                 # one C call holding the GIL for this long
        if hold > 0.2:
            break
        n = int(n * 0.25 / max(hold, 0.01))
    t, X, V = quintic(DEFAULT, DEFAULT + [0.6, 0, 0, 0, 0, 0, 0], 1.5, 76)
    progress = Progress(c)
    c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})

    def hog():
        for _ in range(2):
            time.sleep(0.3)
            msgpack.unpackb(blob)
    th = threading.Thread(target=hog)
    th.start()
    final = progress.final(15)
    th.join()
    assert hold > 0.15, hold                              # really longer than execution.stale_after (0.1 s)
    assert final["state"] == "done", final.get("reason")


def test_an_execution_under_a_viewers_heaviest_allowed_requests_ends_done(sim):
    """Issue 40: a viewer allowed only read, plan and check services aborted the operator's execution 3 of 3
    times. Here three viewer clients loop over the heaviest of those while a 3 s reach runs — plans integrated
    step by step (coupling) among obstacles, checks of a 3,000-point sweep among 200 boxes, ik of 2,000
    unreachable poses — and the execution ends done, its watch never tripped (the command stream's timing under
    this load is the starvation bench's: p99 65 ms, not isolated yet)."""
    d, c = sim
    from daemon.client import Client
    put(d, DEFAULT)
    t, X, V = quintic(DEFAULT, DEFAULT + [0.6, 0.2, 0, 0.3, 0, 0, 0], 3.0, 151)
    demo = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    ts = np.linspace(0, 6, 3000)
    sweep = {"joint_names": PANDA, "t": ts, "positions": DEFAULT + np.outer(np.sin(ts), [0.3, 0.2, 0, 0.2, 0, 0, 0])}
    boxes = [sphere(f"b{i}", [0.6 + 0.01 * (i % 10), -0.5 + 0.05 * (i // 10), 0.1], 0.01) for i in range(200)]
    far = {"positions": [[5.0, 0, 0]] * 2000, "orientations": [[1.0, 0, 0, 0]] * 2000}
    work = [("plan", {"model": model, "obstacles": [sphere("ball", [0.5, 0.0, 0.4], 0.05)], "coupling": True,
                      "dt": 0.005}),
            ("check", {"robot": "panda", "trajectory": sweep, "obstacles": boxes}),
            ("ik", {"robot": "panda", "poses": far})]
    stop, answered = threading.Event(), []

    def viewer(service, req):
        with Client(d.cfg.listen, timeout=60) as cc:
            while not stop.is_set():
                try:
                    cc.call(service, req)
                    answered.append(service)
                except RemoteError as e:
                    answered.append(e.code)
    threads = [threading.Thread(target=viewer, args=w, daemon=True) for w in work]
    for th in threads:
        th.start()
    time.sleep(0.5)
    progress = Progress(c)
    c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})
    final = progress.final(30)
    stop.set()
    for th in threads:
        th.join(60)
    assert final["state"] == "done", final.get("reason")
    assert {"plan", "check", "ik"} <= set(answered), answered        # the load really ran beside it
