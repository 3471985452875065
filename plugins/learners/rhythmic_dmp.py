"""The ``rhythmic_dmp`` learner: a periodic movement primitive (Ijspeert et al. 2013, §2.2).

Canonical system: a phase φ(t) = Ω t, Ω = 2π / period. Transformation system (α = 25, β = α/4,
critically damped) around an anchor g, the movement's mid position:

    ÿ = Ω² [ α β (g − y) − (α/Ω) ẏ + a · e(t) · f(φ) ]

with the forcing term a weighted mean of von Mises bases on the circle,

    f(φ) = Σᵢ ψᵢ(φ) wᵢ / Σᵢ ψᵢ(φ),   ψᵢ(φ) = exp(h (cos(φ − cᵢ) − 1)),   cᵢ = 2π i / N.

Learning from one demo of several periods: the period is estimated from the demo's autocorrelation
(or given as ``params.period``), positions and their derivatives come from the least-squares spline
of the library (``library_forces.resample``: the demo's own times, noise averaged, no jumps at gaps),
the anchor is the mean over whole periods, and the weights are the ridge least squares of the target
force ``f = ÿ/Ω² + (α/Ω) ẏ − α β (g − y)`` on the bases at each sample's phase.

Planning: ``cycles`` periods (default: as many as the demo had), a new ``duration`` (changes the
period: duration / cycles), a new anchor (``goal``), a new ``amplitude`` (a factor a, one per joint
or one for all); the movement starts at rest at ``start`` (default the anchor) and ends at rest at
the anchor: the envelope e(t) ramps the forcing term in over the first period and out over the last
(a quintic smoothstep, so position, velocity and acceleration stay continuous). The system is
integrated exactly for the piecewise-linear input (``dmp.spring_response``), vectorised.
"""

from __future__ import annotations

import math

import numpy as np

from daemon import hookimpl
from daemon.errors import BadRequest
from daemon.learning import Learner, Model, PlanRequest, PlanResult, check_params, from_data

from .dmp import spring_response
from .library_forces import resample

ALPHA = 25.0
BETA = ALPHA / 4.0
SETTLE_PERIODS = 0.25       # after the last period: the spring comes to rest at the anchor

PARAMS = {
    "n_bases": (int, 25, lambda v: 3 <= v <= 500, "von Mises bases on the circle of the phase"),
    "width": (float, 1.0, lambda v: v > 0, "basis concentration h = width × n_bases (neighbours cross at "
                                            "~0.9 of their peak; 2.5, narrower, let the demo's noise through: "
                                            "8× the jerk)"),
    "period": (float, None, lambda v: 0.01 <= v <= 3600, "the demo's period [s] (default: estimated)"),
    "ridge": (float, 1e-8, lambda v: v >= 0, "ridge regularisation, relative to the mean feature energy"),
}


def basis(phi: np.ndarray, n_bases: int, h: float) -> np.ndarray:
    """Normalised von Mises features (len(phi), n_bases): each row sums to 1."""
    c = 2.0 * np.pi * np.arange(n_bases) / n_bases
    psi = np.exp(h * (np.cos(phi[:, None] - c[None, :]) - 1.0))
    return psi / psi.sum(axis=1, keepdims=True)


def estimate_period(t: np.ndarray, y: np.ndarray) -> float:
    """The period of a periodic demo (uniform t) from the summed normalised autocorrelation of its DoFs: the
    first peak after the first zero crossing within 80 % of the highest, refined by a parabola."""
    x = y - y.mean(axis=0)
    keep = x.std(axis=0) > 1e-9 * max(float(np.abs(y).max()), 1.0)
    if not keep.any():
        raise BadRequest("demos[0]: the demo does not move; a rhythmic movement needs a periodic demo")
    x = x[:, keep] / x[:, keep].std(axis=0)
    m = len(x)
    n = 1 << int(np.ceil(np.log2(2 * m)))
    F = np.fft.rfft(x, n, axis=0)
    ac = np.fft.irfft((F * F.conj()).real, n, axis=0)[:m].sum(axis=1)
    ac /= ac[0] * (m - np.arange(m)) / m                    # unbiased: the overlap shrinks with the lag
    below = np.nonzero(ac < 0)[0]
    start = int(below[0]) if below.size else m
    stop = int(0.75 * m)                                     # at least 4/3 of a period must be left to compare
    if start >= stop:
        raise BadRequest("demos[0]: no period found; a rhythmic demo needs at least two periods (or give "
                         "params.period)")
    seg = ac[start:stop]
    peaks = np.nonzero((seg[1:-1] >= seg[:-2]) & (seg[1:-1] >= seg[2:]))[0] + 1
    if peaks.size == 0:
        raise BadRequest("demos[0]: no period found; a rhythmic demo needs at least two periods (or give "
                         "params.period)")
    # the first peak nearly as high as the highest: multiples of the period correlate as well, the first is it
    k = start + int(peaks[np.nonzero(seg[peaks] >= 0.8 * seg[peaks].max())[0][0]])
    if 0 < k < m - 1:
        a, b, c = ac[k - 1], ac[k], ac[k + 1]
        den = a - 2 * b + c
        k = k + (0.5 * (a - c) / den if den < 0 else 0.0)
    dt = (t[-1] - t[0]) / (len(t) - 1)
    return float(k * dt)


