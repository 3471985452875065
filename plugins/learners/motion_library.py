"""The ``motion_library`` learner: eigenforces of many demonstrations (seed 000, chapter 3).

Construction (eq. 3.7, 3.10). Every demo is resampled to ``samples`` = T points
over normalised time u = t/τ ∈ [0, 1] (a quintic spline through the samples, so
velocities and accelerations are the spline's own derivatives, not noisy
differences), and its forcing term is computed with one shared gain K:

    f(u) = ÿ(u) + D ẏ(u) − K (g − y(u)),  D = 2√K,  g = y(1)        (eq. 3.7, τ = 1)

The n DoFs of a demo are stacked DoF-major into one vector of length T·n and
normalised to unit norm. What is kept is not the demos but their statistics:
the count N, the mean μ, the scatter ``C = Σ (f − μ)(f − μ)ᵀ`` (the covariance
of eq. 3.10 up to the factor N), and per label the count, mean force, mean
norm, mean goal offset and duration, plus the pooled within-label scatter used
to recognise. The eigenvectors of C, by decreasing eigenvalue, are the
eigenforces; any force is ``f = μ + V w`` (eq. 3.11, centred).

Recursive update (eq. 3.14, 3.15): ``C ← C + N/(N+1) (f − μ)(f − μ)ᵀ`` and
``μ ← (N μ + f)/(N + 1)`` for each new demo — O(T²) memory, no old demos. A
batch of demos is merged with the pairwise form of the same update (Chan et
al.), which equals applying eq. 3.14 once per demo.

Architectures (§3.4.2, ``params.architecture``): ``joint`` (default) — one
library over all DoFs, capturing their correlations; ``independent`` — one
library per DoF, as the seed builds it: from each DoF's own normalised forces (the
library keeps per-DoF statistics for it; recognition sums the DoFs' squared
distances); ``independent_blocks`` — one library per DoF from the diagonal blocks of
the joint scatter (jointly normalised forces); or ``groups`` — libraries over named
groups of DoFs. A library over any group is the eigendecomposition of the group's
diagonal block of C, so these views are recovered without a rebuild.

Recognition (eq. 3.12) uses the first d eigenforces of each library: the
weights are ``w = Vᵀ(f − μ)``; each label is a Gaussian in the library space,
mean ``μ + P(μ_label − μ)`` (P projects on the eigenforces) and the pooled
within-label covariance there, plus an isotropic residual for the rest. The
distance reported is the Mahalanobis distance under that Gaussian; the label is
the nearest. From the first part of a movement (``fraction`` < 1, seed 000
§3.4.1) only the library rows of the observed samples are used; the goal is
then unknown, so the observed force is taken relative to its first row,
``f(u) − f(0) = ÿ(u) + Dẏ(u) + K(y(u) − y0) − ÿ0 − Dẏ0`` (goal-free, exact),
the library rows are transformed the same way, and the force's unknown norm is
set from the energy the library expects in those rows.

The default recogniser (``method: "kernel"``) does not use the eigenforces: it is LDA on D random Fourier
features of the start-shifted positions on the grid (``KernelFeatures``), a kernel discriminant whose
per-label feature means and pooled within-label scatter are kept and updated like the rest. The features come
in levels that each see only a prefix of the grid, so a partial movement is scored on the exact marginal of
the levels it covers. LDA on the positions themselves (``positions``) decides where no level is covered, and
gives the goal of a partial movement (the end conditioned on the observed rows).

Completion: the conditional mean of the whole normalised force given the
observed rows, under the recognised label's Gaussian. Its first row gives the
goal through eq. 3.8, ``g = y0 + (ÿ0 + Dẏ0 − f0)/K``, and a new goal rescales
the force per DoF by ``(g − y0)/(g_est − y0)`` (eq. 3.13).

Generation from weights: ``f̂ = μ + V w`` per library; the goal offset the
force implies (eq. 3.9, start at rest) is ``−f̂0/K``, and a requested goal
rescales the force by eq. 3.13. A DoF whose implied offset is near zero (a
closed shape such as an "o") cannot be rescaled by its own offset; it takes the
scale of the whole offset vector instead, and where that too is near zero the
library's mean demo norm is used.
"""

from __future__ import annotations

import math
import time
from functools import lru_cache

import numpy as np
from scipy.interpolate import make_interp_spline
from scipy.linalg import cho_factor, cho_solve, eigh

from daemon import hookimpl
from daemon.codec import as_array
from daemon.errors import BadRequest
from daemon.learning import (MAX_PLAN_POINTS, Demo, Learner, Model, PlanRequest, PlanResult, check_params, from_data,
                             horizon, settle)

from .dmp import spring_response

ARCHITECTURES = ("joint", "independent", "independent_blocks", "groups")

PARAMS = {
    "samples": (int, 100, lambda v: 8 <= v <= 1000, "T: every demo is resampled to this many points"),
    "K": (float, 400.0, lambda v: v > 0, "shared spring gain in normalised time (D = 2√K)"),
    "d": (int, 30, lambda v: v >= 1, "eigenforces per library used to recognise and generate"),
    "architecture": (str, "joint", lambda v: v in ARCHITECTURES, f"one of {ARCHITECTURES}"),
    "groups": (dict, None, lambda v: len(v) > 0, "architecture 'groups': {name: [DoF names]}"),
    "kernel_features": (int, 1000, lambda v: 0 <= v <= 2000,
                        "random Fourier features of the default recogniser, 0 to 2000 (0: none, LDA on positions; "
                        "the D × D statistics are 8·D² bytes)"),
    "kernel_scale": (float, None, lambda v: math.isfinite(v) and v > 0,
                     "length scale of the recogniser's kernel on whole movements, in position units (default: "
                     "0.6 × the RMS distance between the first fit's demos, then kept by every update)"),
}

MIN_SAMPLES = 4
SCALE_SHARE = 0.2  # a DoF is rescaled by its own goal offset (eq. 3.13) only when that offset is this share of its extent


# ---------------------------------------------------------------- forcing terms

#: demos with at least this many samples are smoothed; fewer are interpolated
SMOOTH_MIN_SAMPLES = 12
#: the smoothing fit's interior knots: one per this many samples, the best of these by generalised
#: cross-validation (dense for clean demos, sparse for noisy ones), at most KNOTS_PER_ROW × the grid's rows
SAMPLES_PER_KNOT = (3, 6, 12)
KNOTS_PER_ROW = 0.5


def _lsq(u: np.ndarray, y: np.ndarray, n_int: int, k: int = 5):
    """A least-squares spline of degree k with n_int interior knots at sample quantiles, or None."""
    from scipy.interpolate import make_lsq_spline
    knots = _knots(u, n_int, k)
    try:
        return make_lsq_spline(u, y, knots, k=k)
    except (ValueError, np.linalg.LinAlgError):      # knots the samples cannot support
        return None


class Columns:
    """One curve per column, each a column of one of a few splines (what :func:`curve` chose per DoF)."""

    def __init__(self, picks: list):
        self.picks = picks                           # [(spline, column)] per output column

    def __call__(self, x):
        return np.stack([sp(x)[..., c] for sp, c in self.picks], axis=-1)

    def derivative(self, n: int = 1) -> "Columns":
        return Columns([(sp.derivative(n), c) for sp, c in self.picks])


def _knots(u: np.ndarray, n_int: int, k: int = 5) -> np.ndarray:
    inner = np.quantile(u, np.linspace(0.0, 1.0, n_int + 2)[1:-1])
    return np.r_[[u[0]] * (k + 1), inner, [u[-1]] * (k + 1)]


@lru_cache(maxsize=64)
def _uniform_operators(m: int, n_int: int, rows: int, u_end: float):
    """For m uniformly spaced samples on [0, u_end]: the least-squares fit (coefficients = W @ y), the design
    matrix B at the samples, and the evaluations of the curve and its first two derivatives at ``rows``
    grid points — the fit and the resampling become four matrix products (most demos are sampled
    uniformly)."""
    from scipy.interpolate import BSpline
    u = np.linspace(0.0, u_end, m)
    knots = _knots(u, n_int)
    nc = len(knots) - 6
    B = BSpline.design_matrix(u, knots, 5).toarray()
    W = np.linalg.pinv(B)
    I = BSpline(knots, np.eye(nc), 5)
    uu = np.linspace(0.0, u_end, rows)
    return W, B, I(uu), I.derivative(1)(uu), I.derivative(2)(uu)


