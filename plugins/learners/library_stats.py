"""The motion library's statistics (seed 000 eq. 3.10, 3.14, 3.15): counts, means and scatters merged
pairwise or one demo at a time, the pooled within-label scatter, and ``add_forces`` which merges a batch of
forces into a model."""

from __future__ import annotations

import numpy as np
from daemon.lazy_scipy import cho_solve, solve_triangular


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


class Whitened:
    """Label means under a pooled covariance, whitened once: the Cholesky factor L (``cho_factor(..., lower=True)``)
    and W = L⁻¹ μᵀ, so a query's Mahalanobis distance to every label, ‖L⁻¹(f − μ_l)‖ = ‖L⁻¹f − W_l‖, costs one
    triangular solve of one right-hand side — not a solve of one per label (the kernel recogniser's 1,000-odd
    features and 20 labels: 2 ms → 0.2 ms a query)."""

    def __init__(self, means: np.ndarray, cf):
        self.means, self.cf = means, cf
        self.W = solve_triangular(cf[0], means.T, lower=True, check_finite=False)     # (m, labels)

    def scores(self, labels: list, f: np.ndarray) -> list[dict]:
        """Labels by the Mahalanobis distance of ``f`` (m,) to their means, nearest first."""
        D = solve_triangular(self.cf[0], f, lower=True, check_finite=False)[:, None] - self.W
        dist = np.sqrt(np.einsum("ml,ml->l", D, D))
        return [{"label": labels[i], "distance": float(dist[i])} for i in np.argsort(dist)]


def add_forces(model, F, norms, offsets, durations, labels, P=None, per_dof=None) -> None:
    """``model``: a :class:`~plugins.learners.motion_library.MotionLibrary` (not imported: the library imports
    this module). Merge normalised forces (and start-shifted positions P, and per-DoF normalised forces) into the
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