def refine_period(t: np.ndarray, Y: np.ndarray, period: float, n_bases: int, h: float) -> float:
    """The period within ±6 % of ``period`` whose phase explains the positions best: the least-squares residual
    of Y on the bases at phase 2π t / period (the autocorrelation's lag is only as fine as the samples, and a
    1 % error drifts the phase by 4 % of a period over four periods)."""
    from scipy.optimize import minimize_scalar
    Yc = Y - Y.mean(axis=0)

    def residual(p):
        Phi = basis(2.0 * np.pi * t / p, n_bases, h)
        C, *_ = np.linalg.lstsq(Phi, Yc, rcond=None)
        return float(np.sum((Phi @ C - Yc) ** 2))
    best = minimize_scalar(residual, bounds=(0.94 * period, 1.06 * period), method="bounded",
                           options={"xatol": 1e-5 * period})
    return float(best.x)


def envelope(t: np.ndarray, period: float, total: float) -> np.ndarray:
    """0 → 1 over the first period, 1 → 0 over the last one (quintic smoothsteps), 0 after ``total``."""
    def smooth(s):
        s = np.clip(s, 0.0, 1.0)
        return s * s * s * (10 - 15 * s + 6 * s * s)
    return np.minimum(smooth(t / period), smooth((total - t) / period))


class RhythmicDmp(Model):
    learner = "rhythmic_dmp"
    version = 1
    rhythmic = True           # takes cycles / amplitude in a plan request

    def __init__(self, *, joint_names, robot, period, anchor, weights, width, cycles, params, fit_rmse=None):
        self.joint_names = list(joint_names)
        self.robot = robot
        self.period = float(period)
        self.anchor = np.asarray(anchor, dtype=float)
        self.weights = np.asarray(weights, dtype=float)     # (N, n)
        self.width = float(width)
        self.cycles = int(cycles)
        self.params = dict(params)
        self.duration = self.cycles * self.period
        self.fit_rmse = fit_rmse

    def to_data(self) -> dict:
        return {"version": self.version, "joint_names": self.joint_names, "robot": self.robot,
                "period": self.period, "anchor": self.anchor, "weights": self.weights, "width": self.width,
                "cycles": self.cycles, "params": self.params}

    def force(self, phi: np.ndarray) -> np.ndarray:
        N = len(self.weights)
        return basis(phi, N, self.width * N) @ self.weights

    def plan(self, req: PlanRequest) -> PlanResult:
        n = len(self.joint_names)
        if req.t0:
            raise BadRequest("t0: a rhythmic movement starts at rest at its start (t0 is not supported)")
        if req.goal_tolerance is not None:
            raise BadRequest("goal_tolerance: a rhythmic movement runs for its cycles (use cycles or duration)")
        cycles = req.raw.get("cycles")
        cycles = self.cycles if cycles is None else cycles
        if not (isinstance(cycles, (int, float)) and not isinstance(cycles, bool) and 1 <= cycles <= 10_000):
            raise BadRequest(f"cycles: expected a number of periods from 1 to 10000, got {cycles!r}")
        period = self.period if req.duration is None else float(req.duration) / cycles
        if not 0.01 <= period <= 3600:
            raise BadRequest(f"duration: {req.duration} s for {cycles} cycles is a period of {period:.4g} s "
                             "(0.01 to 3600 s)")
        anchor = req.vector("goal", n, self.anchor)
        start = req.vector("start", n, anchor)
        amp = req.raw.get("amplitude", 1.0)
        amplitude = np.asarray(amp if isinstance(amp, list) else [amp] * n, dtype=float) \
            if isinstance(amp, (int, float, list)) and not isinstance(amp, bool) else None
        if amplitude is None or amplitude.shape != (n,) or not np.all(np.isfinite(amplitude)) \
                or np.abs(amplitude).max() > 100:
            raise BadRequest(f"amplitude: expected a factor (|a| ≤ 100) or one per joint ({n}), got {amp!r}")
        total = cycles * period
        end = total + SETTLE_PERIODS * period
        dt = float(req.dt)
        steps = int(math.ceil(end / dt)) + 1
        if steps > 200_000:
            raise BadRequest(f"dt: {steps} points for {end:.3g} s; at most 200000 (a larger dt, or fewer cycles)")
        t = np.arange(steps) * dt
        omega_c = 2.0 * np.pi / period
        f = self.force(omega_c * t) * (envelope(t, period, total)[:, None] * amplitude[None, :])
        omega = omega_c * math.sqrt(ALPHA * BETA)            # the spring's natural frequency (critically damped)
        u = omega_c * omega_c * f
        e, v, a = spring_response(start - anchor, np.zeros(n), u, omega, dt, t)
        y = e + anchor
        return PlanResult(t=t, positions=y, velocities=v, accelerations=a, reached_goal=True,
                          stop_reason="duration", goal_error=float(np.abs(y[-1] - anchor).max()),
                          extra={"goal": anchor, "period": period, "cycles": cycles})


