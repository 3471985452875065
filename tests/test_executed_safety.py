"""Safe as executed, not only as planned: the motion the robot really follows is the one that is checked.

Each test here was a finding of an outside review (issue 21): limits crossed between points, start and end
velocities assumed, exact velocities refused, disabled self-collision pairs that collide, a race between
``scene/add`` and ``execute``, tracking bounded in joint space only, and ``done`` without arrival."""

import numpy as np
import pytest

from daemon.safety import Gate
from plugins.robots import preset_factory

DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])


@pytest.fixture(scope="module")
def panda():
    return preset_factory("panda")("panda", {})


@pytest.fixture(scope="module")
def gate(panda):
    return Gate(panda)


def arm(panda):
    return panda.joint_names[:7]


# ---- limits between points ----

@pytest.mark.parametrize("dt", [0.5, 1.0])
def test_a_hermite_segment_that_overshoots_a_position_limit_between_points_fails(panda, gate, dt):
    hi = panda.by_name["panda_joint1"].upper
    t = np.array([0.0, dt, 2 * dt])
    X = np.tile(DEFAULT, (3, 1))
    X[:, 0] = [hi - 0.2, hi - 1e-3, hi - 0.2]          # every point inside the limit ...
    V = np.zeros_like(X)
    V[1, 0] = 0.15                                      # ... the curve through them is not
    s = np.linspace(0, 1, 2001)
    # the second segment leaves the point near the limit still moving up
    peak = max((2 * s**3 - 3 * s**2 + 1) * X[1, 0] + (s**3 - 2 * s**2 + s) * dt * V[1, 0]
               + (-2 * s**3 + 3 * s**2) * X[2, 0])
    assert peak > hi                                    # the followed motion really crosses it
    rep = gate.check(arm(panda), t, X, V)
    assert not rep["ok"] and rep["first_failure"]["kind"] == "position"
    v = rep["limit_violations"][0]
    assert v["between"] and v["joint"] == "panda_joint1" and v["index"] == 1
    assert v["value"] == pytest.approx(peak, abs=1e-6) and v["limit"] == pytest.approx(hi)


# ---- start and end velocities ----

def test_a_plan_that_starts_and_ends_moving_fails_its_acceleration_limits(panda, gate):
    t = np.linspace(0, 1, 41)
    X = np.tile(DEFAULT, (41, 1))
    X[:, 0] = 2 * t - 1.0
    V = np.zeros_like(X)
    V[:, 0] = 2.0                                       # consistent with the positions, but from rest ...
    rep = gate.check(arm(panda), t, X, V)
    kinds = {(v["kind"], v["index"]) for v in rep["limit_violations"]}
    assert not rep["ok"] and ("acceleration", 0) in kinds and ("acceleration", 40) in kinds   # ... and to rest
    # the robot really moving at the plan's start velocity: the start is fine, the end is not
    rep = gate.check(arm(panda), t, X, V, start_velocity=V[0])
    assert {v["index"] for v in rep["limit_violations"]} == {40}


