"""A learner: keep a demo's start, goal and duration; plan the minimum-jerk path to any goal."""
import numpy as np

from daemon import hookimpl
from daemon.errors import BadRequest
from daemon.learning import Learner, Model, PlanResult, from_data


class MinJerkModel(Model):
    learner, version = "minjerk", 1

    def __init__(self, joint_names, robot, duration, start, goal):
        self.joint_names, self.robot, self.duration = list(joint_names), robot, float(duration)
        self.start, self.goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)

    def plan(self, req) -> PlanResult:
        if req.t0:
            raise BadRequest("t0: the minjerk learner plans whole movements only")
        n, T = len(self.joint_names), float(req.duration or self.duration)
        x0, g = req.vector("start", n, self.start), req.vector("goal", n, self.goal)
        t = np.linspace(0.0, T, max(2, int(round(T / req.dt)) + 1))
        s = (t / T)[:, None]
        p, dp, ddp = 10 * s**3 - 15 * s**4 + 6 * s**5, (30 * s**2 - 60 * s**3 + 30 * s**4) / T, \
            (60 * s - 180 * s**2 + 120 * s**3) / T**2
        return PlanResult(t, x0 + p * (g - x0), dp * (g - x0), ddp * (g - x0),
                          reached_goal=True, stop_reason="duration", goal_error=0.0)

    def to_data(self) -> dict:
        return {"version": self.version, "joint_names": self.joint_names, "robot": self.robot,
                "duration": self.duration, "start": self.start, "goal": self.goal}


class MinJerkLearner(Learner):
    name = "minjerk"

    def fit(self, demos, params):
        d = demos[0]
        model = MinJerkModel(d.joint_names, d.robot, d.duration, d.positions[0], d.positions[-1])
        return model, {"samples": int(d.t.shape[0])}

    def load(self, data: dict) -> MinJerkModel:
        return from_data(MinJerkModel, data, self.name)


@hookimpl
def register_learners(register):
    register(MinJerkLearner, name="minjerk")
