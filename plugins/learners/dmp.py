"""The ``dmp`` learner: a discrete joint-space dynamic movement primitive.

One shared phase ``s`` drives all joints: ``τ ṡ = −α s`` with ``s(0) = 1`` and
``s(τ) = e^{−α}`` (default α = ln 100, so ``s(τ) = 0.01``). Each joint follows a
critically damped spring in ``e = y − g`` with ``D = 2√K``:

    τ² ë + D τ ė + K e = G(s)

Formulations (``params.formulation``), differing only in ``G``:

* ``pastor2009`` (default): ``G = K f(s) − K (g − y0) s`` (Pastor et al. 2009).
  The forcing term is not multiplied by ``(g − y0)``, so it never collapses:
  a wave whose goal equals its start reproduces exactly, and a new goal adds
  the learned shape on top of a smooth transition.
* ``ijspeert2013``: ``G = f(s) · (g − y0)/(g_demo − y0_demo)`` per joint
  (Ijspeert et al. 2013, goal scaling). A joint whose demo amplitude is below
  ``scale_eps`` is not scaled (scaling by ~1/0 is the classic collapse).
* ``ijspeert2013_noscale``: ``G = f(s)``.

The forcing term is ``f(s) = s · Σ ψᵢ(s) wᵢ / Σ ψᵢ(s)`` on Gaussian bases whose
centres are spaced evenly in time. The weights are fitted by regularised least
squares on the normalised features (``regression="ridge"``, the default) or by
locally weighted regression, one basis at a time (``"lwr"``, seed 002 eq. 8–9).
LWR ignores that neighbouring normalised bases overlap; on a 7-joint, 2 s test
gesture with 40 bases it reproduced with 1.8 % RMSE of the joint range against
0.06 % for ridge, which is why ridge is the default.

Planning has no per-step Python loop: the spring is linear time-invariant, so
the solution is the closed-form homogeneous response plus the exact response to
the piecewise-linear input on the time grid, computed by ``scipy.signal.lfilter``
(the recurrence ``x_{k+1} = Φ x_k + P u_k + Q u_{k+1}`` of the first-order-hold
discretisation). Velocities and accelerations come from the same state, so they
are consistent with the positions (acceleration from the ODE itself).

Duration: ``duration`` is the time in [s] the movement takes (τ = duration);
twice the duration is the same path, twice as slow.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import OrderedDict

import numpy as np

from daemon import hookimpl, tall
from daemon.errors import BadRequest
from daemon.learning import (MAX_PLAN_POINTS, Learner, Model, PlanRequest, PlanResult, check_params, from_data,
                              horizon, settle)

from . import coupling

FORMULATIONS = ("pastor2009", "ijspeert2013", "ijspeert2013_noscale")
REGRESSIONS = ("auto", "ridge", "trajectory", "lwr")
AUTO_TOLERANCE = 0.002  # "auto": refit by trajectory when ridge reproduces worse than 0.2 % of a range (RMSE)

PARAMS = {
    "n_bases": (int, None, lambda v: 2 <= v <= 2000, "number of basis functions per joint; default 20 per second of demo"),
    "bases_per_second": (float, 20.0, lambda v: 0 < v <= 1000, "used when n_bases is not given (seed 002 §4.2.2)"),
    "formulation": (str, "pastor2009", lambda v: v in FORMULATIONS, f"one of {FORMULATIONS}"),
    "K": (float, 156.25, lambda v: v > 0, "spring stiffness in scaled time (Ijspeert: α_z β_z = 25·25/4)"),
    "alpha_s": (float, math.log(100.0), lambda v: v > 0, "phase decay: s(τ) = exp(−alpha_s)"),
    "regression": (str, "auto", lambda v: v in REGRESSIONS,
                   "'ridge' (forcing-term least squares), 'trajectory' (position least squares), 'lwr', or 'auto': "
                   "ridge, and trajectory when ridge reproduces the demo worse than 0.2 % of its range (noisy demos)"),
    "ridge": (float, 1e-6, lambda v: v >= 0, "ridge regularisation, relative to the mean feature energy"),
    "width": (float, 1.0, lambda v: v > 0, "basis width factor: 1 = neighbours cross at half height"),
    "scale_eps": (float, 1e-3, lambda v: v >= 0, "ijspeert2013: demo amplitude below which a joint is not scaled"),
}


@functools.lru_cache(maxsize=64)
def _centres(n_bases: int, alpha_s: float, width: float) -> tuple[np.ndarray, np.ndarray]:
    c = np.exp(-alpha_s * np.linspace(0.0, 1.0, n_bases))
    dc = np.abs(np.diff(c))
    dc = np.append(dc, dc[-1])
    h = 4.0 * math.log(2.0) / (width * dc) ** 2
    c.setflags(write=False)
    h.setflags(write=False)
    return c, h


def basis_centres(n_bases: int, alpha_s: float, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres in phase, evenly spaced in time over [0, τ], and widths ``h`` (ψ = exp(−h (s−c)²)); read-only."""
    return _centres(int(n_bases), float(alpha_s), float(width))


#: the forcing term as one product with the dense features up to this many of them (T × bases: 1.6 MB); beyond,
#: band column by band column (a 100,000-step plan on 2,000 bases would be 1.6 GB dense)
DENSE_FORCING = 200_000
BAND = 4  # bases either side of the nearest one that are evaluated at the default width (see band())


def band(c: np.ndarray, h: np.ndarray) -> int:
    """Bases either side of the nearest one to evaluate.

    BAND for the default width and 40 or more bases. Wider bases need more. So do few bases,
    because the centres are spaced exponentially in phase and early bases are wide relative
    to later samples. The dropped activations were measured below 1e-14 of the nearest.
    """
    if len(c) < 2:
        return 1
    w = math.sqrt(4.0 * math.log(2.0) / h[0]) / (c[0] - c[1])        # the width factor of basis_centres
    return int(math.ceil(BAND * max(w, 1.0))) + (2 if len(c) < 40 else 0)


