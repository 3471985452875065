"""Robots from example-robot-data and the safety gate, on real URDFs."""

import numpy as np
import pinocchio as pin
import pytest

from daemon.config import Config
from daemon.plugins import PluginHost
from daemon.robots import RobotManager
from daemon.store import Store

PANDA = [f"panda_joint{i}" for i in range(1, 8)]


@pytest.fixture(scope="module")
def robots(tmp_path_factory):
    host = PluginHost()
    host.load_entry_points()
    d = tmp_path_factory.mktemp("robots")
    return RobotManager(host, Config.load(None, data_dir=str(d)), Store(d))


@pytest.fixture(scope="module")
def panda(robots):
    return robots.gate("panda")


def seg(q0, q1, n=2, duration=2.0):
    lam = np.linspace(0, 1, n)[:, None]
    return np.linspace(0, duration, n), q0 + lam * (np.asarray(q1) - q0)


def test_presets_describe(robots):
    for name in ("panda", "ur5", "tiago", "talos"):
        d = robots.get(name).describe()
        assert d["joint_names"] and len(d["velocity_limits"]) == len(d["joint_names"]) and d["frames"]
    panda = robots.get("panda").describe()
    assert panda["end_effector"] == "panda_hand_tcp"
    assert panda["default"][:7] == pytest.approx([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])
    assert panda["acceleration_limits"][1] == 7.5
    tiago = robots.get("tiago")
    kinds = dict(zip(tiago.joint_names, tiago.describe()["joint_kinds"]))
    assert kinds["wheel_left_joint"] == "continuous"


@pytest.mark.parametrize("name, margin", [("tiago", 0.01), ("talos", 0.0), ("panda", 0.01)])
def test_the_pair_sampler_skips_only_pairs_coal_finds_apart(robots, name, margin):
    """The self-collision sampling sends coal only the pairs whose bounding spheres come within the margin:
    every pair it skips must be one that ``computeCollisions`` on all the pairs finds apart, and on the pairs
    it sends it agrees with it (GJK's warm start may flip a pair touching to within its tolerance)."""
    from daemon.safety.self_collision import _PairSampler
    robot = robots.get(name)
    m, full = robot.model, robot.geom.copy()
    full.addAllCollisionPairs()
    sample = _PairSampler(m, full, margin)
    gd, data = pin.GeometryData(full), m.createData()
    for req in gd.collisionRequests:
        req.security_margin = margin
    pin.seed(3)
    skipped = disagree = collide = 0
    for _ in range(150):
        q = pin.randomConfiguration(m)
        got = sample(q)
        pin.computeCollisions(m, data, full, gd, q, False)
        ref = np.array([r.isCollision() for r in gd.collisionResults])
        H = np.array([M.homogeneous for M in gd.oMg])
        C = np.einsum("gij,gj->gi", H[:, :3, :3], sample.centre) + H[:, :3, 3]
        far = np.linalg.norm(C[sample.pairs[:, 0]] - C[sample.pairs[:, 1]], axis=1) > sample.reach
        assert not ref[far].any(), [full.geometryObjects[int(a)].name for a in sample.pairs[far & ref][0]]
        assert not got[far].any()
        skipped += far.sum()
        disagree += (got != ref).sum()
        collide += ref.sum()
    assert skipped > 0.5 * 150 * len(sample.pairs)           # most pairs never reach coal
    assert collide > 0 and disagree <= max(2, 1e-4 * 150 * len(sample.pairs)), disagree


def test_continuous_joints_wrap_like_pin_difference(robots):
    tiago = robots.get("tiago")
    names = ["wheel_left_joint", "arm_1_joint"]
    a, b = np.array([[3.1, 0.2]]), np.array([[-3.1, 0.5]])
    d = tiago.difference(names, a, b)
    qa, qb = tiago.to_q(names, a)[0], tiago.to_q(names, b)[0]
    dv = pin.difference(tiago.model, qa, qb)
    wheel = tiago.by_name["wheel_left_joint"]
    assert d[0, 0] == pytest.approx(dv[wheel.idx_v]) and d[0, 0] == pytest.approx(2 * np.pi - 6.2)
    assert tiago.from_q(tiago.to_q(names, a), names) == pytest.approx(a)
    X = np.random.default_rng(0).uniform(-3, 3, (50, 2))        # the gate's column form is the same
    np.testing.assert_array_equal(tiago.to_q_columns(names, X), tiago.to_q(names, X).T)