def test_a_linear_plan_that_ends_at_full_speed_fails(panda, gate):
    # eases in within the limits, then ends at 1.5 rad/s: the robot would have to stop instantly
    t = np.linspace(0, 2, 201)
    v = np.minimum(t, 1.5)
    X = np.tile(DEFAULT, (201, 1))
    X[:, 0] = -1.5 + np.concatenate([[0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    rep = gate.check(arm(panda), t, X)
    assert not rep["ok"]
    assert [(v["kind"], v["index"]) for v in rep["limit_violations"]] == [("acceleration", 200)]
    # the same motion ending at rest passes
    v = np.minimum(np.minimum(t, 1.5), 2 - t)
    X[:, 0] = -1.5 + np.concatenate([[0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    assert gate.check(arm(panda), t, X)["ok"]


# ---- velocity consistency judged against physics, not np.gradient ----

@pytest.mark.parametrize("dt", [0.1, 0.2, 0.3])
def test_exact_velocities_at_a_coarse_time_step_are_not_refused(panda, gate, dt):
    t = np.arange(0, 3 + 1e-9, dt)
    w = 2 * np.pi / 3
    X = np.tile(DEFAULT, (len(t), 1))
    V = np.zeros_like(X)
    X[:, 0], V[:, 0] = 0.6 * np.sin(w * t / 2) ** 2, 0.6 * w / 2 * np.sin(w * t)
    X[:, 1], V[:, 1] = DEFAULT[1] + 0.4 * np.sin(w * t) ** 2, 0.4 * w * np.sin(2 * w * t)
    rep = gate.check(arm(panda), t, X, V)
    assert rep["ok"], rep["limit_violations"][:3]
    # a lie is still caught: 1 rad/s more than joint 2 really moves, where its limit of 7.5 rad/s² allows
    # at most 7.5 · dt / 2 (+ the tolerance) of difference from the chords
    lie = V.copy()
    lie[:, 1] += 1.0 + 7.5 * dt / 2
    rep = gate.check(arm(panda), t, X, lie)
    assert any(v["kind"] == "velocity_mismatch" and v["joint"] == "panda_joint2" for v in rep["limit_violations"])


# ---- self-collision pairs verified, not trusted ----

def mesh_collision(panda, a_link, b_link, seed=1, tries=4000):
    """A configuration in which the two links' *meshes* collide, found with a model of our own (pinocchio's
    URDF parser on the meshes, not the gate's hulls or pairs)."""
    import pinocchio as pin
    model, geom = pin.buildModelsFromUrdf(str(panda.urdf), package_dirs=panda.package_dirs, mimic=True,
                                          geometry_types=pin.GeometryType.COLLISION)
    ids = [next(i for i, g in enumerate(geom.geometryObjects) if model.frames[g.parentFrame].name == link)
           for link in (a_link, b_link)]
    geom.addCollisionPair(pin.CollisionPair(*ids))
    gd, data = pin.GeometryData(geom), model.createData()
    rng = np.random.default_rng(seed)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    for _ in range(tries):
        q = lo + rng.random(model.nq) * (hi - lo)
        if pin.computeCollisions(model, data, geom, gd, q, True):
            return q
    raise AssertionError(f"no configuration with {a_link}–{b_link} in collision")


@pytest.mark.parametrize("a_link,b_link", [("panda_link5", "panda_hand"), ("panda_link5", "panda_link7")])
def test_srdf_default_pairs_that_really_collide_are_checked(daemon, client, a_link, b_link):
    robot = daemon.robots.get("panda")
    desc = client.call("robots/panda/describe", {"detail": True})
    verdicts = {frozenset((p["a"].rsplit("_", 1)[0], p["b"].rsplit("_", 1)[0])): p for p in desc["self_collision"]}
    v = verdicts[frozenset((a_link, b_link))]
    assert v["reason"] == "enabled (srdf: Default)" and v["hits"] > 50
    assert verdicts[frozenset(("panda_link4", "panda_link5"))]["reason"].startswith("adjacent")
    q = mesh_collision(robot, a_link, b_link)
    x = robot.from_q(q[None, :], robot.joint_names[:7])[0]
    t = np.array([0.0, 0.5])
    rep = client.call("check", {"robot": "panda", "trajectory": {"joint_names": robot.joint_names[:7], "t": t,
                                                                  "positions": np.stack([x, x])}})
    assert not rep["ok"]
    hit = {(c["a"].rsplit("_", 1)[0], c["b"].rsplit("_", 1)[0]) for c in rep["collisions"]}
    assert (a_link, b_link) in hit or (b_link, a_link) in hit


# ---- over Zenoh, on the kinematic simulator, judged on the states it published ----

from tests.test_record_execute import sim  # noqa: E402,F401 - a daemon with a simulated panda at 100 Hz
from tests.test_safe_execution import PANDA, Progress, StateLog, ee, put, quintic, sphere  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import msgpack  # noqa: E402

from daemon.client import RemoteError  # noqa: E402


def on_path_distance(Q, X, n=40):
    """Largest distance [rad] of the measured configurations Q from the densely sampled linear path through X."""
    s = np.linspace(0, 1, n)[:, None, None]
    dense = (X[:-1][None] * (1 - s) + X[1:][None] * s).reshape(-1, X.shape[1])
    return max(np.abs(dense - q).max(axis=1).min() for q in Q)


def test_an_obstacle_added_while_execute_is_checking_is_never_driven_into(sim):
    d, c = sim
    panda = d.robots.get("panda")
    t, X, V = quintic(DEFAULT, DEFAULT + [0.8, 0, 0, 0, 0, 0, 0], 1.0, 51)
    ball = sphere("ball", ee(panda, PANDA, X[30])[0], 0.05)
    put(d, DEFAULT)
    original, added = d.check_trajectory, threading.Event()

    def racing(*a, **kw):                   # a second client's scene/add lands while execute is being checked
        report = original(*a, **kw)
        if not added.is_set():
            added.set()
            d.scene.add([ball])
        return report
    d.check_trajectory = racing
    log = StateLog(c)
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})
    assert added.is_set() and e.value.code == "unsafe"
    assert "after the scene changed while it was being checked" in e.value.message
    assert e.value.payload["report"]["first_failure"]["kind"] == "collision"
    time.sleep(0.4)
    hits, n = log.colliding(d, "panda")                 # the scene now holds the ball
    assert n > 20 and hits == 0
    assert np.abs(d.simulators["panda"].state()["positions"][:7] - DEFAULT).max() < 1e-9


def test_a_robot_that_is_still_moving_is_not_started(sim):
    d, c = sim
    simulator = d.simulators["panda"]
    put(d, DEFAULT)
    real = simulator.joint_state

    def coasting():                          # a robot still moving at 0.15 rad/s (after a cancel, say)
        s = dict(real())
        s["velocities"] = np.where(np.arange(len(s["velocities"])) == 1, 0.15, 0.0)
        return s
    simulator.joint_state = coasting
    time.sleep(0.15)
    t, X, V = quintic(DEFAULT, DEFAULT + [0.3, 0, 0, 0, 0, 0, 0], 1.0, 51)
    with pytest.raises(RemoteError) as e:
        c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})
    assert e.value.code == "unsafe" and e.value.payload["reason"] == "moving" and "panda_joint2" in e.value.message
    simulator.joint_state = real
    time.sleep(0.15)
    ex = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})
    assert ex["check"]["start"]["speed"] == 0.0


