"""The rhythmic DMP (Ijspeert et al. 2013 §2.2) over Zenoh: learned from a recorded wave with jittered times,
noise and a start in mid-movement; planned for cycles with a new amplitude and anchor, starting and ending at
rest; gated on the panda; judged against the noise-free wave it was recorded from."""

import numpy as np
import pytest

from benches.bench_rhythmic import PERIOD, truth, wave_demo
from daemon import codec
from daemon.client import Client, RemoteError
from tests.conftest import start_daemon

PANDA = [f"panda_joint{i}" for i in range(1, 8)]


@pytest.fixture(scope="module")
def wave(tmp_path_factory):
    d, ep = start_daemon(tmp_path_factory.mktemp("rhythmic") / "data", simulate=["panda"])
    c = Client([ep], timeout=60)
    t, X, shift = wave_demo()
    did = c.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X, "label": "wave"})["id"]
    learned = c.call("learn", {"learner": "rhythmic_dmp", "demos": [did]})
    try:
        yield c, learned, shift
    finally:
        c.close()
        d.stop()


def test_the_period_and_the_cycle_are_learned_from_a_noisy_jittered_demo(wave):
    """Period within 0.1 % (the autocorrelation's lag alone was 1 % off, which drifts the phase 4 % of a period
    over the demo: the steady cycle then missed the wave by ~2.7 % of its range); the steady period of a plan
    within 1 mrad RMS of the noise-free wave (the demo's noise is 1 mrad; pydmps' rhythmic DMP, given the
    true period, is 7 mrad off in the bench)."""
    c, learned, shift = wave
    fit = learned["fit"]
    assert abs(fit["period"] - PERIOD) < 1e-3 * PERIOD, fit["period"]
    plan = codec.decode_arrays(c.call("plan", {"cycles": 4, "dt": 0.005}))
    p = plan["period"]
    steady = (plan["t"] >= 2 * p) & (plan["t"] < 3 * p)
    err = np.sqrt(np.mean((plan["positions"][steady] - truth(plan["t"][steady] + shift)) ** 2))
    assert err < 1e-3, err
    assert plan["check"]["ok"], plan["check"].get("first_failure")           # gated on the panda like any plan


def test_a_plan_starts_and_ends_at_rest_with_continuous_acceleration(wave):
    c, learned, _ = wave
    anchor = np.array(learned["fit"]["anchor"])
    plan = codec.decode_arrays(c.call("plan", {"cycles": 3, "dt": 0.005, "start": anchor.tolist()}))
    V, A = plan["velocities"], plan["accelerations"]
    assert np.abs(V[0]).max() == 0 and np.abs(V[-1]).max() < 1e-6 and np.abs(A[-1]).max() < 1e-4
    assert np.abs(A[0]).max() < 0.05                                       # the forcing ramps in from zero
    jump = np.abs(np.diff(A, axis=0)).max()
    assert jump < 0.05 * np.abs(A).max(), jump                              # no step in acceleration anywhere
    assert np.abs(plan["positions"][-1] - anchor).max() < 1e-6 and plan["cycles"] == 3


def test_a_new_amplitude_anchor_and_tempo(wave):
    c, learned, _ = wave
    anchor = np.array(learned["fit"]["anchor"])
    base = codec.decode_arrays(c.call("plan", {"cycles": 4, "dt": 0.01, "check": False}))
    new = codec.decode_arrays(c.call("plan", {"cycles": 4, "dt": 0.01, "amplitude": 0.5,
                                              "goal": (anchor + 0.05).tolist(), "check": False}))
    p = base["period"]
    mid = (base["t"] >= 2 * p) & (base["t"] < 3 * p)
    moving = np.ptp(base["positions"][mid], axis=0) > 0.05
    assert moving.any(), np.ptp(base["positions"][mid], axis=0)   # not vacuous: the ratios below are of something
    ratio = np.ptp(new["positions"][mid], axis=0)[moving] / np.ptp(base["positions"][mid], axis=0)[moving]
    assert np.allclose(ratio, 0.5, atol=0.01), ratio
    centre = new["positions"][mid].mean(axis=0) - base["positions"][mid].mean(axis=0)
    assert np.allclose(centre, 0.05, atol=2e-3), centre
    fast = codec.decode_arrays(c.call("plan", {"cycles": 4, "duration": 4.0, "dt": 0.01, "check": False}))
    assert abs(fast["period"] - 1.0) < 1e-9 and abs(fast["t"][-1] - 4.25) < 0.02     # 4 s + ¼ period at rest


def test_wrong_requests_name_the_field(wave):
    c, learned, _ = wave
    for req, field in (({"cycles": 0}, "cycles"), ({"amplitude": [1, 2]}, "amplitude"), ({"t0": 0.5}, "t0"),
                       ({"goal_tolerance": 0.01}, "goal_tolerance")):
        with pytest.raises(RemoteError) as e:
            c.call("plan", req)
        assert e.value.code == "bad_request" and e.value.message.startswith(field), e.value.message
    t = np.linspace(0, 1.0, 101)
    one = c.call("demos/add", {"joint_names": ["a"], "t": t, "positions": np.sin(2 * np.pi * t)[:, None]})["id"]
    with pytest.raises(RemoteError) as e:
        c.call("learn", {"learner": "rhythmic_dmp", "demos": [one]})
    assert e.value.code == "bad_request" and e.value.message.startswith("demos[0]"), e.value.message
    dmp = c.call("learn", {"learner": "dmp", "demos": [one], "activate": False})["model"]["id"]
    with pytest.raises(RemoteError) as e:
        c.call("plan", {"model": dmp, "cycles": 2})
    assert e.value.code == "bad_request" and e.value.message.startswith("cycles: only rhythmic"), e.value.message