def test_tiago_self_collision_matrix_is_computed_once_and_cached(tmp_path):
    host = PluginHost()
    host.load_entry_points()
    robots = RobotManager(host, Config.load(None, data_dir=str(tmp_path)), Store(tmp_path), shipped=False)
    tiago = robots.get("tiago")
    key = f"selfcollision:{tiago.fingerprint()}:{robots.cfg.margin}"
    disabled = robots.store.cache_get(key)
    assert disabled, "the matrix is cached in the store"
    pairs = {frozenset(p[:2]) for p in disabled}
    torso_arm = {frozenset((a, b)) for a, b, _ in disabled if "torso_lift_link" in a + b and "arm_2_link" in a + b}
    assert torso_arm and torso_arm <= pairs  # always within 2 cm: disabled
    assert len(tiago.geom.collisionPairs) < 1958
    # the gate passes the default configuration
    names = ["arm_1_joint"]
    q = tiago.default_values(names)
    assert robots.gate("tiago").check(names, np.array([0.0]), q[None, :])["ok"]


def test_a_fresh_daemon_takes_every_presets_pair_verdicts_from_the_shipped_file(tmp_path, monkeypatch):
    """Issue 41.6 / 45.12: a fresh daemon's first describe of tiago paid 3.3 s (its pair matrix and the
    verification of its disabled pairs by sampling), past the CLI's patience. The presets' verdicts ship with
    them (plugins/robots/pair_verdicts.json, keyed by the model's fingerprint): no sampling on a first call."""
    import daemon.robots as dr

    def no(*a, **k):
        raise AssertionError("sampled on a first call: the shipped verdict was not used")
    monkeypatch.setattr(dr, "self_collision_matrix", no)
    monkeypatch.setattr(dr, "verify_disabled_pairs", no)
    monkeypatch.setattr(dr, "_VERIFIED", {})
    host = PluginHost()
    host.load_entry_points()
    robots = RobotManager(host, Config.load(None, data_dir=str(tmp_path)), Store(tmp_path))
    for name in ("panda", "ur5", "tiago", "talos"):
        robot = robots.get(name)
        assert robot.self_collision and robot.describe()["self_collision"], name
    enabled = [p for p in robots.get("panda").self_collision if p[2].startswith("enabled")]
    assert all(robots.get("panda").geom.existCollisionPair(pin.CollisionPair(
        robots.get("panda").geom.getGeometryId(a), robots.get("panda").geom.getGeometryId(b))) for a, b, *_ in enabled)


def test_the_shipped_pair_verdicts_are_what_the_daemon_computes():
    """The shipped file is regenerated by ``python -m plugins.robots.pair_verdicts``; this recomputes every
    preset's verdicts as a daemon would and compares them, so a changed URDF or verification cannot leave a
    stale file (a stale fingerprint would only cost time; a stale verdict under today's key would be unsafe)."""
    from plugins.robots.pair_verdicts import _table, compute
    fresh = compute()
    shipped = _table()
    assert set(fresh) == set(shipped), "regenerate: python -m plugins.robots.pair_verdicts"
    for key in fresh:
        got = {tuple(p[:2]): p[2] for p in fresh[key]}
        want = {tuple(p[:2]): p[2] for p in shipped[key]}
        assert got == want, key