def drifting(simulator, offset):
    """Make the simulator report its joints ``offset`` away from where it really is, from a call on."""
    real = simulator.joint_state
    on = threading.Event()

    def reported():
        s = dict(real())
        if on.is_set():
            s["positions"] = np.asarray(s["positions"], float) + offset
        return s
    simulator.joint_state = reported
    return on, real


@pytest.mark.parametrize("drift", ["toward", "away", "free"])
def test_tracking_is_bounded_by_the_clearance_and_done_needs_arrival(sim, drift):
    """A robot that reports itself off its path, beside a ball placed as near as the gate certifies (to 8 mm):
    drifting toward the ball it is stopped (the tube's bound fails, and so does the exact check of the state);
    drifting as far the other way it is not — the tube's lever-arm bound fails there too, but the state checked
    exactly keeps margin/2 (issue 41.3: 16 of 30 MuJoCo executions near a ball were stopped with 10–65 mm of
    clearance) — and in free space the tube is wide. Both run to the end, where 'done' needs arrival."""
    d, c = sim
    panda = d.robots.get("panda")
    simulator = d.simulators["panda"]
    put(d, DEFAULT)
    t, X, V = quintic(DEFAULT, DEFAULT + [0.8, 0, 0, 0, 0, 0, 0], 1.5, 76)
    offset = np.zeros(len(simulator.joint_state()["names"]))
    if drift == "free":
        offset[1] = 0.03              # across the path (joint 2; joint 1 moves along it): inside the old 0.1 rad
    else:          # a ball beside the hand's path at its middle, as near as the gate certifies (to 8 mm)
        P = ee(panda, PANDA, X, frame="panda_hand")
        out = np.cross(P[45] - P[30], [0, 0, 1.0])
        out /= np.linalg.norm(out)
        gap = 0.03
        ball = sphere("ball", P[38] + gap * out, 0.05)
        while not c.call("check", {"robot": "panda", "obstacles": [ball], "trajectory": {
                "joint_names": PANDA, "t": t, "positions": X, "velocities": V}})["ok"]:
            gap += 0.008
            ball = sphere("ball", P[38] + gap * out, 0.05)
        c.call("scene/add", {"obstacles": [ball]})
        # the joints' motion that moves the hand 2 cm along `out` at the ball (its Jacobian's pseudo-inverse):
        # more than the 10–18 mm of clearance the gate certified there
        import pinocchio as pin
        q = panda.to_q(PANDA, X[38][None, :])[0]
        J = pin.computeFrameJacobian(panda.model, panda.model.createData(), q, panda.frame_id("panda_hand"),
                                     pin.LOCAL_WORLD_ALIGNED)[:3, :7]
        dq = np.linalg.pinv(J) @ (0.02 * out) * (1 if drift == "toward" else -1)
        assert np.abs(dq).max() < 0.09, dq                      # inside execution.tracking_tolerance
        offset[:7] = dq
    on, real = drifting(simulator, offset)
    progress = Progress(c)
    c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})
    time.sleep(0.2)
    on.set()
    final = progress.final(20)
    simulator.joint_state = real
    c.call("scene/set", {"obstacles": []})
    assert final["state"] == "aborted"
    if drift == "toward":
        assert "left the certified tube" in final["reason"] and "checked exactly" in final["reason"], final["reason"]
    else:                                                # away, or in free space: it runs to the end,
        assert final["reason"].startswith("did not arrive"), final["reason"]   # but 'done' needs arrival


