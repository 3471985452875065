"""Plans timed to the robot's limits (issue 43.1): ``timing`` demo (default), fastest, exact — over Zenoh, judged
by the gate's own report and by this test's own finite differences of the plan."""

import numpy as np
import pytest

from daemon.codec import decode_arrays
from tests.test_robot_services import DEFAULT, PANDA, panda_demo


@pytest.fixture
def reach(client):
    demo = client.call("demos/add", panda_demo(T=150, duration=3.0))["id"]
    return client.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]


def limits(daemon):
    joints = daemon.robots.get("panda").columns(PANDA)
    return np.array([j.velocity for j in joints]), np.array([j.acceleration for j in joints])


def test_a_plan_asked_too_fast_is_stretched_to_the_limits_not_refused(client, daemon, reach):
    """A learned reach asked for 0.4 s came back 1.76× over the velocity and 5.1× over the acceleration limit,
    marked unsafe: the DMP user expects τ to stretch."""
    goal = (DEFAULT + [1.0, 0.2, 0, 0.2, 0, 0, 0]).tolist()
    exact = decode_arrays(client.call("plan", {"model": reach, "goal": goal, "duration": 0.4, "timing": "exact"}))
    assert not exact["check"]["ok"] and exact["timing"]["stretch"] == 1.0
    assert exact["timing"]["limiting"].startswith("panda_joint1 ")            # the limit it breaks, named
    demo = decode_arrays(client.call("plan", {"model": reach, "goal": goal, "duration": 0.4}))
    tm = demo["timing"]
    assert demo["check"]["ok"], demo["check"]["first_failure"]
    assert tm["mode"] == "demo" and tm["requested"] == pytest.approx(0.4, abs=1e-9)
    assert tm["stretch"] > 1.5 and tm["duration"] == pytest.approx(0.4 * tm["stretch"], rel=1e-9)
    assert tm["limiting"] in {f"{n} {k}" for n in PANDA for k in ("velocity", "acceleration")}
    # the same points, uniformly slower: the demonstrated profile kept
    assert np.allclose(demo["positions"], exact["positions"])
    assert np.allclose(demo["t"], exact["t"] * tm["stretch"])
    vmax, amax = limits(daemon)
    v = np.diff(demo["positions"], axis=0) / np.diff(demo["t"])[:, None]
    a = np.diff(demo["velocities"], axis=0) / np.diff(demo["t"])[:, None]
    assert (np.abs(v) <= vmax * 1.001).all() and (np.abs(a) <= amax * 1.001).all()
    # ... and by the least factor: a little faster breaks a limit
    t = demo["t"] / 1.05
    again = client.call("check", {"robot": "panda", "trajectory": {
        "joint_names": PANDA, "t": t, "positions": demo["positions"], "velocities": demo["velocities"] * 1.05}})
    assert not again["ok"]


def test_a_slow_enough_plan_is_not_touched(client, reach):
    plan = decode_arrays(client.call("plan", {"model": reach, "duration": 6.0}))
    assert plan["check"]["ok"] and plan["timing"]["stretch"] == 1.0 and plan["timing"]["limiting"] is None
    assert plan["t"][-1] == pytest.approx(6.0, abs=0.03)


def test_fastest_is_time_optimal_along_the_same_path_within_the_limits(client, daemon, reach):
    goal = (DEFAULT + [1.0, 0.2, 0, 0.2, 0, 0, 0]).tolist()
    slow = decode_arrays(client.call("plan", {"model": reach, "goal": goal, "duration": 8.0}))
    fast = decode_arrays(client.call("plan", {"model": reach, "goal": goal, "duration": 8.0, "timing": "fastest"}))
    assert fast["check"]["ok"], fast["check"]["first_failure"]
    assert fast["timing"]["mode"] == "fastest" and fast["t"][-1] < 0.5 * slow["t"][-1]
    assert np.allclose(fast["positions"][0], slow["positions"][0], atol=1e-12)
    assert np.allclose(fast["positions"][-1], slow["positions"][-1], atol=1e-12)      # the same ends, exactly
    # on the same path: every fast sample lies on the slow plan's polyline (within its sampling)
    P, Q = slow["positions"], fast["positions"]
    d = np.min(np.linalg.norm(Q[:, None, :] - P[None, :, :], axis=2), axis=1)
    assert d.max() < 0.02
    # and at the limits: some joint uses at least 80 % of its velocity or acceleration limit
    vmax, amax = limits(daemon)
    v = np.abs(fast["velocities"]).max(axis=0) / vmax
    a = np.abs(fast["accelerations"]).max(axis=0) / amax
    assert max(v.max(), a.max()) > 0.8