def test_pairs_colliding_at_rest_are_verified_too(robots):
    """Issue 41.6: tiago's 15 pairs left unchecked as "default" (colliding at rest at the margin) carried no
    verification, though the torso column and arm 1 collide on the meshes in 92 of 300 random configurations.
    Each now says its clearance at rest and how often the samples bring it closer than that by margin/2, judged
    here on a geometry data of the test's own: the column and arm 1 overlap at rest by their mounting and never
    close further (0 %); the hand's palm and fingers close on themselves (the hand's grasp, as a gripper's)."""
    tiago = robots.get("tiago")
    verdicts = {frozenset(p[:2]): p[2] for p in tiago.self_collision}
    mount = verdicts[frozenset(("torso_fixed_column_link_0", "arm_1_link_0"))]
    assert mount.startswith("default (at rest -11.5 mm apart; 0.0 % of the samples 5 mm closer)"), mount
    hand = [w for pair, w in verdicts.items() if w.startswith("default") and any("hand_palm" in g for g in pair)]
    assert len(hand) == 4 and all(float(w.split("; ")[1].split(" %")[0]) > 5 for w in hand), hand
    # the test's own check of the mount: 300 random configurations, none deeper than at rest by 5 mm
    g = tiago.geom.copy()
    g.removeAllCollisionPairs()
    g.addCollisionPair(pin.CollisionPair(g.getGeometryId("torso_fixed_column_link_0"), g.getGeometryId("arm_1_link_0")))
    gd, data, m = pin.GeometryData(g), tiago.model.createData(), tiago.model
    lo = np.where(np.isfinite(m.lowerPositionLimit), m.lowerPositionLimit, -np.pi)
    hi = np.where(np.isfinite(m.upperPositionLimit), m.upperPositionLimit, np.pi)
    rng = np.random.default_rng(7)
    depth = []
    for q in [tiago.q_default] + [pin.normalize(m, lo + rng.random(m.nq) * (hi - lo)) for _ in range(300)]:
        pin.updateGeometryPlacements(m, data, g, gd, q)
        depth.append(pin.computeDistance(g, gd, 0).min_distance)
    assert min(depth[1:]) > depth[0] - 0.005, (depth[0], min(depth))


def test_free_motion_passes(panda):
    q0 = panda.robot.default_values(PANDA)
    t, X = seg(q0, q0 + 0.2, n=50)
    rep = panda.check(PANDA, t, X)
    assert rep["ok"], rep
    # free space: spans of points are certified by a test inside each (level 0), far fewer than the 50 points
    assert 1 <= rep["checked"] < 50 and rep["margin"] == 0.01


def test_sweeping_joint1_through_a_box_is_refused_naming_the_box(panda):
    q0 = panda.robot.default_values(PANDA)
    q1 = q0.copy()
    q1[0] = 1.5
    box = {"name": "crate", "shape": "box", "size": [0.2, 0.2, 0.4],
           "pose": {"position": [0.25, 0.35, 0.4], "orientation": [0, 0, 0, 1]}}
    t, X = seg(q0, q1, n=30)
    assert panda.check(PANDA, t, X)["ok"]
    rep = panda.check(PANDA, t, X, obstacles=[box])
    assert not rep["ok"] and rep["collisions"] and all("crate" in (c["a"], c["b"]) for c in rep["collisions"])
    assert rep["first_failure"]["kind"] == "collision"
    # each collision says where: within the margin of the box
    for c in rep["collisions"]:
        outside = np.maximum(np.abs(np.array(c["point"]) - [0.25, 0.35, 0.4]) - [0.1, 0.1, 0.2], 0.0)
        assert np.linalg.norm(outside) <= panda.margin + 1e-6, c