def banded(s: np.ndarray, c: np.ndarray, h: np.ndarray):
    """The nonzero part of the features: column indices (len(s), W) and values s·ψ/Σψ (len(s), W).

    Only the bases nearest each sample are evaluated (``band``); centres are evenly spaced
    in time, so the nearest index follows from the phase directly.
    """
    B = len(c)
    k = band(c, h)
    width = 2 * k + 1
    if B <= width:
        idx = np.broadcast_to(np.arange(B), (len(s), B))
    else:
        alpha = -math.log(c[-1])
        nearest = np.rint(-np.log(np.maximum(s, 1e-300)) * ((B - 1) / alpha)).astype(np.intp)
        start = np.minimum(np.maximum(nearest - k, 0), B - width)      # (np.clip: 4x the time)
        idx = start[:, None] + np.arange(width)
    d = s[:, None] - np.take(c, idx)
    psi = np.exp(-np.take(h, idx) * (d * d))
    psi *= (s / np.maximum(psi @ np.ones(psi.shape[1]), 1e-300))[:, None]   # (a row sum as a product: 5× faster)
    return idx, psi


def design(s: np.ndarray, c: np.ndarray, h: np.ndarray):
    """The features as a sparse CSR matrix (len(s), n_bases): 2·BAND+1 nonzeros per row."""
    idx, psi = banded(s, c, h)
    T, W = idx.shape
    from scipy import sparse              # imported where used: `motiond plugins` and `info` start fast
    return sparse.csr_matrix((psi.ravel(), np.ascontiguousarray(idx).ravel(), np.arange(0, T * W + 1, W)),
                             shape=(T, len(c)))