def _candidates(m: int, rows: int) -> list[int]:
    out = []
    for per in SAMPLES_PER_KNOT:
        n_int = min(m // per, int(KNOTS_PER_ROW * rows))
        if n_int >= 2 and n_int not in out:
            out.append(n_int)
    return out


def _pick(fits: list, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Per DoF, the fit (n_int, rss per DoF) of least generalised cross-validation score, and its RMS
    residual."""
    gcv = np.stack([rss / m / max(1.0 - (n_int + 6) / m, 1e-3) ** 2 for n_int, rss in fits])
    best = np.argmin(gcv, axis=0)
    rss = np.stack([r for _, r in fits])[best, np.arange(gcv.shape[1])]
    return best, np.sqrt(rss / m)


def curve(u: np.ndarray, y: np.ndarray, rows: int):
    """A smooth curve through samples ``y`` (m, n) at increasing ``u``, and its RMS distance from them per DoF.

    A least-squares quintic spline with knots at sample quantiles, their number chosen per DoF by generalised
    cross-validation out of SAMPLES_PER_KNOT (dense for a clean DoF, sparse for a noisy one; at most
    KNOTS_PER_ROW × ``rows``, the resolution it is sampled at); a quintic (cubic, linear) interpolant when
    there are few samples."""
    m = len(u)
    splines, fits = [], []
    if m >= SMOOTH_MIN_SAMPLES:
        for n_int in _candidates(m, rows):
            sp = _lsq(u, y, n_int)
            if sp is not None:
                splines.append(sp)
                fits.append((n_int, np.sum((sp(u) - y) ** 2, axis=0)))
    if not fits:
        k = 5 if m >= 6 else (3 if m >= 4 else 1)
        return make_interp_spline(u, y, k=k), np.zeros(y.shape[1])
    best, residual = _pick(fits, m)
    return Columns([(splines[b], j) for j, b in enumerate(best)]), residual


def _uniform_resample(u: np.ndarray, y: np.ndarray, u_end: float, rows: int):
    """:func:`curve` + sampling for uniformly spaced samples, by cached operators; None if not uniform."""
    m = len(u)
    if m < SMOOTH_MIN_SAMPLES or m > 20_000:
        return None
    du = np.diff(u)
    if np.ptp(du) > 1e-9 * max(u_end, 1e-12):
        return None
    cands = _candidates(m, rows)
    if not cands:
        return None
    outs, fits = [], []
    for n_int in cands:
        W, B, E0, E1, E2 = _uniform_operators(m, n_int, rows, float(u_end))
        c = W @ y
        outs.append((c, E0, E1, E2))
        fits.append((n_int, np.sum((B @ c - y) ** 2, axis=0)))
    best, residual = _pick(fits, m)
    Y, Yd, Ydd = (np.empty((rows, y.shape[1])) for _ in range(3))
    for b in np.unique(best):
        cols = best == b
        c, E0, E1, E2 = outs[b]
        Y[:, cols], Yd[:, cols], Ydd[:, cols] = E0 @ c[:, cols], E1 @ c[:, cols], E2 @ c[:, cols]
    return Y, Yd, Ydd, residual


def resample(t: np.ndarray, y: np.ndarray, u_end: float, rows: int, report: dict | None = None):
    """y, ẏ, ÿ on ``rows`` points of normalised time [0, u_end] (the samples span [0, u_end]).

    The samples' own times are used (gaps are spanned, never turned into jumps) and sensor noise is averaged
    before it is differentiated twice (1 mrad at 100 Hz through an interpolating quintic made every library
    plan 3-5x too fast), while a clean demo keeps its detail: :func:`curve`. Derivatives are with respect to
    normalised time u. ``report`` gets the RMS distance of the estimate from the samples (``residual``, per
    DoF).
    """
    u = (t - t[0]) / (t[-1] - t[0]) * u_end
    fast = _uniform_resample(u, y, u_end, rows)
    if fast is not None:
        if report is not None:
            report["residual"] = fast[3]
        return fast[:3]
    uu = np.linspace(0.0, u_end, rows)
    sp, residual = curve(u, y, rows)
    if report is not None:
        report["residual"] = residual
    if isinstance(sp, Columns) or getattr(sp, "k", 1) > 1:
        return sp(uu), sp.derivative(1)(uu), sp.derivative(2)(uu)
    return sp(uu), sp.derivative(1)(uu), np.zeros((rows, y.shape[1]))


def grid_positions(t: np.ndarray, y: np.ndarray, u_end: float, rows: int, T: int) -> np.ndarray:
    """The samples' positions on the library's grid rows u = r/(T−1), r < rows, from an interpolant through
    them: positions keep their measurement noise, as an observed movement has it (the library's position
    statistics and the movements it recognises see the same kind of data)."""
    m = len(t)
    u = (t - t[0]) / (t[-1] - t[0]) * u_end
    sp = make_interp_spline(u, y, k=5 if m >= 6 else (3 if m >= 4 else 1))
    return sp(np.arange(rows) / (T - 1))


def forcing_term(t: np.ndarray, y: np.ndarray, T: int, K: float,
                 report: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Forcing term of a whole demo (eq. 3.7 in normalised time), shape (T, n); and y on the grid."""
    Y, Yd, Ydd = resample(t, y, 1.0, T, report)
    return Ydd + 2.0 * math.sqrt(K) * Yd - K * (Y[-1] - Y), Y


def flat(f: np.ndarray) -> np.ndarray:
    """(T, n) -> DoF-major vector (T·n,)."""
    return f.T.reshape(-1)


def unflat(v: np.ndarray, n: int) -> np.ndarray:
    return v.reshape(n, -1).T


# ---------------------------------------------------------------- the statistics

def merge(n_a, mean_a, scatter_a, n_b, mean_b, scatter_b):
    """Pairwise update of count, mean and scatter (eq. 3.14/3.15 generalised to a batch)."""
    n = n_a + n_b
    if n_a == 0:
        return n_b, mean_b.copy(), scatter_b.copy()
    delta = mean_b - mean_a
    mean = mean_a + delta * (n_b / n)
    scatter = scatter_a + scatter_b + np.outer(delta, delta) * (n_a * n_b / n)
    return n, mean, scatter


def update_one(N, mean, scatter, f):
    """Eq. 3.14 and 3.15 literally: one new normalised force f."""
    d = f - mean
    scatter = scatter + (N / (N + 1.0)) * np.outer(d, d)
    mean = (N * mean + f) / (N + 1.0)
    return N + 1, mean, scatter


def batch_stats(F: np.ndarray):
    mean = F.mean(axis=0)
    R = F - mean
    return len(F), mean, R.T @ R


def merge_label(within: np.ndarray, mean: np.ndarray, na: float, X: np.ndarray) -> None:
    """Merge a batch X of one label (na demos so far, mean ``mean``) into the pooled within-label scatter and
    that label's mean, in place."""
    nb, mb = len(X), X.mean(axis=0)
    delta = mb - mean
    if nb > 1:                      # one demo has no scatter of its own (an update adds one at a time)
        R = X - mb
        within += R.T @ R
    if na:
        within += np.outer(delta * (na * nb / (na + nb)), delta)
    mean += delta * (nb / (na + nb))


def shrunk(S: np.ndarray, alpha: float) -> np.ndarray:
    """(1 − α) S + α s̄ I, s̄ the mean variance (floored, so a zero scatter of one demo per label still factors)."""
    s_bar = max(float(np.trace(S)) / max(len(S), 1), 1e-18)
    return (1 - alpha) * S + alpha * s_bar * np.eye(len(S))


def mahalanobis_scores(labels: list, Z: np.ndarray, cf) -> list[dict]:
    """Labels by the Mahalanobis distance of Z's rows (one per label) under the Cholesky factor cf, nearest first."""
    dist = np.sqrt(np.maximum(np.einsum("lm,ml->l", Z, cho_solve(cf, Z.T)), 0.0))
    return [{"label": labels[i], "distance": float(dist[i])} for i in np.argsort(dist)]


# ---------------------------------------------------------------- the default recogniser's features

KERNEL_WIDTH = 0.6    # default length scale: this share of the RMS distance between the first fit's demos
KERNEL_LEVELS = 10    # feature levels: level k depends only on the grid rows before ends[k]
KERNEL_SHRINK = 0.03  # their pooled covariance shrunk towards its mean variance


def _uniforms(seed: int, m: int) -> np.ndarray:
    """m uniforms in (0, 1) from PCG64's raw stream (stable across numpy versions, unlike its distributions)."""
    raw = np.random.PCG64(seed).random_raw(m)
    return ((raw >> np.uint64(11)).astype(float) + 0.5) * 2.0 ** -53


def _normals(seed: int, m: int) -> np.ndarray:
    u = _uniforms(seed, 2 * m)
    return np.sqrt(-2.0 * np.log(u[:m])) * np.cos(2.0 * np.pi * u[m:])


class KernelFeatures:
    """Random Fourier features (Rahimi & Recht, 2007) of the start-shifted positions on the grid, in levels.

    ``φ(x) = √(2/m) cos(Wᵀx/ℓ + b)`` with W standard normal and b uniform on [0, 2π) approximates the Gaussian
    kernel of length scale ℓ, so LDA on φ is a kernel discriminant: per-label means and one pooled scatter,
    statistics only. The features come in levels: level k sees only the grid rows 1 … ends[k] − 1 (its length
    scale ℓ·√((ends[k] − 1)/(T − 1)) follows the share of the movement it sees), so a movement observed up to
    some row has every feature of the levels it covers, and their statistics are the leading block of the
    whole ones: recognition from a partial movement is the exact marginal. W and b are regenerated from fixed
    seeds, so a library stores only the length scale.
    """

    def __init__(self, T: int, n: int, D: int, scale: float):
        self.ends, self.per = self.layout(T, D)
        self.D = self.per * len(self.ends)
        self.T, self.n, self.scale = T, n, scale
        self._maps = []
        for k, e in enumerate(self.ends):
            m = n * (e - 1)
            W = _normals(1_000_003 + 2 * k, m * self.per).reshape(m, self.per)
            self._maps.append((e, W / (scale * math.sqrt((e - 1) / (T - 1))),
                               2.0 * math.pi * _uniforms(1_000_004 + 2 * k, self.per)))

    @staticmethod
    def layout(T: int, D: int) -> tuple[np.ndarray, int]:
        """The levels' ends (each level sees grid rows 1 … end − 1) and the features per level, for about D."""
        levels = max(1, min(KERNEL_LEVELS, T - 2, D))
        ends = np.unique(np.round(np.linspace((T - 1) / levels, T - 1, levels)).astype(int) + 1)
        return ends, D // len(ends)

    def count(self, rows: int) -> int:
        """How many features the first ``rows`` grid rows determine."""
        return self.per * int(np.sum(self.ends <= rows))

    def __call__(self, P: np.ndarray, rows: int | None = None) -> np.ndarray:
        """Features of start-shifted positions P (N, n·r) DoF-major over r ≥ ``rows`` grid rows (row 0
        included), those the first ``rows`` rows determine: (N, count(rows))."""
        rows = self.T if rows is None else rows
        X = P.reshape(len(P), self.n, -1)
        out = [math.sqrt(2.0 / self.per) * np.cos(X[:, :, 1:e].reshape(len(P), -1) @ W + b)
               for e, W, b in self._maps if e <= rows]
        return np.hstack(out) if out else np.zeros((len(P), 0))


def kernel_scale_of(P: np.ndarray) -> float:
    """The default length scale: KERNEL_WIDTH × the RMS distance between the demos (start-shifted positions P);
    for one demo (or identical ones) its own RMS size."""
    rms = math.sqrt(2.0 * float(P.var(axis=0).sum())) if len(P) > 1 else 0.0
    if rms <= 1e-12:
        rms = math.sqrt(float(np.mean(np.sum(P ** 2, axis=1))))
    return KERNEL_WIDTH * (rms if rms > 1e-12 else 1.0)


class MotionLibrary(Model):
    start_shifted = True    # movements are relative to their start: a plan without start starts where the robot is
    learner = "motion_library"
    version = 1

    def __init__(self, *, joint_names, robot=None, T, K, d, architecture, groups, N, mean, scatter, within,
                 labels, label_count, label_mean, label_norm, label_offset, label_duration, norm_mean,
                 duration_mean, params, refined=None, pos_mean=None, pos_within=None, dof=None, kern=None):
        self.joint_names = list(joint_names)
        self.robot = robot
        self.T, self.K, self.d = int(T), float(K), int(d)
        self.architecture = architecture
        self.groups = {k: list(v) for k, v in groups.items()}
        self.N = int(N)
        self.mean = np.asarray(mean, float)
        self.scatter = np.asarray(scatter, float)
        self.within = np.asarray(within, float)
        self.labels = list(labels)
        self.label_count = np.asarray(label_count, float).reshape(-1)
        n = len(self.joint_names)
        self.label_mean = np.asarray(label_mean, float).reshape(len(self.labels), self.T * n)
        self.label_norm = np.asarray(label_norm, float).reshape(-1)
        self.label_offset = np.asarray(label_offset, float).reshape(len(self.labels), n)
        self.label_duration = np.asarray(label_duration, float).reshape(-1)
        self.norm_mean = float(norm_mean)
        self.duration_mean = float(duration_mean)
        self.duration = self.duration_mean
        self.params = params
        # a refined movement (daemon/refine.py): eigenforce weights, their d, the size and duration;
        # planned when a request names no label, weights or observed samples
        self.refined = None if refined is None else {
            "weights": np.asarray(refined["weights"], float).reshape(-1), "d": int(refined["d"]),
            "norm": float(refined["norm"]), "duration": float(refined["duration"]), "label": refined.get("label"),
            # the part of the starting force outside the first d eigenforces: kept, so θ₀ is that force exactly
            "residual": None if refined.get("residual") is None else np.asarray(refined["residual"], float).reshape(-1)}
        # position statistics (start-shifted positions on the grid, per label + pooled within-label scatter):
        # the default recogniser and the goal estimate of a partial movement; None in libraries from before
        self.pos_mean = None if pos_mean is None else np.asarray(pos_mean, float).reshape(len(self.labels), self.T * n)
        self.pos_within = None if pos_within is None else np.asarray(pos_within, float).reshape(self.T * n, self.T * n)
        # per-DoF normalised statistics (the seed's independent architecture): mean (n, T), scatter and within
        # (n, T, T), label_mean (L, n, T), label_norm (L, n), norm_mean (n,); None in libraries from before
        self.dof = None if dof is None else {
            "mean": np.asarray(dof["mean"], float).reshape(n, self.T),
            "scatter": np.asarray(dof["scatter"], float).reshape(n, self.T, self.T),
            "within": np.asarray(dof["within"], float).reshape(n, self.T, self.T),
            "label_mean": np.asarray(dof["label_mean"], float).reshape(len(self.labels), n, self.T),
            "label_norm": np.asarray(dof["label_norm"], float).reshape(len(self.labels), n),
            "norm_mean": np.asarray(dof["norm_mean"], float).reshape(n)}
        # random-Fourier-feature statistics (the default recogniser, KernelFeatures): the length scale, per-label
        # means (L, D) and the pooled within-label scatter (D, D); None in libraries from before or built with
        # kernel_features 0
        self.kern = None
        if kern is not None:
            within, scale = np.asarray(kern["within"], float), float(kern["scale"])
            D = int(math.isqrt(within.size))
            ends, per = KernelFeatures.layout(self.T, max(D, 1))
            if D == 0 or within.size != D * D or per * len(ends) != D:
                raise BadRequest(f"model: kern.within has {within.size} values, not the D × D of a feature map")
            if not (math.isfinite(scale) and scale > 0):
                raise BadRequest(f"model: kern.scale {scale!r} is not a positive length")
            mean = np.asarray(kern["mean"], float)
            if mean.size != len(self.labels) * D:
                raise BadRequest(f"model: kern.mean has {mean.size} values, not {len(self.labels)} labels × {D}")
            self.kern = {"scale": scale, "within": within.reshape(D, D), "mean": mean.reshape(len(self.labels), D)}
        self._features: KernelFeatures | None = None
        self._eig: dict[tuple, tuple] = {}
        self._sig: dict[int, tuple] = {}
        self._pos: dict = {}
        self._dof_libs: dict = {}

    @property
    def space(self):
        return "joint"

    @property
    def n(self):
        return len(self.joint_names)

    # ---- plain data ----
    def to_data(self) -> dict:
        return {"version": self.version, "joint_names": self.joint_names, "robot": self.robot, "T": self.T,
                "K": self.K, "d": self.d, "architecture": self.architecture, "groups": self.groups, "N": self.N,
                "mean": self.mean, "scatter": self.scatter, "within": self.within, "labels": self.labels,
                "label_count": self.label_count, "label_mean": self.label_mean, "label_norm": self.label_norm,
                "label_offset": self.label_offset, "label_duration": self.label_duration,
                "norm_mean": self.norm_mean, "duration_mean": self.duration_mean, "params": self.params,
                **({"refined": self.refined} if self.refined is not None else {}),
                **({"pos_mean": self.pos_mean, "pos_within": self.pos_within} if self.pos_mean is not None else {}),
                **({"dof": self.dof} if self.dof is not None else {}),
                **({"kern": self.kern} if self.kern is not None else {})}

    @property
    def features(self) -> "KernelFeatures":
        """The recogniser's feature map (regenerated from the stored length scale, kept by every update)."""
        if self._features is None:
            self._features = KernelFeatures(self.T, self.n, len(self.kern["within"]), self.kern["scale"])
        return self._features

    def dof_library(self, j: int) -> "MotionLibrary":
        """DoF j's own library (the seed's independent architecture): a one-DoF library on its own
        normalised forces, from the per-DoF statistics."""
        if j in self._dof_libs:
            return self._dof_libs[j]
        D = self.dof
        lib = MotionLibrary(joint_names=[self.joint_names[j]], robot=self.robot, T=self.T, K=self.K, d=self.d,
                            architecture="joint", groups={}, N=self.N, mean=D["mean"][j], scatter=D["scatter"][j],
                            within=D["within"][j], labels=list(self.labels), label_count=self.label_count,
                            label_mean=D["label_mean"][:, j], label_norm=D["label_norm"][:, j],
                            label_offset=self.label_offset[:, j:j + 1], label_duration=self.label_duration,
                            norm_mean=float(D["norm_mean"][j]), duration_mean=self.duration_mean, params=self.params)
        self._dof_libs[j] = lib
        return lib

    # ---- refinement (daemon/refine.py): explore the first d eigenforce weights ----
    def parameters(self, options: dict) -> tuple[np.ndarray, np.ndarray]:
        """The first ``d`` eigenforce weights of the movement to refine (``demo``'s own force, ``label``'s
        mean force, the refined movement, or the library mean) and their scale, the square root of each
        eigenvalue."""
        d = self.checked_d(options.get("d"))
        if options.get("demo") is not None:             # a demo's own movement, in the library's terms
            if options.get("label") is not None:
                raise BadRequest("demo: give a label or a demo to start from, not both")
            F, norms, _, durations, _, _ = MotionLibraryLearner().forces([options["demo"]], self.joint_names, self.T, self.K)
            f, norm, duration, label = F[0], float(norms[0]), float(durations[0]), options["demo"].label
        else:
            f, norm, duration, label = self._movement(options.get("label"))
        scale = np.concatenate([np.sqrt(np.maximum(self.library(dofs)[0][:min(d, self.library(dofs)[1].shape[1])],
                                                   1e-12)) for _, dofs in self.group_dofs()])
        theta0 = self.weights_of(f, d)
        self._refining = {"d": d, "norm": norm, "duration": duration, "label": label,
                          "residual": f - self.force_of(theta0, d)}
        return theta0, scale

    def _movement(self, label):
        if label is not None:
            if label not in self.labels:
                raise BadRequest(f"label: {label!r} is not in the library; labels: {self.labels}")
            i = self.labels.index(label)
            return self.label_mean[i], float(self.label_norm[i]), float(self.label_duration[i]), label
        if self.refined is not None:
            r = self.refined
            return self.refined_force(), r["norm"], r["duration"], r["label"]
        return self.mean, self.norm_mean, self.duration_mean, None

    def refined_force(self) -> np.ndarray:
        r = self.refined
        f = self.force_of(r["weights"], r["d"])
        return f if r.get("residual") is None else f + r["residual"]

    def with_parameters(self, theta: np.ndarray) -> "MotionLibrary":
        """The same library (statistics untouched: it still recognises and updates) planning ``theta``."""
        data = self.to_data()
        data.pop("version")
        data["refined"] = {**getattr(self, "_refining", {"d": self.d, "norm": self.norm_mean, "residual": None,
                                                          "duration": self.duration_mean, "label": None}),
                           "weights": np.asarray(theta, float)}
        out = MotionLibrary(**data)
        out._eig = self._eig              # the same scatter: share its eigendecompositions
        return out

    def checked_d(self, d) -> int:
        """The number of eigenforces to use: the model's, or ``d`` (1 ≤ d ≤ the library's dimension)."""
        if d is None:
            return self.d
        if not isinstance(d, int) or isinstance(d, bool) or not 1 <= d <= self.n * self.T:
            raise BadRequest(f"d: expected an integer from 1 to {self.n * self.T} (DoFs × samples), got {d!r}")
        return d

    def view(self, architecture: str | None = None, groups: dict | None = None) -> "MotionLibrary":
        """The same statistics under another architecture (§3.4.2): sub-libraries without a rebuild."""
        if architecture is None or (architecture == self.architecture and not groups):
            return self
        if architecture not in ARCHITECTURES:
            raise BadRequest(f"architecture: {architecture!r} is not one of {ARCHITECTURES}")
        if architecture == "groups":
            if not groups:
                raise BadRequest("groups: required with architecture 'groups', e.g. {\"pen\": [\"x\"]}")
            if len(groups) > self.n:
                raise BadRequest(f"groups: {len(groups)} groups for {self.n} DoFs")
            for g, names in groups.items():
                if not isinstance(names, list) or not names or any(x not in self.joint_names for x in names):
                    raise BadRequest(f"groups.{g}: expected a list of DoF names out of {self.joint_names}")
                if len(set(names)) != len(names):
                    raise BadRequest(f"groups.{g}: a DoF is named twice")
        data = self.to_data()
        data.pop("version")
        data.update(architecture=architecture, groups=groups or {})
        other = MotionLibrary(**data)
        other._eig = self._eig          # eigendecompositions are per DoF set: shared, not recomputed
        other._features, other._pos = self._features, self._pos
        return other

    # ---- libraries ----
    def rows(self, dofs: list[int], rows: np.ndarray | None = None) -> np.ndarray:
        """Indices into the DoF-major vector of ``dofs`` (and only ``rows`` of each)."""
        r = np.arange(self.T) if rows is None else rows
        return np.concatenate([j * self.T + r for j in dofs])

    def library(self, dofs: tuple[int, ...]):
        """Eigenvalues (descending, per demo: C/N) and eigenforces (columns) over ``dofs``.

        The block of the joint scatter for those DoFs: a sub-library without a rebuild.
        """
        key = tuple(dofs)
        if key not in self._eig:
            idx = self.rows(list(dofs))
            lam, V = eigh(self.scatter[np.ix_(idx, idx)])
            self._eig[key] = (np.maximum(lam[::-1], 0.0) / max(self.N, 1), V[:, ::-1].copy())
        return self._eig[key]

    def group_dofs(self) -> list[tuple[str, tuple[int, ...]]]:
        if self.architecture == "joint":
            return [("all", tuple(range(self.n)))]
        if self.architecture in ("independent", "independent_blocks"):
            return [(name, (j,)) for j, name in enumerate(self.joint_names)]
        return [(g, tuple(self.joint_names.index(x) for x in names)) for g, names in self.groups.items()]

    def basis(self, d: int | None = None) -> np.ndarray:
        """Block-diagonal matrix (T·n, Σ d_g) of the first d eigenforces of each library."""
        d = self.checked_d(d)
        blocks = []
        for _, dofs in self.group_dofs():
            _, V = self.library(dofs)
            k = min(d, V.shape[1])
            B = np.zeros((self.T * self.n, k))
            B[self.rows(list(dofs))] = V[:, :k]
            blocks.append(B)
        return np.hstack(blocks)

    def weights_of(self, fhat: np.ndarray, d: int | None = None) -> np.ndarray:
        """Eq. 3.12 with orthonormal eigenforces: w = Vᵀ (f − μ)."""
        return self.basis(d).T @ (fhat - self.mean)

    def force_of(self, w: np.ndarray, d: int | None = None) -> np.ndarray:
        """Eq. 3.11: f = μ + V w (normalised force, DoF-major)."""
        B = self.basis(d)
        w = as_array(w, "weights", ndim=1, cols=B.shape[1])
        return self.mean + B @ w

    def label_model(self, d: int):
        """Label means projected on the libraries and the shared covariance there (+ isotropic rest)."""
        if d not in self._sig:
            B = self.basis(d)
            P = B @ B.T
            dof_n = max(self.N - len(self.labels), 1)
            Sw = self.within / dof_n
            inner = B.T @ Sw @ B
            rest = max(float(np.trace(Sw) - np.trace(inner)), 0.0) / max(B.shape[0] - B.shape[1], 1)
            # floor: a library with one demo per label has no within-label spread at all (forces have unit norm)
            rest = max(rest, 1e-12 * max(float(np.trace(Sw)), 1.0 / B.shape[0]))
            Sig = B @ inner @ B.T + rest * (np.eye(B.shape[0]) - P)
            means = self.mean + (self.label_mean - self.mean) @ P
            self._sig[d] = (Sig, means)
        return self._sig[d]

    # ---- recognition from positions (the default) ----
    SHRINK = 0.1     # pooled covariance shrunk towards its mean variance: (1 − α) S + α s̄ I

    def _within_dof(self) -> float:
        """Degrees of freedom of the pooled within-label scatters: demos − labels (at least 1)."""
        return max(float(self.label_count.sum()) - len(self.labels), 1.0)

    def _pos_stats(self, rows: int):
        """Observed rows 1..rows−1 of each DoF (row 0 is 0 after the shift), the label means there and the
        Cholesky factor of the shrunk pooled within-label covariance there."""
        if rows not in self._pos:
            idx = self.rows(list(range(self.n)), np.arange(1, rows))
            S = shrunk(self.pos_within[np.ix_(idx, idx)] / self._within_dof(), self.SHRINK)
            self._pos[rows] = (idx, self.pos_mean[:, idx], cho_factor(S, lower=True))
        return self._pos[rows]

    def observed_positions(self, demo: Demo, fraction: float) -> tuple[np.ndarray, int, np.ndarray]:
        """The observed demo on the library's own grid rows u = r/(T−1) ≤ fraction (start-shifted, row 0
        dropped), how many rows that is, and the start."""
        if demo.positions.shape[1] != self.n:
            raise BadRequest(f"demo: {demo.positions.shape[1]} columns, the library has {self.n} DoFs "
                             f"{self.joint_names}")
        rows = int(math.floor(fraction * (self.T - 1) + 1e-9)) + 1
        if rows < 3:
            raise BadRequest(f"fraction: {fraction} covers fewer than 3 of the library's {self.T} samples")
        Y = grid_positions(demo.t, demo.positions, fraction, rows, self.T)
        return flat(Y[1:] - Y[0]), rows, Y[0]

    def recognize_per_dof(self, demo: Demo, fraction: float, d: int) -> list[dict]:
        """The seed's independent architecture: each DoF's own library scores its column; the distances add
        in quadrature (the DoFs taken as independent)."""
        total = np.zeros(len(self.labels))
        for j in range(self.n):
            col = Demo(t=demo.t, positions=demo.positions[:, j:j + 1], joint_names=[self.joint_names[j]])
            rec = self.dof_library(j).recognize(col, fraction, d, "eigenforces")
            for sc in rec["scores"]:
                total[self.labels.index(sc["label"])] += sc["distance"] ** 2
        return [{"label": self.labels[i], "distance": float(math.sqrt(total[i]))} for i in np.argsort(total)]

    def _kern_stats(self, k: int):
        """The label means of the first k features and the Cholesky factor of their shrunk pooled covariance."""
        key = ("kernel", k)
        if key not in self._pos:
            S = shrunk(self.kern["within"][:k, :k] / self._within_dof(), KERNEL_SHRINK)
            self._pos[key] = (self.kern["mean"][:, :k], cho_factor(S, lower=True))
        return self._pos[key]

    def recognize_kernel(self, seen) -> list[dict] | None:
        """Scores from the random Fourier features of the observed positions ``seen`` (observed_positions'
        result): a kernel discriminant, a Gaussian per label with a pooled shrunk covariance; None when the
        observed rows cover no feature level."""
        obs, rows, _ = seen
        k = self.features.count(rows)
        if k == 0:
            return None
        X = np.hstack([np.zeros((self.n, 1)), obs.reshape(self.n, rows - 1)]).reshape(1, -1)
        means, cf = self._kern_stats(k)
        return mahalanobis_scores(self.labels, self.features(X, rows)[0][None, :] - means, cf)

    def recognize_positions(self, seen) -> list[dict]:
        """Scores from the observed positions ``seen``: a Gaussian per label with a pooled, shrunk covariance
        (LDA) on the observed part of normalised time. Statistics only: memory O((T·n)²), independent of the
        demos."""
        obs, rows, _ = seen
        idx, means, cf = self._pos_stats(rows)
        return mahalanobis_scores(self.labels, obs[None, :] - means, cf)

    def goal_estimate(self, seen, label: str) -> tuple[np.ndarray, np.ndarray]:
        """The goal of a partial movement (``seen``: observed_positions' result) and its standard deviation: the
        last grid row conditioned on the observed rows under ``label``'s Gaussian of start-shifted positions
        (the mean with a ridge of 1e-9 · s̄, the spread under the shrunk covariance)."""
        obs, rows, y0 = seen
        i = self.labels.index(label)
        o = self.rows(list(range(self.n)), np.arange(1, rows))
        g = self.rows(list(range(self.n)), np.array([self.T - 1]))
        S = self.pos_within / self._within_dof()
        Soo = S[np.ix_(o, o)]
        ridge = 1e-9 * max(float(np.trace(Soo)) / max(len(o), 1), 1e-18)
        cf = cho_factor(Soo + ridge * np.eye(len(o)), lower=True)
        Sgo = S[np.ix_(g, o)]
        mean = self.pos_mean[i, g] + Sgo @ cho_solve(cf, obs - self.pos_mean[i, o])
        # the spread: under the shrunk covariance (as recognition uses), which also carries the variance the
        # few demos leave out (the unshrunk one has rank N − labels and would claim certainty)
        Sh = shrunk(S, self.SHRINK)
        Sho = Sh[np.ix_(g, o)]
        cov = Sh[np.ix_(g, g)] - Sho @ cho_solve(cho_factor(Sh[np.ix_(o, o)], lower=True), Sho.T)
        return y0 + mean, np.sqrt(np.maximum(np.diag(cov), 0.0))

    # ---- recognition ----
    def observe(self, demo: Demo, fraction: float):
        """The observed force rows: (b, selection operator rows, y0, ẏ0, ÿ0, duration of the whole)."""
        if demo.positions.shape[1] != self.n:
            raise BadRequest(f"demo: {demo.positions.shape[1]} columns, the library has {self.n} DoFs "
                             f"{self.joint_names}")
        if demo.joint_names and demo.joint_names != self.joint_names:
            raise BadRequest(f"demo.joint_names: {demo.joint_names} differ from the library's {self.joint_names}")
        if len(demo.t) < MIN_SAMPLES:
            raise BadRequest(f"demo: needs at least {MIN_SAMPLES} samples, got {len(demo.t)}")
        rows = int(round(fraction * (self.T - 1))) + 1
        if rows < 3:
            raise BadRequest(f"fraction: {fraction} covers fewer than 3 of the library's {self.T} samples")
        Y, Yd, Ydd = resample(demo.t, demo.positions, fraction, rows)
        Dg = 2.0 * math.sqrt(self.K)
        idx = self.rows(list(range(self.n)), np.arange(rows))
        b = Ydd + Dg * Yd + self.K * Y
        tau = demo.duration / fraction
        if fraction >= 1.0:
            f = b - self.K * Y[-1]
            return flat(f), None, Y[0], Yd[0] / tau, Ydd[0] / tau ** 2, tau, np.linalg.norm(f)
        # goal unknown: relative to the first row (exact, goal-free). The operator M taking a whole force to
        # these rows is "row s minus row f" (f: the first row of the same DoF); kept as the two index lists.
        rel = flat(b - b[0])
        keep = np.tile(np.arange(rows) != 0, self.n)
        first = np.repeat(np.arange(self.n) * self.T, rows)
        return rel[keep], (idx[keep], first[keep]), Y[0], Yd[0] / tau, Ydd[0] / tau ** 2, tau, None

    def recognize(self, demo: Demo, fraction: float = 1.0, d: int | None = None, method: str | None = None) -> dict:
        """Label scores, the weights and the completed normalised force of a (partial) demo.

        ``method``: ``kernel`` (the default when the library has its statistics: a kernel discriminant on
        random Fourier features of the start-shifted positions), ``positions`` (LDA on those positions; the
        default of libraries without kernel statistics, and what ``kernel`` falls back to when too little of
        the movement is observed) or ``eigenforces`` (the seed's: the Mahalanobis distance of the force's
        weights on the first d eigenforces). A partial demo also gets its goal estimate and std."""
        if method not in (None, "kernel", "positions", "eigenforces"):
            raise BadRequest(f"method: {method!r} is not one of kernel, positions, eigenforces")
        if method in ("kernel", "positions") and self.pos_mean is None:
            raise BadRequest("method: this library has no position statistics (learn it again to get them)")
        if method == "kernel" and self.kern is None:
            raise BadRequest("method: this library has no kernel statistics (it was learnt before they existed or "
                             "with kernel_features 0; learn it again, or use positions)")
        use_positions = method != "eigenforces" and self.pos_mean is not None and bool(self.labels)
        use_kernel = use_positions and method != "positions" and self.kern is not None
        d = self.checked_d(d)
        b, M, y0, v0, a0, tau, norm = self.observe(demo, fraction)
        Sig, means = self.label_model(d)
        if M is None:
            c = 1.0 / max(norm, 1e-300)
            obs, S, Mmeans = c * b, Sig, means
        else:
            sel, first = M
            ix = np.ix_
            # the expected energy of the library in these rows sets the unknown norm
            second = self.scatter / max(self.N, 1) + np.outer(self.mean, self.mean)
            share = math.sqrt(max(float(np.sum(second[sel, sel] - 2 * second[sel, first] + second[first, first])),
                                  1e-300))
            c = share / max(float(np.linalg.norm(b)), 1e-300)
            obs = c * b
            S = Sig[ix(sel, sel)] - Sig[ix(sel, first)] - Sig[ix(first, sel)] + Sig[ix(first, first)]
            Mmeans = means[:, sel] - means[:, first]
        cf = cho_factor(S + 1e-12 * np.trace(S) / len(S) * np.eye(len(S)), lower=True)
        scores = []
        seen = self.observed_positions(demo, fraction) if use_positions else None
        if self.labels:
            scores = self.recognize_kernel(seen) if use_kernel else None
            use_kernel = scores is not None
            if scores is None and use_positions:
                scores = self.recognize_positions(seen)
            elif scores is None and self.architecture == "independent" and self.dof is not None:
                scores = self.recognize_per_dof(demo, fraction, d)
            elif scores is None:
                scores = mahalanobis_scores(self.labels, obs[None, :] - Mmeans, cf)
            prior = means[self.labels.index(scores[0]["label"])]
        else:
            prior = self.mean
        if M is None:
            fhat = obs
        else:
            # the most plausible whole force: the conditional mean given the observed rows
            fhat = prior + (Sig[:, sel] - Sig[:, first]) @ cho_solve(cf, obs - (prior[sel] - prior[first]))
        out = {"label": scores[0]["label"] if scores else None, "scores": scores,
               "weights": self.weights_of(fhat, d), "force": fhat, "scale": c,
               "y0": y0, "v0": v0, "a0": a0, "tau": tau,
               "method": "kernel" if use_kernel else "positions" if use_positions else "eigenforces"}
        if use_positions and fraction < 1.0:
            out["goal"], out["goal_std"] = self.goal_estimate(seen, out["label"])
        return out

    # ---- generation ----
    def rescale(self, fhat: np.ndarray, y0: np.ndarray, implied: np.ndarray, goal: np.ndarray | None,
                fallback_norm: float) -> tuple[np.ndarray, np.ndarray]:
        """Un-normalise a force (T, n): eq. 3.13 per DoF towards ``goal``. Returns (force, goal).

        ``implied`` is the goal offset the force ``fhat`` produces. A DoF whose implied offset is
        small against the extent of its own motion (a closed shape) is not rescaled by it — that
        is the (g − y0) collapse — but by the whole offset vector, or by ``fallback_norm``.
        """
        if goal is None:
            return fhat * fallback_norm, y0 + implied * fallback_norm
        want = goal - y0
        _, y, _, _ = self.integrate(fhat, np.zeros(self.n), implied, np.zeros(self.n), 1.0, 1.0 / self.T, 1.0)
        extent = np.ptp(y, axis=0)
        big = np.abs(implied) > SCALE_SHARE * np.maximum(extent, 1e-300)
        whole = float(np.linalg.norm(implied))
        uniform = (float(np.linalg.norm(want)) / whole if whole > SCALE_SHARE * float(np.linalg.norm(extent))
                   else fallback_norm)
        scale = np.where(big, want / np.where(big, implied, 1.0), uniform)
        return fhat * scale, goal

    def integrate(self, f: np.ndarray, y0, goal, v0, tau: float, dt: float, t_end: float):
        """Integrate τ²ÿ = K(g − y) − τDẏ + f(t/τ) from rest state (y0, v0) to t_end."""
        n_steps = max(1, int(round(t_end / dt)))
        tt = np.arange(n_steps + 1) * dt
        uu = np.linspace(0.0, 1.0, self.T)
        u = np.stack([np.interp(tt / tau, uu, f[:, j], right=0.0) for j in range(self.n)], axis=1) / tau ** 2
        e, v, a = spring_response(y0 - goal, v0, u, math.sqrt(self.K) / tau, dt, tt)
        return tt, e + goal, v, a

    def plan(self, req: PlanRequest) -> PlanResult:
        raw = req.raw
        n = self.n
        if req.t0:
            raise BadRequest("t0: the motion library plans whole movements; to continue a movement under way, "
                             "give its samples so far as observed (with fraction)")
        label = raw.get("label")
        observed = raw.get("observed")
        extra: dict = {}
        if observed is not None and raw.get("weights") is not None:
            raise BadRequest("weights: give either observed samples (completion) or weights, not both")
        if observed is not None:
            if not isinstance(observed, dict):
                raise BadRequest("observed: expected {t: [T], positions: [T, n]}")
            fraction = float(raw.get("fraction", 0.5))
            demo = observed_demo(observed, self.joint_names)
            rec = self.recognize(demo, fraction)
            fhat, c = unflat(rec["force"], n), rec["scale"]
            f_est = fhat / c
            y0, v0n, a0n, tau = rec["y0"], rec["v0"], rec["a0"], rec["tau"]
            if rec.get("goal") is not None:           # conditioned on the observed positions (with its std)
                g_est = rec["goal"]
                extra["goal_estimate"] = {"goal": rec["goal"], "std": rec["goal_std"]}
            else:
                g_est = y0 + (a0n * tau ** 2 + 2 * math.sqrt(self.K) * v0n * tau - f_est[0]) / self.K   # eq. 3.8
            goal = req.vector("goal", n, g_est) if req.goal is not None else None
            if goal is None:
                f, goal = f_est, g_est
            else:
                f, goal = self.rescale(f_est, y0, g_est - y0, goal, 1.0)
            v0 = v0n
            extra["recognized"] = {"label": rec["label"], "scores": rec["scores"][:5], "weights": rec["weights"],
                                   "method": rec["method"]}
            duration = float(req.duration) if req.duration is not None else tau
            if req.start is not None:
                y0 = req.vector("start", n, y0)
        else:
            if raw.get("weights") is not None:
                fhat = unflat(self.force_of(raw["weights"]), n)
                norm = self.norm_mean
                duration_default = self.duration_mean
            elif label is None and self.refined is not None:
                fhat = unflat(self.refined_force(), n)
                norm, duration_default = self.refined["norm"], self.refined["duration"]
            elif label is not None:
                if label not in self.labels:
                    raise BadRequest(f"label: {label!r} is not in the library; labels: {self.labels}")
                i = self.labels.index(label)
                fhat = unflat(self.label_mean[i], n)
                norm, duration_default = self.label_norm[i], self.label_duration[i]
                if req.goal is None:   # the label's mean size and goal offset, from wherever it starts
                    y0 = req.vector("start", n, np.zeros(n))
                    v0 = req.vector("start_velocity", n, np.zeros(n))
                    return self.finish(req, fhat * norm, y0, y0 + self.label_offset[i], v0,
                                       float(req.duration) if req.duration is not None else duration_default, extra)
            else:
                fhat, norm, duration_default = unflat(self.mean, n), self.norm_mean, self.duration_mean
            y0 = req.vector("start", n, np.zeros(n))
            v0 = req.vector("start_velocity", n, np.zeros(n))
            implied = -fhat[0] / self.K                                                     # eq. 3.9
            goal_in = req.vector("goal", n, np.zeros(n)) if req.goal is not None else None
            f, goal = self.rescale(fhat, y0, implied, goal_in, norm)
            duration = float(req.duration) if req.duration is not None else duration_default
        if req.start_velocity is not None:
            v0 = req.vector("start_velocity", n, v0)
        return self.finish(req, f, y0, goal, v0, duration, extra)

    def finish(self, req: PlanRequest, f, y0, goal, v0, duration: float, extra: dict) -> PlanResult:
        n = self.n
        t_end = horizon(req, duration)
        if (t_end / req.dt + 1) * n > MAX_PLAN_POINTS:
            raise BadRequest("dt: the plan would exceed the plan cap; use a larger dt")
        t, y, v, a = self.integrate(f, y0, goal, v0, duration, req.dt, t_end)
        end, stop = settle(np.abs(y - goal).max(axis=1), int(round(duration / req.dt)), req.goal_tolerance)
        t, y, v, a = t[:end + 1], y[:end + 1], v[:end + 1], a[:end + 1]
        goal_error = float(np.abs(y[-1] - goal).max())
        tol = req.goal_tolerance if req.goal_tolerance is not None else 1e-2 * max(1.0, float(np.abs(goal - y0).max()))
        extra["goal"] = goal
        return PlanResult(t=t, positions=y, velocities=v, accelerations=a, reached_goal=goal_error <= tol,
                          stop_reason=stop, goal_error=goal_error, extra=extra)

    def insides_data(self) -> dict:
        """What ``insides`` needs, for the viewer's process: the plain data without the recogniser's D × D
        kernel statistics (8 MB at the default D, and not shown)."""
        return {k: v for k, v in self.to_data().items() if k != "kern"}

    def insides(self, demo=None, k: int = 5) -> dict:
        """The first k eigenforces of each library (per DoF) over normalised time, and the spectra."""
        u = np.linspace(0.0, 1.0, self.T)
        out = {"t": u, "series": {}, "bars": {}, "text": {}}
        for name, dofs in self.group_dofs():
            lam, V = self.library(dofs)
            out["bars"][f"{name}/spectrum"] = lam[:min(50, len(lam))]
            for i in range(min(k, V.shape[1])):
                for c, j in enumerate(dofs):
                    out["series"][f"{name}/eigenforces/{i}/{self.joint_names[j]}"] = V[c * self.T:(c + 1) * self.T, i]
        for c, dof in enumerate(self.joint_names):
            out["series"][f"mean_force/{dof}"] = self.mean[c * self.T:(c + 1) * self.T]
        out["text"]["summary"] = (f"{self.N} demos, labels {self.labels}, T = {self.T}, K = {self.K}, "
                                  f"d = {self.d}, architecture {self.architecture}")
        return out

    # ---- reports ----
    def spectrum(self) -> list[dict]:
        out = []
        for name, dofs in self.group_dofs():
            lam, _ = self.library(dofs)
            total = float(lam.sum()) or 1.0
            k = min(self.d, len(lam))
            out.append({"group": name, "dofs": [self.joint_names[j] for j in dofs],
                        "eigenvalues": lam[:k].tolist(), "explained": float(lam[:k].sum() / total)})
        return out


def observed_demo(observed: dict, joint_names: list[str]) -> Demo:
    t = as_array(observed.get("t"), "observed.t", ndim=1)
    if len(t) < MIN_SAMPLES:
        raise BadRequest(f"observed.t: needs at least {MIN_SAMPLES} samples, got {len(t)}")
    if (np.diff(t) <= 0).any():
        raise BadRequest("observed.t: time must be strictly increasing")
    y = as_array(observed.get("positions"), "observed.positions", ndim=2, rows=len(t), cols=len(joint_names))
    return Demo(t=t, positions=y, joint_names=list(joint_names))


class MotionLibraryLearner(Learner):
    name = "motion_library"
    space = "joint"
    min_demos = 1
    max_demos = None

    def forces(self, demos: list[Demo], joint_names: list[str], T: int, K: float, report: dict | None = None):
        """Normalised forces (N, T·n), norms, goal offsets (N, n), durations and start-shifted positions
        (N, T·n); validates each demo. ``report`` gets the estimate's residuals (N, n) as ``residual``."""
        F = np.empty((len(demos), T * len(joint_names)))
        P = np.empty_like(F)             # the start-shifted positions on the same grid
        G = np.empty_like(F)             # each DoF's force normalised by its own norm (the seed's independent)
        dof_norms = np.empty((len(demos), len(joint_names)))
        norms = np.empty(len(demos))
        offsets = np.empty((len(demos), len(joint_names)))
        residuals = np.empty((len(demos), len(joint_names)))   # RMS distance of the smoothed estimate from the samples
        for i, demo in enumerate(demos):
            if demo.space != "joint":
                raise BadRequest(f"demos[{i}]: demo {demo.id} is in {demo.space!r} space; the motion library "
                                 "learns joint-space (or abstract DoF) demos")
            if demo.joint_names != joint_names:
                raise BadRequest(f"demos[{i}]: demo {demo.id} has joint_names {demo.joint_names}, "
                                 f"the library has {joint_names}")
            if len(demo.t) < MIN_SAMPLES:
                raise BadRequest(f"demos[{i}]: demo {demo.id} has {len(demo.t)} samples; at least {MIN_SAMPLES}")
            est: dict = {}
            f, _ = forcing_term(demo.t, demo.positions, T, K, est)
            residuals[i] = est["residual"]
            Y = grid_positions(demo.t, demo.positions, 1.0, T, T)
            P[i] = flat(Y - Y[0])
            v = flat(f)
            norms[i] = np.linalg.norm(v)
            if norms[i] < 1e-12:
                raise BadRequest(f"demos[{i}]: demo {demo.id} does not move (its forcing term is zero)")
            F[i] = v / norms[i]
            per = np.linalg.norm(f, axis=0)
            dof_norms[i] = per
            G[i] = flat(f / np.maximum(per, 1e-12))
            offsets[i] = Y[-1] - Y[0]
        if report is not None:
            report["residual"] = residuals
        return F, norms, offsets, np.array([d.duration for d in demos]), P, (G, dof_norms)

    def fit(self, demos, params):
        p = check_params(params, PARAMS, self.name)
        joint_names = list(demos[0].joint_names)
        n = len(joint_names)
        if p["architecture"] == "groups":
            if not p["groups"]:
                raise BadRequest("params.groups: required with architecture 'groups', e.g. {\"arm\": [\"j1\", \"j2\"]}")
            for g, names in p["groups"].items():
                if not isinstance(names, list) or not names or any(x not in joint_names for x in names):
                    raise BadRequest(f"params.groups.{g}: expected a list of DoF names out of {joint_names}")
        elif p["groups"] is not None:
            raise BadRequest("params.groups: only used with architecture 'groups'")
        if p["d"] > p["samples"] * n:
            raise BadRequest(f"params.d: {p['d']} eigenforces, but a library of {n} DoFs × {p['samples']} samples "
                             f"has {p['samples'] * n}")
        t0 = time.perf_counter()
        est: dict = {}
        F, norms, offsets, durations, P, per_dof = self.forces(demos, joint_names, p["samples"], p["K"], est)
        T = p["samples"]
        empty = dict(N=0, mean=np.zeros(T * n), scatter=np.zeros((T * n, T * n)), within=np.zeros((T * n, T * n)),
                     labels=[], label_count=np.zeros(0), label_mean=np.zeros((0, T * n)), label_norm=np.zeros(0),
                     label_offset=np.zeros((0, n)), label_duration=np.zeros(0), norm_mean=0.0, duration_mean=0.0,
                     pos_mean=np.zeros((0, T * n)), pos_within=np.zeros((T * n, T * n)),
                     dof={"mean": np.zeros((n, T)), "scatter": np.zeros((n, T, T)), "within": np.zeros((n, T, T)),
                          "label_mean": np.zeros((0, n, T)), "label_norm": np.zeros((0, n)), "norm_mean": np.zeros(n)})
        if p["kernel_features"]:
            # the feature map is fixed here, by the first fit, and kept by every update (so the update is exact)
            p["kernel_scale"] = p["kernel_scale"] or kernel_scale_of(P)
            D = KernelFeatures(T, n, p["kernel_features"], p["kernel_scale"]).D
            empty["kern"] = {"scale": p["kernel_scale"], "mean": np.zeros((0, D)), "within": np.zeros((D, D))}
        model = MotionLibrary(joint_names=joint_names, robot=demos[0].robot, T=T, K=p["K"], d=p["d"],
                              architecture=p["architecture"], groups=p["groups"] or {}, params=p, **empty)
        add_forces(model, F, norms, offsets, durations, [d.label for d in demos], P, per_dof)
        return model, self.report(model, F, time.perf_counter() - t0, est["residual"])

    def update(self, model: MotionLibrary, demos: list[Demo]) -> dict:
        """Add demos to a library in place (eq. 3.14/3.15); returns the fit report."""
        t0 = time.perf_counter()
        est: dict = {}
        F, norms, offsets, durations, P, per_dof = self.forces(demos, model.joint_names, model.T, model.K, est)
        add_forces(model, F, norms, offsets, durations, [d.label for d in demos], P, per_dof)
        return self.report(model, F, time.perf_counter() - t0, est["residual"])

    def report(self, model: MotionLibrary, F: np.ndarray, seconds: float, res: np.ndarray) -> dict:
        """Size, spectrum, and the relative reconstruction error of the new demos against d."""
        errs = {}
        for d in sorted({1, 2, 5, 10, model.d, 20, 50} & set(range(1, model.T * model.n + 1))):
            B = model.basis(d)
            R = F - model.mean
            E = R - (R @ B) @ B.T
            errs[str(d)] = float(np.sqrt((E ** 2).sum(axis=1)).mean())
        estimate = {
            "method": "least-squares quintic spline on the demos' own time stamps",
            "residual_rms": [float(x) for x in np.sqrt(np.mean(res ** 2, axis=1))],
            "residual_max": float(res.max()) if res.size else 0.0}
        return {"demos": model.N, "labels": model.labels, "samples": model.T, "d": model.d,
                "architecture": model.architecture, "libraries": model.spectrum(), "reconstruction": errs,
                "estimate": estimate, "seconds": seconds}

    def load(self, data):
        return from_data(MotionLibrary, data, self.name)


def add_forces(model: MotionLibrary, F, norms, offsets, durations, labels, P=None, per_dof=None) -> None:
    """Merge normalised forces (and start-shifted positions P, and per-DoF normalised forces) into the
    model's statistics (all of them, per label, within-label)."""
    N0 = model.N
    n = model.n
    K = model.kern if P is not None else None
    Phi = model.features(P) if K is not None else None
    D = model.dof if per_dof is not None else None
    if D is not None:
        G, dof_norms = per_dof
        n_, T_ = model.n, model.T
        Gd = G.reshape(len(G), n_, T_)
        for j in range(n_):
            _, D["mean"][j], D["scatter"][j] = merge(N0, D["mean"][j], D["scatter"][j], *batch_stats(Gd[:, j]))
        D["norm_mean"] = (D["norm_mean"] * N0 + dof_norms.sum(axis=0)) / (N0 + len(G))
    model.N, model.mean, model.scatter = merge(model.N, model.mean, model.scatter, *batch_stats(F))
    total = N0 + len(F)
    model.norm_mean = (model.norm_mean * N0 + norms.sum()) / total
    model.duration_mean = (model.duration_mean * N0 + durations.sum()) / total
    model.duration = model.duration_mean
    for lab in sorted({x for x in labels if x is not None}):
        sel = np.array([x == lab for x in labels])
        if lab not in model.labels:
            model.labels.append(lab)
            n = model.n
            model.label_count = np.append(model.label_count, 0.0)
            model.label_mean = np.vstack([model.label_mean, np.zeros((1, model.T * n))])
            model.label_norm = np.append(model.label_norm, 0.0)
            model.label_offset = np.vstack([model.label_offset, np.zeros((1, n))])
            model.label_duration = np.append(model.label_duration, 0.0)
            if model.pos_mean is not None:
                model.pos_mean = np.vstack([model.pos_mean, np.zeros((1, model.T * n))])
            if D is not None:
                D["label_mean"] = np.concatenate([D["label_mean"], np.zeros((1, n, model.T))])
                D["label_norm"] = np.vstack([D["label_norm"], np.zeros((1, n))])
            if K is not None:
                K["mean"] = np.vstack([K["mean"], np.zeros((1, K["mean"].shape[1]))])
        i = model.labels.index(lab)
        na, nb = model.label_count[i], float(sel.sum())
        # within-label scatters: merge this label's batch into its part (the other labels are unchanged)
        merge_label(model.within, model.label_mean[i], na, F[sel])
        if D is not None:
            for j in range(n):
                merge_label(D["within"][j], D["label_mean"][i, j], na, Gd[sel, j])
            D["label_norm"][i] = (D["label_norm"][i] * na + dof_norms[sel].sum(axis=0)) / (na + nb)
        if P is not None and model.pos_mean is not None:
            merge_label(model.pos_within, model.pos_mean[i], na, P[sel])
        if K is not None:
            merge_label(K["within"], K["mean"][i], na, Phi[sel])
        w = lambda old, new: (old * na + new.sum(axis=0)) / (na + nb)   # noqa: E731
        model.label_norm[i] = w(model.label_norm[i], norms[sel])
        model.label_offset[i] = w(model.label_offset[i], offsets[sel])
        model.label_duration[i] = w(model.label_duration[i], durations[sel])
        model.label_count[i] = na + nb
    model._eig.clear()
    model._sig.clear()
    model._pos.clear()
    model._dof_libs.clear()


@hookimpl
def register_learners(register):
    register(MotionLibraryLearner, name="motion_library")