class RhythmicDmpLearner(Learner):
    name = "rhythmic_dmp"
    space = "joint"
    min_demos = 1
    max_demos = 1

    def fit(self, demos, params):
        p = check_params(params, PARAMS, self.name)
        d = demos[0]
        if d.space != "joint":
            raise BadRequest(f"demos: demo {d.id} is in {d.space!r} space; rhythmic_dmp learns joint demos")
        t, y = np.asarray(d.t, float), np.asarray(d.positions, float)
        if len(t) < 20:
            raise BadRequest(f"demos[0]: {len(t)} samples; a rhythmic demo needs at least 20 (two periods)")
        rows = int(min(max(len(t), 200), 20_000))
        duration = float(t[-1] - t[0])
        report: dict = {}
        Y, Yd, Ydd = resample(t, y, 1.0, rows, report)     # derivatives with respect to u = t / duration
        tt = np.linspace(0.0, duration, rows)
        Yd, Ydd = Yd / duration, Ydd / duration ** 2
        N = p["n_bases"]
        period = p["period"] or refine_period(tt, Y, estimate_period(tt, Y), N, p["width"] * N)
        whole = int(duration // period)
        if whole < 1 or duration < 1.5 * period:
            raise BadRequest(f"demos[0]: {duration:.3g} s hold {duration / period:.2f} periods of {period:.3g} s; "
                             "a rhythmic demo needs at least one and a half")
        sel = tt <= whole * period
        anchor = Y[sel].mean(axis=0)
        omega = 2.0 * np.pi / period
        target = Ydd / omega ** 2 + (ALPHA / omega) * Yd - ALPHA * BETA * (anchor - Y)
        Phi = basis(omega * tt, N, p["width"] * N)
        G = Phi.T @ Phi
        G[np.diag_indices(N)] += p["ridge"] * np.trace(G) / N
        W = np.linalg.solve(G, Phi.T @ target)
        fit_rmse = np.sqrt(np.mean((Phi @ W - target) ** 2, axis=0))
        model = RhythmicDmp(joint_names=d.joint_names, robot=d.robot, period=period, anchor=anchor, weights=W,
                            width=p["width"], cycles=whole, params={k: v for k, v in p.items() if v is not None})
        # reproduction: the demo's steady cycles against the model's, on the demo's phase
        repro = self._steady(model, tt[sel], Y[sel])
        span = np.maximum(np.ptp(Y, axis=0), 1e-12)
        return model, {"period": period, "periods": duration / period, "anchor": anchor.tolist(),
                       "force_rmse": fit_rmse.tolist(), "rmse": repro.tolist(),
                       "rmse_of_range": (repro / span).tolist(),
                       "estimate": {"residual_rms": [float(x) for x in np.atleast_1d(report.get("residual", []))]}}

    @staticmethod
    def _steady(model: RhythmicDmp, t: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """RMS error per DoF of the model's limit cycle (run 6 periods without ramps, the last compared) from
        the demo's positions at the same phase."""
        n = len(model.joint_names)
        dt = model.period / 200.0
        tt = np.arange(int(6 * 200) + 1) * dt
        omega_c = 2.0 * np.pi / model.period
        u = omega_c ** 2 * model.force(omega_c * tt)
        e, _, _ = spring_response(np.zeros(n), np.zeros(n), u, omega_c * math.sqrt(ALPHA * BETA), dt, tt)
        last = tt >= 5 * model.period - 1e-9
        phase = np.mod(tt[last], model.period)
        cycle = e[last] + model.anchor
        order = np.argsort(phase)
        at = np.stack([np.interp(np.mod(t, model.period), phase[order], cycle[order, j]) for j in range(n)], 1)
        return np.sqrt(np.mean((at - Y) ** 2, axis=0))

    def load(self, data):
        return from_data(RhythmicDmp, data, self.name)


@hookimpl
def register_learners(register):
    register(RhythmicDmpLearner, name="rhythmic_dmp")