def test_retime_times_a_clients_path_to_the_limits_with_the_same_ends(client, daemon, tmp_path):
    """Issue 43.2: motiond/retime (fastest and scale), execute {retime: true}, and the CLI verb."""
    from tests.test_cli import cli
    t = np.linspace(0, 10.0, 201)                        # a slow, sparse client path
    s = t / 10.0
    X = DEFAULT + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [0.9, 0.3, 0, 0.3, 0, 0, 0])
    vmax, amax = limits(daemon)
    fast = decode_arrays(client.call("retime", {"robot": "panda", "trajectory": {
        "joint_names": PANDA, "t": t, "positions": X}}))
    tr = fast["trajectory"]
    assert fast["timing"] == "fastest" and fast["duration"] < 3.0 and fast["limiting"]
    assert np.array_equal(tr["positions"][0], X[0]) and np.array_equal(tr["positions"][-1], X[-1])
    rep = client.call("check", {"robot": "panda", "trajectory": {k: tr[k] for k in ("joint_names", "t", "positions",
                                                                                     "velocities")}})
    assert rep["ok"], rep["first_failure"]
    scaled = decode_arrays(client.call("retime", {"robot": "panda", "timing": "scale", "trajectory": {
        "joint_names": PANDA, "t": t, "positions": X}}))
    st = scaled["trajectory"]
    assert np.array_equal(st["positions"], X) and scaled["duration"] < 10.0            # the same points, faster
    assert np.allclose(np.diff(st["t"]) / np.diff(t), np.diff(st["t"])[0] / np.diff(t)[0])   # uniformly
    assert max(np.abs(st["velocities"]).max(axis=0).max() / vmax.min(), 0) > 0 and scaled["limiting"]
    without_t = decode_arrays(client.call("retime", {"robot": "panda", "trajectory": {
        "joint_names": PANDA, "positions": X}}))
    assert abs(without_t["duration"] - fast["duration"]) < 0.2 * fast["duration"]     # the path alone suffices
    # the CLI verb writes what it made
    path = tmp_path / "slow.csv"
    np.savetxt(path, np.column_stack([t, X]), delimiter=",", header=",".join(["t", *PANDA]), comments="")
    out = cli("retime", str(path), "--robot", "panda", "--out", str(tmp_path / "fast.npz"),
              "--connect", daemon.cfg.listen[0])
    assert out.returncode == 0 and "fastest" in out.stdout, out.stderr
    with np.load(tmp_path / "fast.npz") as z:
        assert z["t"][-1] == pytest.approx(fast["duration"], rel=1e-6)


@pytest.mark.parametrize("cut", ["end", "start"])
def test_a_demo_recorded_while_the_arm_still_moved_plans_to_rest_and_passes_the_gate(client, daemon, cut):
    """Issue 43.4: a recording stopped before the arm was at rest (or started after it moved) gave plans the gate
    refused. The plan of such a demo ends at rest and passes the gate, in each timing; its limits are judged
    here by finite differences of the returned positions."""
    t = np.linspace(0, 2, 201)
    phase = np.sin(1.25 * np.pi * t / 2) if cut == "end" else np.sin(np.pi * (0.25 + 0.375 * t))
    X = DEFAULT + np.outer(phase, [0.4, 0.2, 0, 0.3, 0, 0, 0])
    assert np.abs(np.gradient(X, t, axis=0)[-1 if cut == "end" else 0]).max() > 0.1      # really moving there
    demo = client.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = client.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    robot = daemon.robots.get("panda")
    vmax = np.array([j.velocity for j in robot.columns(PANDA)])
    for timing in ("demo", "exact", "fastest"):
        plan = decode_arrays(client.call("plan", {"model": model, "timing": timing, "dt": 0.01}))
        assert plan["check"]["ok"], (timing, plan["check"]["first_failure"])
        tp, P = np.asarray(plan["t"]), np.asarray(plan["positions"])
        assert np.abs(np.asarray(plan["velocities"])[-1]).max() < 1e-6, timing      # at rest at the end
        v = np.diff(P, axis=0) / np.diff(tp)[:, None]
        assert (np.abs(v) <= 1.02 * vmax).all(), timing
        assert np.abs(v[-1]).max() < 0.05, timing