def test_property_a_deviation_the_tube_certifies_keeps_half_the_margin(panda):
    """The executed-motion tube (certified span by span): every sample is clear by margin/2 + its ``extra``, and a
    configuration within a sample's ``extra`` of it, in the tube's own lever-arm measure, keeps margin/2 from
    everything — judged by distances on a geometry data of the test's own (a ball beside a sweep, and random
    scenes), at the largest deviation the tube allows in random directions. Testing spans at their centre
    without the span's motion gives samples more extra than they have."""
    from daemon.safety import TUBE_LEVELS
    rng = np.random.default_rng(3)
    r = panda.robot
    q0 = r.default_values(PANDA)
    m = panda.margin
    judged = wide = 0

    def ball_beside_a_sweep():
        """A sweep of joint 1 with a ball beside the hand's path as near as the check passes (to 5 mm)."""
        q1 = q0.copy()
        q1[0] += 1.0
        t = np.linspace(0, 3.0, 61)
        x = t / 3.0
        X = q0 + (3 * x ** 2 - 2 * x ** 3)[:, None] * (q1 - q0)
        P, _ = r.fk(r.to_q(PANDA, X), "panda_hand")
        side = np.cross(P[-1] - P[0], [0, 0, 1.0])
        side /= np.linalg.norm(side)
        near, far = 0.03, 0.3
        while far - near > 0.005:
            mid = 0.5 * (near + far)
            ball = [{"name": "ball", "shape": "sphere", "size": [0.04], "pose": {"position": (P[23] + mid * side).tolist()}}]
            near, far = (near, mid) if panda.check(PANDA, t, X, obstacles=ball)["ok"] else (mid, far)
        return t, X, [{"name": "ball", "shape": "sphere", "size": [0.04], "pose": {"position": (P[23] + far * side).tolist()}}]

    for trial in range(11):
        if trial == 0:
            t, X, obs = ball_beside_a_sweep()
        else:
            obs = [{"name": f"s{k}", "shape": "sphere", "size": [float(rng.uniform(0.02, 0.08))],
                    "pose": {"position": [float(rng.uniform(-0.7, 0.7)), float(rng.uniform(-0.7, 0.7)),
                                          float(rng.uniform(0.1, 1.1))]}} for k in range(3)]
            t = np.linspace(0, 3.0, 151)
            w = 2 * np.pi * t[:, None] / 3.0
            X = q0 + rng.uniform(-0.5, 0.5, 7) * (1 - np.cos(w)) / 2
        V = np.gradient(X, t, axis=0)
        V[0] = V[-1] = 0.0
        if not panda.check(PANDA, t, X, velocities=V, obstacles=obs)["ok"]:
            assert trial > 0, "the sweep beside the ball passes the check"
            continue
        tube = panda.tube(PANDA, t, X, velocities=V, obstacles=obs)
        s = panda.setup(obs)
        gd = pin.GeometryData(s.geom)
        G, extra, static = tube["groups"], tube["extra"], tube["static"]
        # what extra means: every sample is clear of everything by margin/2 + its extra, and it is the widest
        # level the sample passes (the next one up it does not: a tube narrower than it could be aborts good
        # executions — the MuJoCo tracking tests left a tube the spans had narrowed)
        levels = sorted(TUBE_LEVELS)
        for i, q in enumerate(r.to_q(PANDA, tube["X"])):
            pin.computeDistances(r.model, r.data, s.geom, gd, q)
            moving = [k for k, g in enumerate(s.pair_group) if not static[g]]
            dist = min(gd.distanceResults[k].min_distance for k in moving)
            assert dist >= m / 2 + extra[i] - 1e-6, (trial, i, extra[i], dist)
            up = [e for e in levels if e > extra[i]]
            assert not up or dist < m / 2 + up[0] + 1e-4, (trial, i, extra[i], dist)
        for i in (np.repeat(np.arange(len(extra)), 3) if trial == 0 else rng.choice(len(extra), 25, replace=False)):
            d = rng.normal(size=7)
            reach = np.abs(d) @ G                                        # per group, for a unit step along d
            allow = np.where(static, tube["static_allow"], extra[i])
            scale = np.min(np.where(reach > 0, allow / np.maximum(reach, 1e-12), np.inf))
            if not np.isfinite(scale) or scale <= 0:
                continue
            q = r.to_q(PANDA, (tube["X"][i] + scale * d)[None, :])[0]
            pin.computeDistances(r.model, r.data, s.geom, gd, q)
            dist = min(res.min_distance for res in gd.distanceResults)
            assert dist >= m / 2 - 1e-6, (trial, i, extra[i], dist)
            judged += 1
            wide += extra[i] >= 0.01
    assert judged >= 50 and wide >= 20            # exercised, with tubes wider than the margin