def test_a_scene_change_stops_the_robot_along_its_path_within_its_limits(sim):
    d, c = sim
    # what is judged is the stop a scene change makes: in the parallel suite the simulated joint states once went
    # stale first (159 ms > 100 ms), a stop of another kind (its own tests); this daemon allows 0.5 s
    d.executor.opts["stale_after"] = 0.5
    panda = d.robots.get("panda")
    put(d, DEFAULT)
    goal = DEFAULT + [1.4, 0, 0, 0, 0, 0, 0]
    t, X, V = quintic(DEFAULT, goal, 1.5, 151)                # joint 1 at up to 1.75 rad/s
    log, progress, sent = StateLog(c), Progress(c), []
    c.bus.subscribe("motiond/robots/panda/command", lambda p, k: sent.append(msgpack.unpackb(p)))
    c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V}, "target": "panda"})
    time.sleep(0.6)
    block = sphere("block", ee(panda, PANDA, X[-1])[0], 0.04)   # at the end of the path, beyond the stop
    n0 = len(sent)
    c.call("scene/add", {"obstacles": [block]})
    final = progress.final(10)
    assert final["state"] == "aborted" and "stopping along the path" in final["reason"]
    assert "within the stopping distance" not in final["reason"], final["reason"]
    time.sleep(0.3)
    with log.lock:
        Q = np.array([q[:7] for _, q in log.states])
    assert log.colliding(d, "panda", [])[0] == 0
    assert on_path_distance(Q, X) < 1e-3                        # it stopped on the path it was checked on
    rest = Q[-1]
    assert 0.4 < rest[0] - DEFAULT[0] < 0.9                      # ... past where it was, short of the block
    # what it was sent from the scene change on: points on the path, slowing down within the acceleration limit
    brake = [m for m in sent[n0 - 2:] if not m.get("stop")]
    assert sent[-1].get("stop") and len(brake) > 5
    tb = np.array([m["t"] for m in brake])
    qb = np.array([m["positions"][0] for m in brake])
    vb = np.array([m["velocities"][0] for m in brake])
    assert vb[0] > 1.0 and abs(vb[-1]) < 1e-9                    # from full speed to rest ...
    a = np.abs(np.diff(vb) / np.diff(tb))
    assert a.max() < 1.01 * panda.by_name["panda_joint1"].acceleration, a.max()    # ... within the limit
    assert 0.08 < tb[-1] - tb[1] < 0.5 and on_path_distance(np.array([m["positions"][:7] for m in brake]), X, 400) < 1e-4


