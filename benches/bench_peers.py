"""The peers' examples, timed: what tests/peers/ asserts, as a job each library does on the same data.

    python -m benches --only peers

studywolf/pydmps' draw_number_2 example (tests/peers/test_pydmps.py): imitate a handwritten "2" with 500 bases
per dimension, then roll it out at its own pace, ten times slower and four times faster. motiond does the same
job with its DMP learner: the fit (with its fit report, what ``learn`` runs) and the three plans. The same 500
bases on both sides in the first row; motiond's default bases (what the peer test fits) in the second. The
movement_primitives peers' jobs are bench_dmp's rows; dmpbbo is not on the registry, so it cannot be timed.
"""

from __future__ import annotations

import numpy as np

from benches.common import best_of_interleaved, row
from daemon.learning import Demo, PlanRequest
from plugins.learners.dmp import DmpLearner
from tests.peers.test_pydmps import number_two


def rows() -> list[dict]:
    import pydmps.dmp_discrete
    Y = number_two()
    t = np.linspace(0, 1.0, Y.shape[1])
    demo = Demo(t=t, positions=Y.T, joint_names=["x", "y"])
    learner = DmpLearner()
    plans = [PlanRequest.from_wire({"dt": 0.01, "duration": 1.0}),
             PlanRequest.from_wire({"dt": 0.1, "duration": 10.0}),
             PlanRequest.from_wire({"dt": 0.0025, "duration": 0.25})]

    def ours(params):
        def job():
            model, _ = learner.fit([demo], params)
            for req in plans:
                model.plan(req)
        return job

    def peer():
        dmp = pydmps.dmp_discrete.DMPs_discrete(n_dmps=2, n_bfs=500, ay=np.ones(2) * 10.0)
        dmp.imitate_path(y_des=Y.copy())
        for tau in (1.0, 0.1, 4.0):
            dmp.reset_state()
            dmp.rollout(tau=tau)
    same, default, anchor = best_of_interleaved([ours({"n_bases": 500}), ours({}), peer], repeat=5)
    note = "fit + plans at 1x, 10x slower, 4x faster"
    return [row("pydmps draw_number_2: imitate (500 bases) and three rollouts", same,
                "pydmps DMPs_discrete imitate_path + rollout x3", anchor, note=note),
            row("pydmps draw_number_2, motiond's default bases", default,
                "pydmps DMPs_discrete imitate_path + rollout x3 (500 bases)", anchor, note=note)]