def test_a_small_sphere_anywhere_along_a_sweep_is_caught(panda):
    """A sweep certified span by span: a 2 cm ball on the hand's path, at a point or between two, wherever it is
    (at a span's tested centre or far from it), fails the check there — on a fine 300-point sweep and on a coarse
    21-point one (a span then reaches several cm from its centre). Testing the spans' centres at the bare margin,
    without the span's motion added, passes the coarse ones. On a sparse 7-point sweep a 1 cm ball midway between
    two samples is clear of the robot at both (asserted): a gate that tested only the samples passes it (issue 44:
    that mutation passed this test, whose balls all lay within reach of a sample)."""
    r = panda.robot
    q0 = r.default_values(PANDA)
    q1 = q0.copy()
    q1[0] = q0[0] + 2.0
    for n, where, radius in ((300, (17.5, 37.5, 71.5, 150.5, 233.5, 290.5), 0.02), (21, tuple(range(2, 19)), 0.02),
                             (7, (1.5, 2.5, 3.5, 4.5), 0.01)):
        t = np.linspace(0, 6.0, n)
        x = t / 6.0
        X = q0 + (3 * x ** 2 - 2 * x ** 3)[:, None] * (q1 - q0)     # from rest to rest
        assert panda.check(PANDA, t, X)["ok"]
        for k in where:
            i = int(k)
            at = X[i] + (k - i) * (X[i + 1] - X[i])
            P, _ = r.fk(r.to_q(PANDA, at[None, :]))
            ball = {"name": "ball", "shape": "sphere", "size": [radius], "pose": {"position": P[0].tolist()}}
            if n == 7:                                 # between the samples: each of them alone is clear of it
                assert all(panda.check(PANDA, t[j:j + 1], X[j:j + 1], obstacles=[ball])["ok"] for j in (i, i + 1))
            rep = panda.check(PANDA, t, X, obstacles=[ball])
            assert not rep["ok"] and rep["first_failure"]["kind"] == "collision", (n, k)
            hit = [c["time"] for c in rep["collisions"] if "ball" in (c["a"], c["b"])]
            when = t[i] + (k - i) * (t[1] - t[0])
            assert hit and min(abs(h - when) for h in hit) < 0.5, (n, k, hit)


def test_thin_rod_between_two_free_samples_is_caught(panda):
    r = panda.robot
    q0 = r.default_values(PANDA)
    qa, qb, qm = q0.copy(), q0.copy(), q0.copy()
    qa[0], qb[0] = -0.8, 0.8
    p_mid = r.fk(r.to_q(PANDA, qm[None, :]), "panda_hand")[0][0]
    rod = {"name": "rod", "shape": "cylinder", "size": [0.0025, 0.3],
           "pose": {"position": p_mid.tolist(), "orientation": [0, 0, 0, 1]}}
    for q in (qa, qb):  # each sample alone is free
        assert panda.check(PANDA, np.array([0.0]), q[None, :], obstacles=[rod])["ok"]
    rep = panda.check(PANDA, np.array([0.0, 1.0]), np.stack([qa, qb]), obstacles=[rod])
    assert not rep["ok"]
    hit = rep["collisions"][0]
    assert hit["between"] and hit["index"] == 0 and "rod" in (hit["a"], hit["b"]) and 0 < hit["time"] < 1
    assert rep["checked"] > 2


def test_too_fast_and_beyond_limit_are_named(panda):
    q0 = panda.robot.default_values(PANDA)
    q1 = q0.copy()
    q1[3] = 0.5             # panda_joint4 upper limit is about -0.07
    t, X = seg(q0, q1, n=5, duration=0.1)
    rep = panda.check(PANDA, t, X)
    kinds = {(v["joint"], v["kind"]) for v in rep["limit_violations"]}
    assert ("panda_joint4", "position") in kinds and ("panda_joint4", "velocity") in kinds
    v = next(v for v in rep["limit_violations"] if v["kind"] == "velocity")
    assert v["value"] > v["limit"] == pytest.approx(2.175)
    assert not rep["ok"]


def test_a_self_colliding_configuration_is_found(panda):
    r = panda.robot
    q = r.default_values(PANDA)
    q[1], q[3], q[5] = 1.5, -3.0, 3.7     # fold the forearm into the upper arm
    rep = panda.check(PANDA, np.array([0.0]), q[None, :])
    assert not rep["ok"] and rep["collisions"]
    a, b = rep["collisions"][0]["a"], rep["collisions"][0]["b"]
    assert a.startswith("panda_") and b.startswith("panda_")


def test_halfspace_floor(panda):
    q0 = panda.robot.default_values(PANDA)
    q1 = q0.copy()
    q1[1] = 1.7    # lean forward, hand towards the floor
    floor = {"name": "floor", "shape": "halfspace", "size": [],
             "pose": {"position": [0, 0, 0.1], "orientation": [0, 0, 0, 1]}}
    t, X = seg(q0, q1, n=20)
    rep = panda.check(PANDA, t, X, obstacles=[floor])
    assert not rep["ok"] and any("floor" in (c["a"], c["b"]) for c in rep["collisions"])


