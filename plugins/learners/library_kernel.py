"""The default recogniser's features: random Fourier features of the start-shifted positions on the grid,
in levels that each see only a prefix of it (a partial movement is scored on the levels it covers)."""

from __future__ import annotations

import math

import numpy as np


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
