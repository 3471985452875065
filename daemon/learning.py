"""The learner contract and the typed objects that cross it: Demo, PlanRequest, PlanResult.

Wire messages are validated against ``schemas/`` first; the constructors here do
the checks a schema cannot (shapes, NaN/inf, increasing time) and raise
``BadRequest`` naming the field. Inside a learner, data is typed and trusted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .codec import as_array
from .errors import BadRequest

MAX_PLAN_POINTS = 2_000_000  # points × joints cap of one plan


@dataclass
class Demo:
    """A demonstration.

    t: time stamps in [s], shape (T,), strictly increasing.
    positions: joint positions, shape (T, n) (``space="joint"``), or end-effector
        positions in [m], shape (T, 3) (``space="pose"``).
    orientations: unit quaternions [x, y, z, w], shape (T, 4), pose space only.
    """

    t: np.ndarray
    positions: np.ndarray
    space: str = "joint"
    joint_names: list[str] = field(default_factory=list)
    robot: str | None = None
    label: str | None = None
    frame: str | None = None
    orientations: np.ndarray | None = None
    velocities: np.ndarray | None = None
    incomplete: bool = False
    meta: dict = field(default_factory=dict)
    id: str | None = None

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def n(self) -> int:
        return self.positions.shape[1]

    @classmethod
    def from_wire(cls, msg: dict, demo_id: str | None = None) -> "Demo":
        space = msg.get("space", "joint")
        t = as_array(msg["t"], "t", ndim=1)
        if t.shape[0] == 0:
            raise BadRequest("t: the demo is empty (no samples)")
        if t.shape[0] < 2:
            raise BadRequest(f"t: a demo needs at least 2 samples, got {t.shape[0]}")
        steps = np.diff(t)
        if (steps <= 0).any():
            i = int(np.argmax(steps <= 0)) + 1
            raise BadRequest(f"t: time must be strictly increasing; t[{i}] = {float(t[i]):.9g} follows t[{i - 1}] = {float(t[i - 1]):.9g}")
        T = t.shape[0]
        demo = cls(t=t, positions=np.zeros((T, 0)), space=space, robot=msg.get("robot"),
                   label=msg.get("label"), incomplete=bool(msg.get("incomplete", False)),
                   meta=dict(msg.get("meta") or {}), id=demo_id)
        if msg.get("smoothing") is not None:
            demo.meta["smoothing"] = msg["smoothing"]
        if msg.get("unreachable") is not None:
            demo.meta["unreachable"] = msg["unreachable"]
        if space == "joint":
            names = msg.get("joint_names")
            if not names:
                raise BadRequest("joint_names: required for a joint-space demo (name each column of positions)")
            if len(set(names)) != len(names):
                dup = sorted({x for x in names if names.count(x) > 1})
                raise BadRequest(f"joint_names: duplicate name(s) {dup}")
            demo.joint_names = list(names)
            demo.positions = as_array(msg["positions"], "positions", ndim=2, rows=T, cols=len(names))
            if msg.get("velocities") is not None:
                demo.velocities = as_array(msg["velocities"], "velocities", ndim=2, rows=T, cols=len(names))
        else:
            if not msg.get("frame"):
                raise BadRequest("frame: required for a pose-space demo (the robot frame the poses describe)")
            demo.frame = msg["frame"]
            demo.positions = as_array(msg["positions"], "positions", ndim=2, rows=T, cols=3)
            if msg.get("orientations") is None:
                raise BadRequest("orientations: required for a pose-space demo, shape [T, 4] as [x, y, z, w]")
            q = as_array(msg["orientations"], "orientations", ndim=2, rows=T, cols=4)
            norms = np.linalg.norm(q, axis=1)
            if (np.abs(norms - 1) > 1e-3).any():
                i = int(np.argmax(np.abs(norms - 1) > 1e-3))
                raise BadRequest(f"orientations: row {i} has norm {norms[i]:.6g}; quaternions must be unit [x, y, z, w]")
            demo.orientations = q / norms[:, None]
            demo.joint_names = list(msg.get("joint_names") or [])
        return demo

    def to_wire(self) -> dict:
        out = {"space": self.space, "t": self.t, "positions": self.positions, "joint_names": self.joint_names,
               "robot": self.robot, "label": self.label, "incomplete": self.incomplete}
        if self.id is not None:
            out["id"] = self.id
        if self.frame is not None:
            out["frame"] = self.frame
        if self.orientations is not None:
            out["orientations"] = self.orientations
        if self.velocities is not None:
            out["velocities"] = self.velocities
        if self.meta:
            out["meta"] = self.meta
        return out

    def summary(self) -> dict:
        return {"robot": self.robot, "label": self.label, "space": self.space, "joint_names": self.joint_names,
                "frame": self.frame, "samples": int(self.t.shape[0]), "duration": self.duration,
                "incomplete": self.incomplete}


@dataclass
class PlanRequest:
    """A plan request after schema validation; ``start``/``goal`` are parsed by the model."""

    start: object = None
    goal: object = None
    start_velocity: object = None
    duration: float | None = None
    dt: float = 0.02
    goal_tolerance: float | None = None
    max_duration: float | None = None
    t0: float = 0.0
    origin: object = None
    kinematics: object = None   # set by the daemon for coupled plans: f(y, ẏ) -> (x, ẋ, J) of a robot frame
    obstacles: list = field(default_factory=list)
    raw: dict = field(default_factory=dict)

    @classmethod
    def from_wire(cls, msg: dict) -> "PlanRequest":
        return cls(start=msg.get("start"), goal=msg.get("goal"), start_velocity=msg.get("start_velocity"),
                   duration=msg.get("duration"), dt=float(msg.get("dt", 0.02)),
                   goal_tolerance=msg.get("goal_tolerance"), max_duration=msg.get("max_duration"),
                   t0=float(msg.get("t0", 0.0)), origin=msg.get("origin"), obstacles=list(msg.get("obstacles") or []), raw=msg)

    def vector(self, name: str, n: int, default: np.ndarray) -> np.ndarray:
        """``start``/``goal``/``start_velocity`` as a length-``n`` vector, or ``default``."""
        value = getattr(self, name)
        if value is None:
            return np.array(default, dtype=float)
        return as_array(value, name, ndim=1, cols=n)


@dataclass
class PlanResult:
    """A planned trajectory. Shapes: t (N,), positions/velocities/accelerations (N, n)."""

    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    reached_goal: bool
    stop_reason: str
    goal_error: float
    extra: dict = field(default_factory=dict)


def horizon(req: "PlanRequest", duration: float) -> float:
    """Where integration stops: ``duration``, or ``max_duration`` (default 2·duration + 1 s) with a goal
    tolerance. Checks that ``t0`` is inside the movement and ``max_duration`` is not shorter than it."""
    if req.t0 >= duration:
        raise BadRequest(f"t0: {req.t0} s is not before the end of the movement ({duration} s)")
    if req.goal_tolerance is None:
        return duration
    t_end = float(req.max_duration) if req.max_duration is not None else 2.0 * duration + 1.0
    if t_end < duration:
        raise BadRequest(f"max_duration: {t_end} s is shorter than duration {duration} s")
    return t_end


def settle(err: np.ndarray, n_dur: int, tol: float | None) -> tuple[int, str]:
    """Where a plan with ``goal_tolerance`` ends: the last index to keep and the stop reason.

    err: distance to the goal per point; n_dur: the index where ``duration`` is reached. The plan
    runs past ``duration`` until err ≤ tol, up to the end of the grid (``max_duration``).
    """
    if tol is None:
        return len(err) - 1, "duration"
    within = np.nonzero(err[n_dur:] <= tol)[0]
    if not within.size:
        return len(err) - 1, "max_duration"
    return n_dur + int(within[0]), "duration" if within[0] == 0 else "goal_reached"


class Model:
    """A learned primitive. Subclasses set the attributes and implement ``plan``/``to_data``."""

    learner: str = ""
    version: int = 1
    space: str = "joint"
    joint_names: list[str]
    robot: str | None = None
    duration: float = 0.0

    def plan(self, request: PlanRequest) -> PlanResult:
        raise NotImplementedError

    def to_data(self) -> dict:
        """The model as plain data (msgpack-able: numbers, strings, numpy arrays)."""
        raise NotImplementedError


def from_data(cls, data: dict, learner: str):
    """A model class from its plain data, refusing versions this daemon cannot read."""
    data = dict(data)
    version = data.pop("version", 1)
    if version != cls.version:
        raise BadRequest(f"model: {learner} model version {version} cannot be read here (this daemon reads "
                         f"version {cls.version}); learn it again")
    return cls(**data)


class Learner:
    """A learner plugin: ``fit`` demos into a Model; ``load`` it back from plain data."""

    name: str = ""
    space: str = "joint"
    min_demos: int = 1
    max_demos: int | None = 1

    def fit(self, demos: list[Demo], params: dict) -> tuple[Model, dict]:
        """Return the model and a fit report (e.g. per-joint RMSE)."""
        raise NotImplementedError

    def load(self, data: dict) -> Model:
        raise NotImplementedError


def check_params(params: dict, spec: dict, learner: str) -> dict:
    """Validate ``params`` against ``spec = {name: (type, default, check, help)}``.

    Raises BadRequest naming ``params.<name>``; returns params with defaults filled.
    """
    unknown = sorted(set(params) - set(spec))
    if unknown:
        raise BadRequest(f"params: unknown parameter(s) {unknown} for learner {learner!r}; known: {sorted(spec)}")
    out = {}
    for name, (typ, default, ok, help_) in spec.items():
        v = params.get(name, default)
        if v is not None:
            if typ is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if not isinstance(v, typ) or isinstance(v, bool) and typ is not bool:
                raise BadRequest(f"params.{name}: expected {typ.__name__}, got {type(v).__name__} ({help_})")
            if ok is not None and not ok(v):
                raise BadRequest(f"params.{name}: {v!r} is out of range ({help_})")
        out[name] = v
    return out