def test_property_gate_never_passes_what_dense_sampling_shows_colliding(panda):
    """Random spheres and boxes around the arm, random motions: a pass is always truly free."""
    rng = np.random.default_rng(1)
    r = panda.robot
    q0 = r.default_values(PANDA)
    passes = 0
    for trial in range(40):
        obs = []
        for k in range(3):
            p = [rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(0.1, 1.0)]
            if rng.random() < 0.5:
                obs.append({"name": f"s{k}", "shape": "sphere", "size": [rng.uniform(0.01, 0.1)],
                            "pose": {"position": p}})
            else:
                obs.append({"name": f"b{k}", "shape": "box", "size": rng.uniform(0.005, 0.15, 3).tolist(),
                            "pose": {"position": p}})
        qa = q0 + rng.uniform(-0.5, 0.5, 7)
        qb = qa + rng.uniform(-0.8, 0.8, 7)
        t, X = seg(qa, qb, n=3, duration=10.0)
        rep = panda.check(PANDA, t, X, obstacles=obs)
        if not rep["ok"]:
            continue
        passes += 1
        s = panda.setup(obs)
        gd = pin.GeometryData(s.geom)  # margin 0: the ground truth
        dense = seg(qa, qb, n=400)[1]
        for q in r.to_q(PANDA, dense):
            assert not pin.computeCollisions(r.model, r.data, s.geom, gd, q, True), f"trial {trial}"
    assert passes >= 5  # the property was exercised


def test_property_span_certification_holds_on_long_motions_near_obstacles(panda):
    """Level 0 certifies whole spans of points by one inflated test inside each: on long, curved motions past
    obstacles (linear and Hermite), every pass is judged by sampling the followed curve densely with distances
    on a geometry data of the test's own — clearance ≥ margin at the points and ≥ margin/2 in between."""
    from daemon.safety import hermite
    rng = np.random.default_rng(7)
    r = panda.robot
    q0 = r.default_values(PANDA)
    m = panda.margin
    passes = spans_used = 0
    for trial in range(14):
        obs = [{"name": f"s{k}", "shape": "sphere", "size": [float(rng.uniform(0.02, 0.08))],
                "pose": {"position": [float(rng.uniform(-0.7, 0.7)), float(rng.uniform(-0.7, 0.7)),
                                      float(rng.uniform(0.1, 1.1))]}} for k in range(4)]
        T = 300                                  # 0.027 s apart, as plans are
        t = np.linspace(0, 8.0, T)
        w = 2 * np.pi * t[:, None] / 8.0        # from rest to rest, curved: two harmonics per joint
        X = q0 + rng.uniform(-0.6, 0.6, 7) * (1 - np.cos(w)) / 2 + rng.uniform(-0.4, 0.4, 7) * np.sin(w) ** 2
        V = np.gradient(X, t, axis=0) if trial % 2 else None
        rep = panda.check(PANDA, t, X, velocities=V, obstacles=obs)
        if not rep["ok"]:
            continue
        passes += 1
        spans_used += rep["checked"] < T
        s = panda.setup(obs)
        gd = pin.GeometryData(s.geom)
        lam = np.linspace(0, 1, 5)[:, None, None]
        if V is None:
            dense = X[:-1] + lam * (X[1:] - X[:-1])
        else:
            V0 = V.copy()
            V0[0] = 0.0                          # the robot leaves the first point at rest
            dense = hermite(X[:-1], V0[:-1], X[1:], V0[1:], np.diff(t)[:, None], lam)
        for i, q in enumerate(r.to_q(PANDA, dense.reshape(-1, 7))):
            pin.computeDistances(r.model, r.data, s.geom, gd, q)
            d = min(res.min_distance for res in gd.distanceResults)
            at_point = i // (T - 1) in (0, 4)
            assert d >= (m if at_point else m / 2) - 1e-6, (trial, i, d)
    assert passes >= 4 and spans_used >= 4      # the property was exercised, through level 0


