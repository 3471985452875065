"""The motion library's forcing terms from real recordings (seed 000 eq. 3.7): a least-squares quintic
spline over each demo's own times, its knot count per DoF by generalised cross-validation (dense for a clean
demo, sparse for a noisy one), sampled on the normalised grid; and the DoF-major vectors the statistics keep."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

MIN_SAMPLES = 4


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
        from scipy.interpolate import make_interp_spline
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
    from scipy.interpolate import make_interp_spline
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

