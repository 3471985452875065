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

import numpy as np
from daemon.lazy_scipy import eigh

from daemon import hookimpl
from daemon.codec import as_array
from daemon.errors import BadRequest
from daemon.learning import Demo, Learner, Model, check_params, from_data

from .library_forces import MIN_SAMPLES, flat, forcing_term, grid_positions
from .library_generation import Generation
from .library_kernel import KernelFeatures, kernel_scale_of
from .library_recognition import Recognition
from .library_stats import add_forces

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
    "clusters": (int, None, lambda v: 2 <= v <= 200,
                 "learn without labels: the demos are clustered into this many movements by k-means on their first d "
                 "eigenforce weights (seed 000 §3.4: the library 'clusters movements'); the labels become cluster-0, "
                 "cluster-1, ... by size, and a demo's own label is not used (the fit report gives the purity "
                 "against it)"),
    "kernel_scale": (float, None, lambda v: math.isfinite(v) and v > 0,
                     "length scale of the recogniser's kernel on whole movements, in position units (default: "
                     "0.6 × the RMS distance between the first fit's demos, then kept by every update)"),
}


#: the statistics that are symmetric matrices: stored as their upper triangles (data version 2), half the bytes
SYMMETRIC = (("scatter",), ("within",), ("pos_within",), ("kern", "within"), ("dof", "scatter"), ("dof", "within"))


def _triangle(A: np.ndarray) -> np.ndarray:
    """The upper triangles (row-major, diagonal included) of a symmetric matrix or a stack of them."""
    A = np.asarray(A, float)
    m = A.shape[-1]
    i, j = np.triu_indices(m)
    return A[..., i, j]


def _square(v: np.ndarray, stack: int | None = None, field: str = "data") -> np.ndarray:
    """The symmetric matrix (or a stack of ``stack`` of them) of :func:`_triangle`'s output."""
    v = np.asarray(v, float)
    per = v.size // (stack or 1)
    m = (math.isqrt(8 * per + 1) - 1) // 2
    if m * (m + 1) // 2 != per or per * (stack or 1) != v.size:
        raise BadRequest(f"model: {field} has {v.size} values, not the upper triangle of a symmetric matrix "
                         "(data version 2 stores them so)")
    i, j = np.triu_indices(m)
    out = np.zeros(((stack or 1), m, m))
    flat = v.reshape(stack or 1, per)
    out[:, i, j] = flat
    out[:, j, i] = flat
    return out if stack else out[0]


def _map_symmetric(data: dict, fn) -> dict:
    """``data`` with ``fn(value, path)`` applied to each symmetric statistic it has (nested maps copied)."""
    out = dict(data)
    for path in SYMMETRIC:
        holder = out
        for key in path[:-1]:
            if holder.get(key) is None:
                holder = None
                break
            holder[key] = dict(holder[key])
            holder = holder[key]
        if holder is not None and holder.get(path[-1]) is not None:
            holder[path[-1]] = fn(holder[path[-1]], path)
    return out


def pack_symmetric(data: dict) -> dict:
    """Model data with its symmetric statistics as upper triangles (what is stored and exported)."""
    return _map_symmetric({**data, "version": 2}, lambda v, path: _triangle(v))


def unpack_symmetric(data: dict, n: int) -> dict:
    """Inverse of :func:`pack_symmetric` (``n``: the library's DoFs, for the per-DoF stacks)."""
    return _map_symmetric(data, lambda v, path: _square(v, n if path[0] == "dof" else None, ".".join(path)))


class MotionLibrary(Recognition, Generation, Model):
    start_shifted = True    # movements are relative to their start: a plan without start starts where the robot is
    learner = "motion_library"
    version = 2             # 2: symmetric statistics stored as triangles (1: full matrices, still read)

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
        return pack_symmetric(self.full_data())

    def full_data(self) -> dict:
        """The plain data with every matrix whole (what :meth:`to_data` packs)."""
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
        data = self.full_data()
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
        data = self.full_data()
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


CLUSTER_RESTARTS = 10


def best_kmeans(Z: np.ndarray, k: int) -> tuple[float, np.ndarray]:
    """(inertia, assignment) of the best of CLUSTER_RESTARTS seeded k-means++ runs on the rows of Z."""
    from scipy.cluster.vq import kmeans2
    best = None
    for seed in range(CLUSTER_RESTARTS):
        centres, assign = kmeans2(Z, k, minit="++", seed=seed)
        inertia = float(((Z - centres[assign]) ** 2).sum())
        if best is None or inertia < best[0]:
            best = (inertia, assign)
    return best


def purity(assign, truth) -> float:
    """The share of items whose cluster's most common true label is theirs."""
    assign, truth = np.asarray(assign), np.asarray(truth)
    return sum(int(np.unique(truth[assign == c], return_counts=True)[1].max()) for c in set(assign.tolist())) \
        / len(assign)


def cluster_labels(F: np.ndarray, k: int, d: int, truth: list) -> tuple[list[str], dict]:
    """Labels for unlabelled demos: k-means (k-means++ seeding, the best of CLUSTER_RESTARTS seeded runs by
    inertia) on the demos' first d eigenforce weights w = Vᵀ(f − μ) of their own library, clusters named
    ``cluster-<i>`` by decreasing size. The report: each cluster's size, and the purity against ``truth`` (the
    demos' own labels, which the clustering does not see) where every demo has one."""
    if k > len(F):
        raise BadRequest(f"params.clusters: {k} clusters of {len(F)} demos")
    R = F - F.mean(axis=0)
    U, S, _ = np.linalg.svd(R, full_matrices=False)
    W = U[:, :d] * S[:d]
    best = best_kmeans(W, k)
    assign = best[1]
    order = np.argsort(-np.bincount(assign, minlength=k), kind="stable")
    rank = np.empty(k, dtype=int)
    rank[order] = np.arange(k)
    labels = [f"cluster-{rank[a]}" for a in assign]
    report = {"clusters": k, "d": int(W.shape[1]), "sizes": np.bincount(rank[assign], minlength=k).tolist(),
              "inertia": best[0]}
    if all(t is not None for t in truth):
        report["purity"] = purity(labels, truth)
    return labels, report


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
        labels, clustering = [d.label for d in demos], None
        if p["clusters"]:
            labels, clustering = cluster_labels(F, p["clusters"], p["d"], [d.label for d in demos])
        add_forces(model, F, norms, offsets, durations, labels, P, per_dof)
        report = self.report(model, F, time.perf_counter() - t0, est["residual"])
        if clustering is not None:
            report["clustering"] = clustering
        return model, report

    def update(self, model: MotionLibrary, demos: list[Demo]) -> dict:
        """Add demos to a library in place (eq. 3.14/3.15); returns the fit report."""
        t0 = time.perf_counter()
        est: dict = {}
        F, norms, offsets, durations, P, per_dof = self.forces(demos, model.joint_names, model.T, model.K, est)
        labels = [d.label for d in demos]
        if model.params.get("clusters"):        # a clustered library: a new demo joins the cluster it is recognised as
            labels = [model.recognize(d)["label"] for d in demos]
        add_forces(model, F, norms, offsets, durations, labels, P, per_dof)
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
        data = dict(data)
        version = data.get("version", 1)
        if version == 2:
            data = unpack_symmetric(data, len(data.get("joint_names") or []))
        elif version == 1:                   # full matrices: read as they are
            data["version"] = 2
        return from_data(MotionLibrary, data, self.name)


@hookimpl
def register_learners(register):
    register(MotionLibraryLearner, name="motion_library")