def test_ik_along_a_path_is_continuous_and_accurate(robots):
    from daemon.ik import matrix_to_quat_xyzw
    r = robots.get("panda")
    solver = robots.ik("panda", None)
    q0 = r.default_values(solver.joint_names)
    lam = np.linspace(0, 1, 200)[:, None]
    X = q0 + 0.4 * np.sin(np.pi * lam) * np.array([1, 0.5, -0.5, 0.3, 0.5, -0.3, 0.2])
    P, R = r.fk(r.to_q(solver.joint_names, X))
    Xs, ok, perr, rerr = solver.solve(P, matrix_to_quat_xyzw(R), seed=r.to_q(solver.joint_names, X[:1])[0])
    assert ok.all() and perr.max() < 1e-3 and np.degrees(rerr.max()) < 0.5
    P2, R2 = r.fk(r.to_q(solver.joint_names, Xs))
    assert np.abs(P2 - P).max() < 1e-3
    assert np.abs(np.diff(Xs, axis=0)).max() < 0.1   # continuous joint motion


def test_ik_cold_start_with_restarts(robots):
    from daemon.ik import matrix_to_quat_xyzw
    r = robots.get("panda")
    solver = robots.ik("panda", None)
    rng = np.random.default_rng(3)
    names = solver.joint_names
    lo = np.array([r.by_name[n].lower for n in names])
    hi = np.array([r.by_name[n].upper for n in names])
    X = lo + (hi - lo) * rng.uniform(0.05, 0.95, (40, len(names)))
    X = X[[solver._free(q) for q in r.to_q(names, X)]][:20]   # reachable without self-collision
    P, R = r.fk(r.to_q(names, X))
    _, ok, perr, _ = solver.solve(P, matrix_to_quat_xyzw(R))
    assert ok.all(), perr


def test_mimic_joints_follow_their_master(robots):
    """The panda's second finger mimics the first: not an interface joint, moved by its master in FK and in
    the gate's lever arms, and the two fingers count as moving relative to each other."""
    panda = robots.get("panda")
    assert "panda_finger_joint2" not in panda.joint_names and "panda_finger_joint1" in panda.joint_names
    names = ["panda_finger_joint1"]
    closed, open_ = panda.to_q(names, np.array([[0.0]])), panda.to_q(names, np.array([[0.04]]))
    gap = []
    for q in (closed[0], open_[0]):
        g = {x["name"]: x["translation"] for x in panda.geometry_poses(q, ["panda_leftfinger_0", "panda_rightfinger_0"])}
        gap.append(np.linalg.norm(g["panda_leftfinger_0"] - g["panda_rightfinger_0"]))
    assert gap[1] - gap[0] == pytest.approx(0.08, abs=1e-6)          # both fingers moved 4 cm
    c = panda.joint_names.index("panda_finger_joint1")
    right = panda.geom.getGeometryId("panda_rightfinger_0")
    left = panda.geom.getGeometryId("panda_leftfinger_0")
    from daemon.safety import lever_arms
    lever, ancestor = lever_arms(panda)
    assert lever[c, right] == pytest.approx(1.0) and not ancestor[c, right]
    assert ancestor[c, left]


def test_two_large_meshes_alike_at_the_ends_are_two_obstacles(robots):
    """The gate caches a setup per obstacle list: the key is the whole list, not an abbreviated repr."""
    from daemon.safety import Gate
    gate = Gate(robots.get("panda"))
    rng = np.random.default_rng(0)
    V = rng.uniform(-0.05, 0.05, (2000, 3))
    W = V.copy()
    W[1000] = [0.5, 0.5, 0.5]                      # differs only in the middle
    a = gate.setup([{"name": "m", "shape": "mesh", "vertices": V}])
    b = gate.setup([{"name": "m", "shape": "mesh", "vertices": W}])
    assert a is not b