def hermite_accelerations(t, Q, W):
    """The acceleration at both ends of each cubic Hermite segment through (t, Q, W): the test's own formula
    (h''(s) / Δt² of h(s) = h00 q0 + h10 Δt v0 + h01 q1 + h11 Δt v1), not motiond's."""
    dt = np.diff(t)[:, None]
    dq = np.diff(Q, axis=0)
    a0 = (6 * dq - 2 * dt * (2 * W[:-1] + W[1:])) / dt ** 2
    a1 = (-6 * dq + 2 * dt * (W[:-1] + 2 * W[1:])) / dt ** 2
    return np.maximum(np.abs(a0), np.abs(a1))


@pytest.mark.parametrize("dt", [0.25, 0.02])
def test_a_stop_continues_the_curve_already_sent_within_the_acceleration_limits(sim, dt):
    """Issue 41.1: the brake's first point came from where the robot was (one segment behind the last point
    sent), so the commanded curve turned back at the junction (0.60 rad in 10 ms with sparse plans) and its
    acceleration there was up to 2,616× the limit. Judged on what was sent and on the executed states."""
    d, c = sim
    d.executor.opts["stale_after"] = 0.5
    panda = d.robots.get("panda")
    amax = np.array([panda.by_name[n].acceleration for n in PANDA])
    put(d, DEFAULT)
    t, X, V = quintic(DEFAULT, DEFAULT + [1.2, 0, 0, 0, 0, 0, 0], 2.0, int(round(2.0 / dt)) + 1)
    log, progress, sent = StateLog(c), Progress(c), []
    c.bus.subscribe("motiond/robots/panda/command", lambda p, k: sent.append(msgpack.unpackb(p)))
    ex = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                            "target": "panda"})
    time.sleep(0.9 + 0.5 * dt)                            # mid-segment, at full speed
    c.call(f"executions/{ex['execution']}/cancel", {})
    assert progress.final(10)["state"] == "aborted"
    time.sleep(0.2)
    regular = [m for m in sent if "positions" in m and not m.get("stopping")]
    brake = [m for m in sent if m.get("stopping")]
    assert sent[-1].get("stop") and len(brake) >= 4
    last = regular[-1]
    # the brake goes on from the last point sent: later, and further along the path, never back
    assert brake[0]["t"] > last["t"] and brake[0]["positions"][0] >= last["positions"][0] - 1e-9
    tb = np.array([last["t"]] + [m["t"] for m in brake])
    Qb = np.array([last["positions"][:7]] + [m["positions"][:7] for m in brake])
    Wb = np.array([last["velocities"][:7]] + [m["velocities"][:7] for m in brake])
    assert (np.diff(Qb[:, 0]) >= -1e-9).all()
    acc = hermite_accelerations(tb, Qb, Wb)               # the junction's segment included
    assert (acc <= 1.01 * amax[None, :]).all(), (acc / amax).max()
    assert abs(Wb[-1]).max() < 1e-9                       # ... to rest
    # executed: joint 1 never turns back, and it rests at or past the last point sent, on the path
    with log.lock:
        Q = np.array([q[:7] for _, q in log.states])
    q1 = Q[:, 0]
    assert (np.diff(q1) >= -1e-6).all(), np.diff(q1).min()
    assert q1[-1] >= last["positions"][0] - 1e-6
    assert on_path_distance(Q, X, 400) < 1e-3


def test_a_stop_on_a_long_segment_does_not_wait_for_its_end(sim):
    """A brake continues from the last point sent once the follower reaches it — but on a sparse plan that is
    seconds away: there it brakes from where the follower is, at once, and still never turns back."""
    d, c = sim
    d.executor.opts["stale_after"] = 0.5
    put(d, DEFAULT)
    t, X, V = quintic(DEFAULT, DEFAULT + [0.9, 0, 0, 0, 0, 0, 0], 6.0, 3)        # points at 0, 3 and 6 s
    log, progress = StateLog(c), Progress(c)
    ex = c.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X, "velocities": V},
                            "target": "panda"})["execution"]
    time.sleep(4.0)          # point 1 went out at 3 s; the follower reaches it at 6 s (one segment behind)
    t0 = time.monotonic()
    c.call(f"executions/{ex}/cancel", {})
    assert progress.final(10)["state"] == "aborted"
    took = time.monotonic() - t0
    with log.lock:
        Q = np.array([q[:7] for _, q in log.states])
    assert took < 1.0, took                                   # not the 2 s left of the committed segment
    dq = np.diff(Q[:, 0])
    assert (dq >= -1e-6).all() and Q[-1, 0] < X[1, 0], (np.flatnonzero(dq < -1e-6), len(dq), dq[dq != 0][:40])