def test_the_timing_chart_draws_velocity_and_acceleration_against_the_limits(daemon, client, tmp_path):
    """``motiond timing PLAN``: finite differences of the plan's own positions against the robot's limits. A plan
    timed to the limits (``fastest``) stays under them in every slice; the same plan asked too fast with
    ``exact`` shows the slices past them (``!``) and its largest ratio over 1."""
    from tests.test_cli import cli
    from tests.test_safe_execution import DEFAULT, PANDA, quintic
    t, X, _ = quintic(DEFAULT, DEFAULT + [0.6, 0.3, 0, 0.4, 0, 0, 0], 2.0, 201)
    demo = client.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
    model = client.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    ep = ["--connect", daemon.cfg.listen[0]]
    fast = client.call("plan", {"model": model, "duration": 0.3, "timing": "fastest"})["id"]
    rushed = client.call("plan", {"model": model, "duration": 0.3, "timing": "exact", "check": False})["id"]
    drawn = cli("timing", fast, *ep)
    assert drawn.returncode == 0, drawn.stderr
    lines = drawn.stdout.splitlines()
    assert lines[0].split()[:2] == ["t", "[s]"] and len(lines) == 22, drawn.stdout     # header, 20 slices, summary
    assert "!" not in "".join(lines[1:-1]), drawn.stdout
    import json
    fast_max = json.loads(cli("timing", fast, "--json", *ep).stdout)
    assert 0.9 <= max(fast_max["velocity_ratio_max"], fast_max["acceleration_ratio_max"]) <= 1.05, fast_max
    rushed_drawn = cli("timing", rushed, "--rows", "10", *ep)
    assert rushed_drawn.returncode == 0 and "!" in rushed_drawn.stdout and len(rushed_drawn.stdout.splitlines()) == 12
    rushed_max = json.loads(cli("timing", rushed, "--json", *ep).stdout)
    assert rushed_max["velocity_ratio_max"] > 1.5, rushed_max
    assert cli("timing", fast, "--rows", "0", *ep).returncode == 2
    assert cli("timing", "p-nope", *ep).returncode == 1


def test_fastest_builds_toppras_constraints_once_per_set_of_limits_and_times_alike_with_them():
    """The constraints are kept per robot's limits (their constructors print the limits, 0.15 ms each): a second
    path of the same robot reuses them and is timed as the first was; other limits get constraints of their own."""
    from daemon import timing
    from plugins.robots import preset_factory
    joints = preset_factory("panda")("panda", {}).columns(PANDA)
    t = np.linspace(0, 6.0, 301)
    s = t / 6.0
    X = DEFAULT + np.outer(10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5, [0.9, 0.3, 0, 0.3, 0, 0, 0])
    timing._constraints.cache_clear()
    first = timing.fastest(PANDA, joints, t, X, 0.01)
    again = timing.fastest(PANDA, joints, t, X, 0.01)
    assert timing._constraints.cache_info().misses == 1 and timing._constraints.cache_info().hits == 1
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    vmax, amax = timing.limits_of(joints)
    slow = timing._constraints((vmax / 2).tobytes(), amax.tobytes())
    assert slow is not timing._constraints(vmax.tobytes(), amax.tobytes())
    np.testing.assert_allclose(slow[0].vlim[:, 1], vmax / 2 * timing.FASTEST_SHARE)
    # a robot with half the velocity limits is timed with its own constraints: slower, within its limits
    import dataclasses
    half = [dataclasses.replace(j, velocity=j.velocity / 2) for j in joints]
    th, Xh, Vh, _ = timing.fastest(PANDA, half, t, X, 0.01)
    assert th[-1] > first[0][-1] * 1.2
    assert (np.abs(Vh) <= vmax / 2 * (1 + 1e-9)).all()