def test_a_dmp_plan_that_starts_with_an_acceleration_jump_passes(robots):
    """A DMP starts with a jump in acceleration (its forcing term is not zero at s = 1). The gate compared the
    supplied acceleration at the first point with a one-sided difference and failed the plan
    (acceleration_mismatch at index 0, found while refining); the ends are no longer compared."""
    from daemon.safety import Gate
    from plugins.learners.dmp import DmpLearner
    from daemon.learning import Demo, PlanRequest
    panda = robots.get("panda")
    names = [f"panda_joint{i}" for i in range(1, 8)]
    q0 = panda.default_values(names)
    t = np.linspace(0, 1.0, 51)
    s = t / t[-1]
    X = q0 + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * np.array([0.6, 0.3, 0, 0.3, 0, 0, 0])
    demo = Demo(t=t, positions=X, joint_names=names, robot="panda")
    model, _ = DmpLearner().fit([demo], {"n_bases": 10})
    plan = model.plan(PlanRequest.from_wire({}))
    assert abs(plan.accelerations[0]).max() > 1.0                      # the jump
    report = Gate(panda).check(names, plan.t, plan.positions, plan.velocities, plan.accelerations)
    assert report["ok"], report["first_failure"]
    lying = plan.accelerations.copy()
    lying[25] += 20.0                                                 # an interior lie is still caught
    report = Gate(panda).check(names, plan.t, plan.positions, plan.velocities, lying)
    assert report["first_failure"]["kind"] == "acceleration_mismatch"


def test_a_thousand_scene_boxes_cost_only_what_is_new_and_what_is_in_reach(panda):
    """1,000 scene boxes made the first plan take 2.1 s and every check with one new request obstacle ~1 s (the
    gate rebuilt all of them): each obstacle is built once, and those beyond every moving geometry's reach
    (by more than the widest clearance asked) get no collision pairs — they are still listed as checked."""
    import time
    from daemon.safety import world_reach
    reach = world_reach(panda.robot)
    assert 0.8 < reach < 2.5                             # the panda's arm: about a metre, bounded
    rng = np.random.default_rng(3)
    far = [{"name": f"far{i}", "shape": "box", "size": [0.05, 0.05, 0.05],
            "pose": {"position": (rng.choice([-1, 1], 3) * (reach + 0.5 + rng.random(3))).tolist(),
                     "orientation": [0, 0, 0, 1]}} for i in range(1000)]
    q0 = panda.robot.default_values(PANDA)
    q1 = q0.copy()
    q1[0] = 1.5
    t, X = seg(q0, q1, n=30)
    crate = {"name": "crate", "shape": "box", "size": [0.2, 0.2, 0.4],
             "pose": {"position": [0.25, 0.35, 0.4], "orientation": [0, 0, 0, 1]}}
    rep = panda.check(PANDA, t, X, obstacles=far)
    assert rep["ok"] and len(rep["obstacles"]) == 1000
    t0 = time.perf_counter()
    rep = panda.check(PANDA, t, X, obstacles=far + [crate])          # one new obstacle
    took = time.perf_counter() - t0
    assert not rep["ok"] and {c["b"] for c in rep["collisions"]} | {c["a"] for c in rep["collisions"]} >= {"crate"}
    assert len(rep["obstacles"]) == 1001
    assert took < 0.5, f"a check with one new obstacle next to 1,000 far ones took {took:.2f} s"
    setup = panda.setup(far + [crate])
    assert len(setup.geom.geometryObjects) < len(panda.robot.geom.geometryObjects) + 5   # the far ones: no pairs


def test_the_followed_motion_of_the_same_points_is_computed_once_by_value_and_read_only():
    """A plan's timing and its gate follow the same points: the second call is the first's result. The
    cache compares the points by value, so the same arrays changed in place are computed anew, and what it
    returns cannot be changed (a caller's t stays its own)."""
    from daemon.safety import interpolation
    rng = np.random.default_rng(3)
    t = np.linspace(0, 1, 51)
    X, V = rng.normal(size=(51, 3)), rng.normal(size=(51, 3))
    first = interpolation.followed_motion(t, X, V)
    assert interpolation.followed_motion(t.copy(), X.copy(), V.copy()) is first
    X[10, 1] += 0.5                                   # the same array, another point
    again = interpolation.followed_motion(t, X, V)
    fresh = interpolation._followed_motion(t, X, V)
    assert again is not first
    np.testing.assert_array_equal(again[0], fresh[0])
    np.testing.assert_array_equal(again[1][0], fresh[1][0])
    with pytest.raises(ValueError):
        again[1][0][0, 0] = 1.0
    lin = interpolation.followed_motion(t, X, None)    # the linear motion's samples hold the caller's times
    assert lin[1][2] is not t and t.flags.writeable
    t[0] = 0.0