def features(s: np.ndarray, c: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Normalised basis activations times the phase, shape (len(s), n_bases)."""
    return Features(s, c, h).dense


#: rows of features per block of :class:`Features` at least (fewer rows: the products' calls cost more than the
#: zeros they skip)
BLOCK_ROWS = 64


class Features:
    """The features (:func:`features`) held dense, with row blocks and the columns each block touches.

    A sample activates only the bases of its band (2·band+1 of them, :func:`banded`), and the band moves along
    the bases with time. Each block of rows reaches a few bases more than one band. So the products with the
    features (XᵀX, Xᵀf, X w) run block by block over those columns alone. At 1,000 samples and 50 bases that is
    a third of the dense products' work; each product's entries are the dense ones, summed in another order.
    """

    def __init__(self, s: np.ndarray, c: np.ndarray, h: np.ndarray):
        idx, psi = banded(s, c, h)
        T, B = len(s), len(c)
        X = np.zeros(T * B)
        X[(idx + (np.arange(T) * B)[:, None]).ravel()] = psi.ravel()
        self.dense = X.reshape(T, B)
        n = max(1, min(T // BLOCK_ROWS, round(B / idx.shape[1])))
        edges = [T * i // n for i in range(n + 1)]
        first = idx[:, 0]                      # a row's columns are first … first + band: lo and hi of the block
        lo = np.minimum.reduceat(first, edges[:-1]).tolist()
        hi = (np.maximum.reduceat(first, edges[:-1]) + idx.shape[1]).tolist()
        self.blocks = list(zip(edges[:-1], edges[1:], lo, hi))

    def gram(self, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """XᵀX (B, B) and Xᵀf (B, n) for f (T, n)."""
        B = self.dense.shape[1]
        A, r = np.zeros((B, B)), np.zeros((B, f.shape[1]))
        for a, b, lo, hi in self.blocks:
            xb = self.dense[a:b, lo:hi]
            A[lo:hi, lo:hi] += xb.T @ xb
            r[lo:hi] += xb.T @ f[a:b]
        return A, r

    def __matmul__(self, w: np.ndarray) -> np.ndarray:
        """X w (T, n) for weights w (B, n)."""
        out = np.empty((self.dense.shape[0], w.shape[1]))
        for a, b, lo, hi in self.blocks:
            np.matmul(self.dense[a:b, lo:hi], w[lo:hi], out=out[a:b])
        return out


@functools.lru_cache(maxsize=256)
def spring_discretisation(omega: float, h: float):
    """Exact first-order-hold discretisation of ``ë + 2ω ė + ω² e = u`` with step ``h``.

    Returns ``Φ`` (2×2), ``P``, ``Q`` (2,) with ``x_{k+1} = Φ x_k + P u_k + Q u_{k+1}``, x = (e, ė).
    """
    M = np.zeros((4, 4))
    M[0, 1] = 1.0
    M[1, 0] = -omega * omega
    M[1, 1] = -2.0 * omega
    M[1, 2] = 1.0
    M[2, 3] = 1.0 / h
    from scipy.linalg import expm
    E = expm(M * h)
    phi, g0, g1 = E[:2, :2], E[:2, 2], E[:2, 3]
    return phi, g0 - g1, g1


def spring_response(e0: np.ndarray, v0: np.ndarray, u: np.ndarray, omega: float, h: float, tt: np.ndarray):
    """Solve ``ë + 2ω ė + ω² e = u`` on a uniform grid ``tt`` (relative times from 0, step h).

    e0, v0: initial error and velocity, shape (n,); u: input samples, shape (N, n).
    Returns e, ė, ë, each (N, n). Exact for piecewise-linear u.

    The positions come from one filter (:func:`spring_positions`); the velocities from the recurrence's first
    row solved for ė_k, e_{k+1} = φ₀₀ e_k + φ₀₁ ė_k + P₀ u_k + Q₀ u_{k+1} (φ₀₁ ≈ h: 1e-12 of the largest
    velocity off filtering ė as well, at two thirds of the time), the last from its second row.
    """
    phi, P, Q = spring_discretisation(omega, h)
    e = spring_positions(e0, v0, u, omega, h)
    v = np.empty_like(e)
    v[0] = v0
    if len(e) > 1:
        v[1:-1] = (e[2:] - phi[0, 0] * e[1:-1] - P[0] * u[1:-1] - Q[0] * u[2:]) / phi[0, 1]
        v[-1] = phi[1, 0] * e[-2] + phi[1, 1] * v[-2] + P[1] * u[-2] + Q[1] * u[-1]
    acc = u - 2.0 * omega * v - omega * omega * e
    return e, v, acc


def spring_positions(e0: np.ndarray, v0: np.ndarray, u: np.ndarray, omega: float, h: float) -> np.ndarray:
    """The positions e of :func:`spring_response` alone, by one filter: eliminating ė from the recurrence
    (Cayley–Hamilton: Φ² = tr Φ · Φ − det Φ · I) leaves e_j = tr Φ e_{j−1} − det Φ e_{j−2} + Q₀ u_j
    + (P₀ − φ₁₁Q₀ + φ₀₁Q₁) u_{j−1} + (φ₀₁P₁ − φ₁₁P₀) u_{j−2} for j ≥ 2, started from the exact e_0, e_1."""
    N = u.shape[0]
    e = np.empty(u.shape)
    e[0] = e0
    if N < 2:
        return e
    b, a, start = _position_filter(omega, h)
    if N == 2:
        e[1] = start[0] @ np.stack((e0, v0, u[0], u[1]))
        return e
    # e_1 and the filter's state (direct form II transposed) after inputs u_0, u_1 and outputs e_0, e_1, all
    # linear in (e_0, v_0, u_0, u_1): one (3, 4) product
    e1, z0, z1 = start @ np.stack((e0, v0, u[0], u[1]))
    e[1] = e1
    from scipy.signal import lfilter
    e[2:] = lfilter(b, a, u[2:], axis=0, zi=np.stack((z0, z1)))[0]                     # along time
    return e


@functools.lru_cache(maxsize=256)
def _position_filter(omega: float, h: float):
    """:func:`spring_positions`' filter (b, a) and the (3, 4) map from (e_0, v_0, u_0, u_1) to e_1 and the
    filter's state after the first two samples."""
    phi, P, Q = spring_discretisation(omega, h)
    a1, a2 = -(phi[0, 0] + phi[1, 1]), phi[0, 0] * phi[1, 1] - phi[0, 1] * phi[1, 0]
    b = (Q[0], P[0] - phi[1, 1] * Q[0] + phi[0, 1] * Q[1], phi[0, 1] * P[1] - phi[1, 1] * P[0])
    e1 = np.array([phi[0, 0], phi[0, 1], P[0], Q[0]])
    # z0 = b1 u_1 + b2 u_0 − a1 e_1 − a2 e_0; z1 = b2 u_1 − a2 e_1
    z0 = np.array([-a2, 0.0, b[2], b[1]]) - a1 * e1
    z1 = np.array([0.0, 0.0, 0.0, b[2]]) - a2 * e1
    start = np.stack((e1, z0, z1))
    start.setflags(write=False)
    return tuple(float(x) for x in b), (1.0, float(a1), float(a2)), start


def derivatives(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration by second-order finite differences (non-uniform t allowed)."""
    step = (t[-1] - t[0]) / (len(t) - 1)
    if len(t) < 3 or np.abs(np.diff(t) - step).max() > 1e-9 * max(abs(step), 1e-300):
        yd = np.gradient(y, t, axis=0, edge_order=2)
        return yd, np.gradient(yd, t, axis=0, edge_order=2)
    yd = _uniform_gradient(y, step)
    return yd, _uniform_gradient(yd, step)


def _uniform_gradient(y: np.ndarray, h: float) -> np.ndarray:
    """``np.gradient(y, h, axis=0, edge_order=2)`` for a uniform step, without its generality's cost."""
    g = np.empty_like(y)
    np.subtract(y[2:], y[:-2], out=g[1:-1])
    g[1:-1] *= 0.5 / h
    # the one-sided ends, (−3 y₀ + 4 y₁ − y₂) / 2h and (3 y₋₁ − 4 y₋₂ + y₋₃) / 2h: one small product
    g[::len(g) - 1] = _GRADIENT_ENDS @ np.concatenate((y[:3], y[-3:])) * (0.5 / h)
    return g


_GRADIENT_ENDS = np.array([[-3.0, 4.0, -1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, -4.0, 3.0]])


def start_velocity(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The demo's velocity at t[0] from a quadratic least-squares fit over its first samples.

    A difference of the first two samples would carry the recording noise (σ/dt); the fit averages it.
    """
    m = min(len(t), max(5, min(len(t) // 20, 50)))
    if m < 3:
        return (y[1] - y[0]) / (t[1] - t[0])
    # the slope at t[0] of the least-squares quadratic (what np.polyfit(·, 2)[1] is), by its 3 × 3 normal
    # equations in times scaled to [0, 1] (well conditioned whatever the sampling rate)
    scale = float(t[m - 1] - t[0])
    x = (t[:m] - t[0]) / scale
    # the slope is a weighting of the samples: w = r0 + r1 x + r2 x², r the middle row of the inverse of the
    # normal matrix (its entries are the moments Σ x^k); one product, no (m, 3) design
    S0, S1, S2, S3, S4 = float(m), float(x.sum()), float((x2 := x * x).sum()), float((x2 * x).sum()), \
        float((x2 * x2).sum())
    # that row by cofactors (the matrix is symmetric): no LAPACK call for a 3 × 3
    c0, c1, c2 = S2 * S3 - S1 * S4, S0 * S4 - S2 * S2, S1 * S2 - S0 * S3
    det = S0 * (S2 * S4 - S3 * S3) + S1 * c0 + S2 * (S1 * S3 - S2 * S2)
    return ((c0 + c1 * x + c2 * x2) @ y[:m]) / (det * scale)


class DmpModel(Model):
    learner = "dmp"
    version = 1
    retargetable = True          # continues from its phase and state toward a new goal (executions/<id>/retarget)

    def __init__(self, *, joint_names, robot, tau, y0, goal, weights, centres, widths, K, alpha_s,
                 formulation, scale_eps, params):
        self.joint_names = list(joint_names)
        self.robot = robot
        self.tau = float(tau)
        self.duration = self.tau
        self.y0 = np.asarray(y0, dtype=float)
        self.goal = np.asarray(goal, dtype=float)
        self.weights = np.asarray(weights, dtype=float)     # (B, n)
        self.centres = np.asarray(centres, dtype=float)
        self.widths = np.asarray(widths, dtype=float)
        self.K = float(K)
        self.alpha_s = float(alpha_s)
        self.formulation = formulation
        self.scale_eps = float(scale_eps)
        self.params = params
        self._grids: OrderedDict = OrderedDict()    # (tau, dt, t0, steps) -> the spring's response to f(s) there
        self._grids_lock = threading.Lock()

    # ---- serialisation ----
    def to_data(self) -> dict:
        return {"version": self.version, "joint_names": self.joint_names, "robot": self.robot, "tau": self.tau,
                "y0": self.y0, "goal": self.goal, "weights": self.weights, "centres": self.centres,
                "widths": self.widths, "K": self.K, "alpha_s": self.alpha_s, "formulation": self.formulation,
                "scale_eps": self.scale_eps, "params": self.params}

    # ---- refinement (daemon/refine.py) ----
    def parameters(self, options: dict) -> tuple[np.ndarray, np.ndarray]:
        """The forcing-term weights (B·n,), flattened basis-major, and an exploration scale per weight
        (the spread of each joint's weights)."""
        for key in ("demo", "label", "d"):
            if options.get(key) is not None:
                raise BadRequest(f"{key}: a dmp refines its own movement; {key} is for a motion_library")
        spread = self.weights.std(axis=0)
        # a joint that hardly moves in the demo still gets explored: at least a tenth of the widest spread
        spread = np.maximum(spread, max(0.1 * float(spread.max(initial=0.0)), 1e-3))
        return self.weights.ravel().copy(), np.broadcast_to(spread, self.weights.shape).ravel().copy()

    def with_parameters(self, theta: np.ndarray) -> "DmpModel":
        data = self.to_data()
        data.pop("version")
        data["weights"] = np.asarray(theta, dtype=float).reshape(self.weights.shape)
        return DmpModel(**data)

    # ---- the primitive ----
    def forcing(self, s: np.ndarray) -> np.ndarray:
        """The learned forcing term f(s), shape (len(s), n): the features times the weights, dense up to
        DENSE_FORCING of them; beyond, each sample's few nonzero bases (``banded``) times their weights, gathered
        directly (building a sparse matrix for one product cost more than the product)."""
        w = self.weights
        if len(s) * len(w) <= DENSE_FORCING:
            return Features(s, self.centres, self.widths) @ w        # 0.75× the band loop's time
        idx, psi = banded(s, self.centres, self.widths)
        f = psi[:, :1] * w.take(idx[:, 0], axis=0)        # one band column at a time: 0.8× einsum's time
        for j in range(1, idx.shape[1]):
            f += psi[:, j:j + 1] * w.take(idx[:, j], axis=0)
        return f

    def drive_terms(self, y0: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """G(s) = A ⊙ f(s) + B ⊙ s of the formulation for a movement from y0 (its origin) to goal: (A, B), (n,) each."""
        n = len(self.joint_names)
        if self.formulation == "pastor2009":
            return np.full(n, self.K), -self.K * (goal - y0)
        if self.formulation == "ijspeert2013":
            amp = self.goal - self.y0
            scale = np.where(np.abs(amp) > self.scale_eps, (goal - y0) / np.where(amp == 0, 1, amp), 1.0)
            return scale, np.zeros(n)
        return np.ones(n), np.zeros(n)

    def drive(self, s: np.ndarray, y0: np.ndarray, goal: np.ndarray, f: np.ndarray | None = None) -> np.ndarray:
        """G(s) of the formulation for a movement from y0 (its origin) to goal, shape (len(s), n); ``f`` is the
        forcing term f(s) when the caller has it already."""
        f = self.forcing(s) if f is None else f
        A, B = self.drive_terms(y0, goal)
        return A * f + B * s[:, None]

    GRIDS = 4        # time grids whose forcing responses a model keeps (the newest)

    def responses(self, tau: float, dt: float, t0: float, n_steps: int):
        """The spring's response on the grid t0 + k·dt (k = 0 … n_steps) to each input of a plan alone: U (3, N, 3)
        to a unit start error, a unit start velocity and the phase s as input, and Rf (3, N, n), the positions,
        velocities and accelerations to the joints' forcing terms f(s) as input (this model's). The spring is
        linear, so a plan on the grid is their weighted sum (:meth:`rollout`): the forcing term and the filter run
        once per grid, not per goal (a new goal of a 601-point panda plan: 0.59 → 0.26 ms), and the first plan on
        a grid filters the n forcing columns alone, as solving it directly did."""
        key = (float(tau), float(dt), float(t0), int(n_steps))
        with self._grids_lock:
            got = self._grids.get(key)
            if got is not None:
                self._grids.move_to_end(key)
                return got
        tt = np.arange(n_steps + 1) * dt
        s = np.exp(-self.alpha_s * (t0 + tt) / tau)
        f = self.forcing(s)
        n = f.shape[1]
        # one filter for both: the n forcing columns and the three unit inputs (a unit start error, a unit start
        # velocity, the phase), column by column the same numbers as a filter each, at 0.8× the time
        u = np.zeros((len(tt), n + 3))
        u[:, :n] = f
        u[:, n + 2] = s
        e0, v0 = np.zeros(n + 3), np.zeros(n + 3)
        e0[n], v0[n + 1] = 1.0, 1.0
        R = spring_response(e0, v0, u, math.sqrt(self.K) / tau, dt, tt)
        U = np.stack([r[:, n:] for r in R])
        Rf = np.stack([r[:, :n] for r in R])
        U.setflags(write=False)
        Rf.setflags(write=False)
        got = U, Rf
        with self._grids_lock:
            self._grids[key] = got
            while len(self._grids) > self.GRIDS:
                self._grids.popitem(last=False)
        return got

    def insides(self, demo=None) -> dict:
        """What the viewer shows under models/<id>/: phase, forcing term (learned vs target), bases."""
        n_t = 400
        t = np.linspace(0.0, self.tau, n_t)
        s = np.exp(-self.alpha_s * t / self.tau)
        f = self.forcing(s)
        out = {"t": t, "series": {"phase": s, "bases": features(s, self.centres, self.widths)}}
        for j, name in enumerate(self.joint_names):
            out["series"][f"forcing/{name}/learned"] = f[:, j]
        if demo is not None and demo.space == "joint" and len(demo.t) > 3:
            td = demo.t - demo.t[0]
            yd, ydd = derivatives(td, demo.positions)
            sd = np.exp(-self.alpha_s * td / self.tau)
            y0, g = demo.positions[0], demo.positions[-1]
            spring = self.tau ** 2 * ydd - self.K * (g - demo.positions) + 2 * math.sqrt(self.K) * self.tau * yd
            target = spring / self.K + (g - y0) * sd[:, None] if self.formulation == "pastor2009" else spring
            for j, name in enumerate(self.joint_names):
                out["series"][f"forcing/{name}/target"] = np.interp(t, td, target[:, j])
        return out

    def rollout(self, y0, goal, tau, dt, t_end, v0=None, t0=0.0, origin=None, coupled=None, forcing=None,
                positions_only=False):
        """Integrate from state (y0, v0) at time ``t0`` to ``t_end`` (s) in steps ``dt``; returns t, y, ẏ, ÿ.

        ``origin`` is where the movement started (default y0): replanning at t0 > 0 from the current
        state keeps the drive of the original movement, so the remainder is the same path. ``forcing`` is
        f(s) on this grid when the caller has it (the fit report: the fit's own features times the weights);
        ``positions_only`` returns t, y, None, None (the fit report's reproduction needs no more).
        """
        n_steps = int(round((t_end - t0) / dt))
        if n_steps < 1:
            raise BadRequest(f"duration: {t_end - t0:.6g} s is shorter than one step dt = {dt:.6g} s")
        if (n_steps + 1) * len(self.joint_names) > MAX_PLAN_POINTS:
            raise BadRequest(f"dt: {n_steps + 1} points × {len(self.joint_names)} joints exceeds the plan cap "
                             f"{MAX_PLAN_POINTS}; use a larger dt or a shorter duration")
        tt = np.arange(n_steps + 1) * dt
        t = t0 + tt if t0 else tt
        v0 = np.zeros_like(y0) if v0 is None else v0
        org = y0 if origin is None else origin
        if coupled is not None:      # (params, centres, radii, task): state-dependent, integrated step by step
            p, centres, radii, task = coupled
            drive = lambda tq: self.drive(np.exp(-self.alpha_s * tq / tau), org, goal)   # noqa: E731
            return coupling.integrate(drive, y0, v0, goal, self.K, tau, t0, dt, t_end, task, centres, radii, p)
        if forcing is None and not positions_only:
            # the plan as the sum of the grid's unit responses, each weighted by its input (exact: the spring is
            # linear): the start error, the start velocity, the drive's phase and forcing coefficients
            U, Rf = self.responses(tau, dt, t0, n_steps)
            A, B = self.drive_terms(org, goal)
            C = np.stack([y0 - goal, v0, B / (tau * tau)])            # (3, n): the weights of U's three inputs
            # the three (positions, velocities, accelerations) at once: one product and one scaled sum
            out = (U.reshape(-1, 3) @ C).reshape(Rf.shape)
            out += Rf * (A / (tau * tau))
            y, v, a = out
            y += goal
            return t, y, v, a
        s = np.exp(t * (-self.alpha_s / tau))
        omega = math.sqrt(self.K) / tau
        A, B = self.drive_terms(org, goal)                 # the drive G(s) = A f + B s, over τ²
        u = (self.forcing(s) if forcing is None else forcing) * (A / (tau * tau))
        u += s[:, None] * (B / (tau * tau))
        if positions_only:
            e = spring_positions(y0 - goal, v0, u, omega, dt)
            e += goal
            return t, e, None, None
        e, v, a = spring_response(y0 - goal, v0, u, omega, dt, tt)
        return t, e + goal, v, a

    def plan(self, req: PlanRequest) -> PlanResult:
        n = len(self.joint_names)
        y0 = req.vector("start", n, self.y0)
        goal = req.vector("goal", n, self.goal)
        v0 = req.vector("start_velocity", n, np.zeros(n))
        origin = req.vector("origin", n, self.y0 if req.t0 > 0 else y0)
        duration = float(req.duration) if req.duration is not None else self.tau
        tol = req.goal_tolerance
        t_end = horizon(req, duration)
        coupled = None
        if req.raw.get("coupling"):
            if req.kinematics is None:
                raise BadRequest("coupling: a joint-space model needs a robot to place its frame among the "
                                 "obstacles; this model has none")
            coupled = (*coupling.parse(req.raw["coupling"], req.obstacles), req.kinematics)
        t, y, v, a = self.rollout(y0, goal, duration, req.dt, t_end, v0=v0, t0=req.t0, origin=origin,
                                  coupled=coupled)
        arrival = req.raw.get("arrival", "on_time")
        if arrival not in ("on_time", "asymptotic"):
            raise BadRequest(f"arrival: {arrival!r} is not one of on_time, asymptotic")
        if arrival == "on_time" and coupled is None:
            y, v, a = arrive_on_time(t, y, v, a, goal, req.t0, duration)
        end, stop = settle(tall.rows(np.max, np.abs(y - goal)), int(round((duration - req.t0) / req.dt)), tol)
        t, y, v, a = t[:end + 1], y[:end + 1], v[:end + 1], a[:end + 1]
        goal_error = float(np.abs(y[-1] - goal).max())
        reached = goal_error <= (tol if tol is not None else 1e-2)
        return PlanResult(t=t, positions=y, velocities=v, accelerations=a, reached_goal=bool(reached),
                          stop_reason=stop, goal_error=goal_error)


#: the share of the movement (from t0 to τ) over which on-time arrival corrects the spring's leftover
ARRIVAL_WINDOW = 0.3
#: the quintic c3 s³ + c4 s⁴ + c5 s⁵ on [0, 1] with zero value, slope and curvature at 0 and value, slope and
#: curvature e0, e1, e2 at 1: (c3, c4, c5) = _QUINTIC @ (e0, e1, e2)
_QUINTIC = np.array([[10.0, -4.0, 0.5], [-15.0, 7.0, -1.0], [6.0, -3.0, 0.5]])


def arrive_on_time(t, y, v, a, goal, t0: float, duration: float):
    """The DMP's path plus the quintic q that takes its remaining position, velocity and acceleration at
    ``duration`` to the goal at rest: q = q' = q'' = 0 where it begins, q(τ) = g − y(τ), q'(τ) = −ẏ(τ),
    q''(τ) = −ÿ(τ). It acts over the last ARRIVAL_WINDOW of the movement only (of [0, τ], or from t0 when a
    replan starts later), so the rest is the DMP's own path, and the plan lands with continuous acceleration (it ended with |ÿ| of ~0.7 rad/s² at τ, then rest).
    The spring, and the Pastor form's start ≈ goal robustness, are unchanged.
    """
    k = int(np.argmin(np.abs(t - duration)))      # the point the plan ends on (as settle() rounds it)
    if t[k] - t0 <= 0:
        return y, v, a
    # the window is a share of the whole movement (it began at time 0): a replan from t0 before it corrects
    # exactly as the original plan did, so the remainder is the same path
    tw = max(t[k] * (1.0 - ARRIVAL_WINDOW), t0)
    w = int(np.searchsorted(t, tw - 1e-9))
    W = t[k] - t[w]
    if W <= 0:
        return y, v, a
    # q(σ) = c3 σ³ + c4 σ⁴ + c5 σ⁵ on σ = (t − t_w)/W: q(1) = e0 = g − y(τ), q'(1) = e1 = −ẏ(τ) W,
    # q''(1) = e2 = −ÿ(τ) W²
    C = _QUINTIC @ np.stack([goal - y[k], -v[k] * W, -a[k] * W * W])             # (3, n): c3, c4, c5
    sg = (t[w:k + 1] - t[w]) / W                 # the rollout's fresh arrays are corrected in place
    S = np.stack([sg, sg**2, sg**3, sg**4, sg**5], axis=1)
    y[w:k + 1] += S[:, 2:5] @ C
    v[w:k + 1] += S[:, 1:4] @ (C * np.array([[3.0], [4.0], [5.0]]) / W)
    a[w:k + 1] += S[:, 0:3] @ (C * np.array([[6.0], [12.0], [20.0]]) / W**2)
    y[k + 1:], v[k + 1:], a[k + 1:] = goal, 0.0, 0.0
    return y, v, a


MIN_DEMO_SAMPLES = 3


def one_demo(demos, params: dict, learner: str, space: str, hint: str):
    """The checked params, the single demo of a one-demo learner and its times from 0; n_bases filled in."""
    p = check_params(params, PARAMS, learner)
    if len(demos) != 1:
        raise BadRequest(f"demos: the {learner} learner learns from exactly one demo, got {len(demos)}")
    demo = demos[0]
    if demo.space != space:
        raise BadRequest(f"demos: demo {demo.id} is in {demo.space!r} space; {learner} needs a {space}-space demo "
                         f"({hint})")
    if len(demo.t) < MIN_DEMO_SAMPLES:
        raise BadRequest(f"demos: demo {demo.id} has {len(demo.t)} samples; the {learner} learner needs at least "
                         f"{MIN_DEMO_SAMPLES} (it fits accelerations)")
    t = demo.t - demo.t[0]
    if not p["n_bases"]:
        p["n_bases"] = min(2000, max(5, int(round(p["bases_per_second"] * float(t[-1])))))
    return p, demo, t


class DmpLearner(Learner):
    name = "dmp"
    space = "joint"

    def fit(self, demos, params):
        p, demo, t = one_demo(demos, params, self.name, "joint", "use cartesian_dmp for poses")

        def make(regression):
            kept = {}
            model = fitted(t, demo.positions, p, regression, demo.joint_names, demo.robot, kept)
            return model, {**fit_report(model, demo, kept.get("features")), "regression": regression}
        return auto_fit(make, p["regression"])

    def load(self, data):
        return from_data(DmpModel, data, self.name)


def fitted(t: np.ndarray, y: np.ndarray, p: dict, regression: str, names: list[str], robot,
           kept: dict | None = None) -> DmpModel:
    """A DmpModel fitted to y (T, n) at times t from 0, with ``regression`` (not "auto"); ``kept`` as in
    :func:`fit_weights`."""
    w, c, h = fit_weights(t, y, {**p, "regression": regression}, kept)
    return DmpModel(joint_names=names, robot=robot, tau=float(t[-1]), y0=y[0].copy(), goal=y[-1].copy(), weights=w,
                    centres=c, widths=h, K=p["K"], alpha_s=p["alpha_s"], formulation=p["formulation"],
                    scale_eps=p["scale_eps"], params=p)


def relative_error(report: dict) -> float:
    """The worst reproduction error of the fit (the spring's, from the demo's own start state) relative to the
    range; a pose model's orientation error counts too (its RMSE in degrees against a 180° range)."""
    rmse = np.atleast_1d(report.get("spring_rmse", report.get("spring_position_rmse")))
    rng = np.maximum(np.atleast_1d(report.get("range", 1.0)), 1e-9)
    err = float((rmse / rng).max())
    if "spring_orientation_rmse_deg" in report:
        err = max(err, float(report["spring_orientation_rmse_deg"]) / 180.0)
    return err


def auto_fit(make, regression: str):
    """``make(regression) -> (model, report)``; with "auto", ridge first and trajectory if it reproduces badly."""
    if regression != "auto":
        return make(regression)
    model, report = make("ridge")
    if relative_error(report) <= AUTO_TOLERANCE:
        return model, report
    other, other_report = make("trajectory")
    return (other, other_report) if relative_error(other_report) < relative_error(report) else (model, report)


def fit_weights(t: np.ndarray, y: np.ndarray, p: dict, kept: dict | None = None):
    """Forcing-term weights (n_bases, n) for a demo y (T, n) at times t (T,) starting at 0.

    Returns weights, basis centres and widths. ``p`` holds the checked learner params. A ``kept`` dict receives
    ``features``, the (T, n_bases) design matrix (:class:`Features`) on the phase of the uniform grid
    ``arange(T) · τ/(T−1)`` when the regression built one there (ridge on a uniformly sampled demo, trajectory
    always): the fit report's reproduction runs on that grid and reuses it instead of evaluating the bases again.
    """
    tau = float(t[-1])
    n_bases, K, alpha_s = p["n_bases"], p["K"], p["alpha_s"]
    c, h = basis_centres(n_bases, alpha_s, p["width"])
    if p["regression"] == "trajectory":            # fits positions: no derivatives of the demo
        return fit_trajectory(t, y, start_velocity(t, y), p, c, h, kept), c, h
    y0, goal = y[0], y[-1]
    yd, ydd = derivatives(t, y)
    s = np.exp(-alpha_s * t / tau)
    # what the forcing must supply: spring = τ²ÿ − K(g − y) + Dτẏ, and for pastor2009 spring/K + (g − y0) s
    # (in place: fewer temporaries)
    pastor = p["formulation"] == "pastor2009"
    k = 1.0 / K if pastor else 1.0
    target = ydd * (tau * tau * k)
    target += yd * (2.0 * math.sqrt(K) * tau * k)
    if pastor:
        target += y
        target += np.outer(s, goal - y0) - goal
    else:
        target += (y - goal) * K
    if p["regression"] == "lwr":
        # per basis i: w_i = Σ ψ_i s f / Σ ψ_i s² (Schaal & Atkeson; seed 002 eq. 8–9)
        psi = np.exp(-h * (s[:, None] - c) ** 2)
        w = (psi * s[:, None]).T @ target / ((psi * (s * s)[:, None]).sum(axis=0)[:, None] + 1e-300)
    else:
        X = Features(s, c, h)                                          # (T, B) = s ψ/Σψ
        if kept is not None and uniform_times(t):
            kept["features"] = X
        A, r = X.gram(target)
        A.flat[::n_bases + 1] += p["ridge"] * A.trace() / n_bases
        w = normal_solve(A, r)
    return w, c, h


def fit_trajectory(t: np.ndarray, y: np.ndarray, v0: np.ndarray, p: dict, c: np.ndarray, h: np.ndarray,
                   kept: dict | None = None):
    """Weights that minimise the *position* error of the reproduction (not the forcing-term error).

    The rollout is affine in the weights (a linear spring driven by X w), so the reproduction
    from the demo's own start state is ``y = y_free + R w`` with R the spring's response to
    each basis: one ``lfilter`` over the B basis channels, then one B×B solve shared by all
    joints. No second derivatives of the demo are taken, so noise and gaps in the recording
    are not amplified into the forcing term.
    """
    tau = float(t[-1])
    T = len(t)
    K, alpha_s = p["K"], p["alpha_s"]
    dt = tau / (T - 1)
    tt = np.arange(T) * dt
    s = np.exp(-alpha_s * tt / tau)
    omega = math.sqrt(K) / tau
    gain = K if p["formulation"] == "pastor2009" else 1.0
    y0, goal = y[0], y[-1]
    features_ = Features(s, c, h)
    if kept is not None:
        kept["features"] = features_
    X = features_.dense
    R, _, _ = spring_response(np.zeros(X.shape[1]), np.zeros(X.shape[1]), X * (gain / tau ** 2), omega, dt, tt)
    u_free = (-K * (goal - y0) * s[:, None] if p["formulation"] == "pastor2009" else np.zeros_like(y)) / tau ** 2
    free, _, _ = spring_response(y0 - goal, v0, u_free, omega, dt, tt)
    ref = y if uniform_times(t) else np.stack([np.interp(tt, t, y[:, j]) for j in range(y.shape[1])], axis=1)
    target = ref - goal - free
    A = R.T @ R
    A.flat[::len(c) + 1] += p["ridge"] * A.trace() / len(c)
    return normal_solve(A, R.T @ target)


def normal_solve(A: np.ndarray, r: np.ndarray) -> np.ndarray:
    """A⁻¹ r for a regression's normal matrix A (symmetric, positive semi-definite): LAPACK's Cholesky solve
    (dposv) called directly (np.linalg.solve's LU and checks took 1.7× its time at 50 bases), LU when A is not
    positive definite (ridge 0 and a basis no sample reaches)."""
    from scipy.linalg.lapack import dposv
    _, x, info = dposv(A, r)
    return x if info == 0 else np.linalg.solve(A, r)


def uniform_times(t: np.ndarray) -> bool:
    """Whether times from 0 are the uniform grid ``arange(T) · t[-1]/(T−1)`` (to 1e-9 of the duration)."""
    dt = float(t[-1]) / (len(t) - 1)
    d, tol = np.diff(t), 1e-9 * max(float(t[-1]), 1.0)
    return bool(d.max() - dt < tol and dt - d.min() < tol)          # |d − dt| < tol everywhere, in two reductions


def fit_report(model: DmpModel, demo, features: Features | None = None) -> dict:
    """Reproduction error of the model on its own demo, per joint.

    ``rmse`` and ``max_error`` are what the default plan reproduces (``plan {}``: from rest, arriving on time at
    rest with zero acceleration): a demo that starts or ends moving (or ends accelerating) is reproduced that
    much worse, and the report says so. ``spring_rmse`` and ``spring_max_error`` are the plain spring's from the
    demo's own start state — what the regression fits, and what ``arrival: asymptotic`` with the demo's start
    velocity reproduces. ``features``: the fit's design matrix on the reproduction's grid, when it kept one
    (``fit_weights``)."""
    t = demo.t - demo.t[0]
    T = len(t)
    dt = model.tau / (T - 1)
    v0 = start_velocity(t, demo.positions)   # the spring from the demo's own start state
    f = features @ model.weights if features is not None else None
    tt, y, _, _ = model.rollout(model.y0, model.goal, model.tau, dt, model.tau, v0=v0, forcing=f, positions_only=True)
    ref = demo.positions if uniform_times(t) else np.stack([np.interp(tt, t, demo.positions[:, j])
                                                            for j in range(demo.n)], axis=1)
    # the default plan starts at rest: the same linear spring less its (exact, critically damped) response to the
    # start velocity, v0 · t · exp(−ω t) — no second rollout
    omega = math.sqrt(model.K) / model.tau
    rel = tt - tt[0]
    got = np.empty((2, *y.shape))                              # the spring's reproduction, the default plan's
    got[0] = y
    np.subtract(y, np.outer(rel * np.exp(-omega * rel), v0), out=got[1])
    arrive_at_rest(tt, got[1], model.goal, model.tau)
    got -= ref
    err = np.ascontiguousarray(got.transpose(0, 2, 1))         # (2, n, T): the reductions run along rows
    rmse = np.sqrt(np.einsum("kij,kij->ki", err, err) * (1.0 / T)).tolist()
    worst = np.abs(err, out=err).max(axis=2).tolist()
    P = np.ascontiguousarray(demo.positions.T)
    return {"spring_rmse": rmse[0], "spring_max_error": worst[0], "rmse": rmse[1], "max_error": worst[1],
            "range": (P.max(axis=1) - P.min(axis=1)).tolist(), "n_bases": model.weights.shape[0],
            "samples": T, "arrival": "on_time"}


def arrive_at_rest(t: np.ndarray, y: np.ndarray, goal: np.ndarray, duration: float) -> np.ndarray:
    """The positions ``y`` of a rollout from rest on the uniform grid ``t`` with :func:`arrive_on_time`'s landing,
    positions only (its end velocity and acceleration from the positions by second-order one-sided differences:
    the report needs nothing else), in place."""
    k = int(np.argmin(np.abs(t - duration)))
    if k < 3:
        return y
    h = t[1] - t[0]
    w = int(np.searchsorted(t, t[k] * (1.0 - ARRIVAL_WINDOW) - 1e-9))
    W = t[k] - t[w]
    if W <= 0:
        return y
    # the landing's errors e0 = g − y_k, e1 = −v_k W, e2 = −a_k W² (v_k, a_k by the differences above) and the
    # quintic's coefficients c3, c4, c5 (zero value, slope and curvature at the window's start) are linear in
    # y_{k−3} … y_k and g: one (3, 5) map of those five rows, not forty small vector operations
    r, q = W / (2 * h), W * W / (h * h)
    E = np.array([[0.0, 0.0, 0.0, -1.0, 1.0], [0.0, -r, 4 * r, -3 * r, 0.0], [q, -4 * q, 5 * q, -2 * q, 0.0]])
    C = (_QUINTIC @ E) @ np.concatenate((y[k - 3:k + 1], goal[None]))             # (3, n): c3, c4, c5
    sg = (t[w:k + 1] - t[w]) * (1.0 / W)
    S = np.empty((len(sg), 3))
    np.multiply(sg * sg, sg, out=S[:, 0])
    np.multiply(S[:, 0], sg, out=S[:, 1])
    np.multiply(S[:, 1], sg, out=S[:, 2])
    y[w:k + 1] += S @ C
    y[k + 1:] = goal
    return y


@hookimpl
def register_learners(register):
    register(DmpLearner, name="dmp")