def test_a_tube_that_does_not_reach_the_last_point_sent_stops_the_robot():
    """A retarget certifies its remainder's tube 0.15 s ahead before the swap and the rest right after; should the
    rest ever be late, the watch stops the robot at the end of what is certified instead of judging the measured
    state against samples behind it."""
    from daemon.execution.watching import outside_tube
    t = np.linspace(0, 1, 11)
    X = np.zeros((11, 2))
    tube = {"t": t[:6], "X": X[:6], "groups": np.ones((2, 1)), "extra": np.full(6, 0.05), "static": np.zeros(1, bool),
            "static_allow": np.zeros(1), "allow": np.full((6, 1), 0.05), "half_margin": 0.005}
    assert outside_tube(tube, t, np.zeros(2), 2, 5) is None
    why = outside_tube(tube, t, np.zeros(2), 4, 6)
    assert why is not None and "tube" in why and "ends at t = 0.500 s" in why, why


def test_property_the_followed_motion_bounds_what_scipys_hermite_curve_does_between_points():
    """``followed_motion``'s bounds judged by an interpolation we did not write: scipy's CubicHermiteSpline through
    the same points and velocities, sampled densely in every segment. Its velocity never exceeds the per-segment
    bound, and its positions never leave the range of the segment's end points and the extrema reported between
    them (random segments, including resting joints, reversals and exactly linear ones)."""
    from scipy.interpolate import CubicHermiteSpline

    from daemon.safety import followed_motion
    rng = np.random.default_rng(7)
    s = np.linspace(0.0, 1.0, 401)
    for trial in range(300):
        T, k = int(rng.integers(2, 12)), int(rng.integers(1, 5))
        t = np.cumsum(rng.uniform(0.005, 0.5, T))
        X = rng.normal(size=(T, k))
        V = rng.normal(size=(T, k)) * rng.choice([0.0, 0.1, 1.0, 10.0])
        V[rng.random((T, k)) < 0.25] = 0.0
        if trial % 4 == 0:                                  # an exactly linear joint: v0 = v1 = the chord
            V[:, 0] = np.gradient(t * 0.3, t)
            X[:, 0] = 0.3 * t
        S, _, _, (between, seg_of, _) = followed_motion(t, X, V)
        curve = CubicHermiteSpline(t, X, V, axis=0)
        for i in range(T - 1):
            tt = t[i] + s * (t[i + 1] - t[i])
            P, dP = curve(tt), curve(tt, 1) * (t[i + 1] - t[i])             # dq/ds
            assert (np.abs(dP) <= S[i] * (1 + 1e-9) + 1e-9).all(), (trial, i)
            inside = between[seg_of == i]
            lo = np.minimum(X[i], X[i + 1])
            hi = np.maximum(X[i], X[i + 1])
            if len(inside):
                lo, hi = np.minimum(lo, inside.min(axis=0)), np.maximum(hi, inside.max(axis=0))
            assert (P >= lo - 1e-9).all() and (P <= hi + 1e-9).all(), (trial, i)


def test_the_gates_time_gradient_is_numpys():
    """The reference the mismatch check compares supplied velocities and accelerations with is ``np.gradient``'s."""
    from daemon.safety import time_gradient
    rng = np.random.default_rng(3)
    for T in (3, 4, 17, 601):
        t = np.cumsum(rng.uniform(1e-3, 0.2, T))
        f = rng.normal(size=(T, 7))
        np.testing.assert_allclose(time_gradient(f, t), np.gradient(f, t, axis=0), rtol=1e-12, atol=1e-12)
