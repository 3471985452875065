"""Issue 41.2: a command stream the robot can follow without stop-and-go under load. A follower starts the first
segment as point 1 arrives and chains the rest, so with execution.lead alone each later point arrived just as the
segment before it ended: a stream late by a millisecond left the robot holding (the starvation bench counted 2–4
holds per execution under a viewer's load). execution.lookahead sends the points after the first that much
earlier: the follower's queue (off by default: a stop or a retarget takes over only after it). Judged here on the real Follower and the executor's own send times, with the
stream's delays drawn as a loaded machine gives them."""

import numpy as np

from daemon.execution.options import DEFAULTS, follower_lag, lead_of
from daemon.simulator import Follower


def follow(opts, late_ms, seed=0, dt=0.01, n=150):
    """A 1.5 s stream of points on a ``dt`` grid sent at their due times plus up to ``late_ms`` of delay, a
    follower stepped at 1 kHz; returns how often it held between two segments and its lag at the end."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    X = np.outer(np.sin(np.pi * t / t[-1]) ** 2, [0.5, -0.3])
    V = np.gradient(X, t, axis=0)
    due = np.array([t[i] - lead_of(opts, t, i) for i in range(n)])
    sent = np.maximum.accumulate(due + rng.uniform(0, late_ms, n) * 1e-3 * (rng.random(n) < 0.3))
    f = Follower(["a", "b"], X[0], np.array([10.0, 10.0]))
    k, clock, reached, first = 0, 0.0, None, 0
    while clock < t[-1] + 0.3:
        while k < n and sent[k] <= clock:
            f.command({"execution": "e", "t": float(t[k]), "names": ["a", "b"], "positions": X[k].tolist(),
                       "velocities": V[k].tolist()})
            if k == 1:
                first = f.starved            # point 1 starts the first segment: not a hold
            k += 1
        f.advance(0.001)
        clock += 0.001
        if reached is None and k == n and not f.moving:
            reached = clock
    return f.starved - first, reached - t[-1]


def test_a_stream_late_by_up_to_the_lookahead_never_holds_the_follower():
    opts = dict(DEFAULTS, lookahead=0.04)
    holds = [follow(opts, 30, seed)[0] for seed in range(5)]
    assert holds == [0] * 5, holds
    without = dict(opts, lookahead=0.0)
    assert sum(follow(without, 30, seed)[0] for seed in range(5)) > 5        # the lead alone: holds


def test_the_follower_reaches_the_end_when_the_brake_expects_it():
    """braking.brake times its points by follower_lag: the follower reaches each point that long after its plan
    time, the look-ahead queue or not (an on-time stream: the lag is the first segment less its lead)."""
    for lookahead in (0.0, 0.04):
        opts = dict(DEFAULTS, lookahead=lookahead)
        _, end_lag = follow(opts, 0.0)
        t = np.arange(150) * 0.01
        assert abs(end_lag - follower_lag(opts, t)) <= 0.002, (lookahead, end_lag, follower_lag(opts, t))


def test_the_lookahead_is_off_by_default_and_then_every_point_goes_out_as_before():
    """A stop or a retarget takes over after the queued motion (the retarget bench: 17.6 ms with none, 73 ms
    with 40 ms queued), so the default queues none: lead_of is what it was."""
    t = np.arange(10) * 0.01
    assert DEFAULTS["lookahead"] == 0.0
    assert np.allclose([lead_of(DEFAULTS, t, i) for i in range(4)], [0.0] + [min(DEFAULTS["lead"], 0.9 * 0.01)] * 3,
                       rtol=0, atol=1e-15)


def test_a_lookahead_past_what_a_follower_queues_is_refused_naming_the_key():
    import pytest
    from daemon.execution.options import execution_options
    from daemon.simulator import Follower
    assert execution_options({"lookahead": 0})["lookahead"] == 0.0
    for bad in (-0.01, 5.0, float("nan"), True):
        with pytest.raises(ValueError, match="execution.lookahead"):
            execution_options({"lookahead": bad})
    assert Follower.MAX_PENDING >= 1000            # a second of a 1 kHz plan fits its queue
