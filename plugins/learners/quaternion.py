"""Vectorised unit-quaternion maps, ``[x, y, z, w]`` order (the wire order), shapes (..., 4).

``log`` returns the rotation vector (axis × angle, i.e. 2 × the quaternion logarithm) and
``exp`` is its inverse, so ``exp(log(q)) == ±q``.
"""

from __future__ import annotations

import numpy as np


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def log(q: np.ndarray) -> np.ndarray:
    """Rotation vector of q (angle in [0, π], the short way round)."""
    q = np.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    factor = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0 / np.maximum(q[..., 3:4], 1e-300))
    return v * factor


def unwrap_log(E: np.ndarray) -> np.ndarray:
    """A path of rotation vectors (T, 3) made continuous past π, anchored at its last row.

    ``log`` takes the short way (angle ≤ π), so a rotation of 270° reads as 90° the other way and the path
    jumps where the angle crosses π. Here each row keeps its rotation (exp is unchanged) but the angle
    may exceed π: the axis is made sign-continuous, the signed angle along it is unwrapped (period 2π)."""
    theta = np.linalg.norm(E, axis=1)
    axis = E / np.maximum(theta, 1e-300)[:, None]
    dots = np.einsum("ij,ij->i", E[1:], E[:-1])
    parity = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
    phi = parity * theta
    phi = np.unwrap(phi[::-1])[::-1]          # anchored at the end (the goal: angle 0)
    phi -= 2 * np.pi * np.round(phi[-1] / (2 * np.pi))
    return (parity * phi)[:, None] * axis


def nearest_branch(e: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Of the rotation vectors of the same rotation as ``e`` (its angle ± 2π along its axis), the one nearest ``ref``."""
    theta = float(np.linalg.norm(e))
    if theta < 1e-12:
        return e
    n = e / theta
    cands = [n * (theta + 2 * np.pi * k) for k in (-2, -1, 0, 1, 2)]
    return min(cands, key=lambda c: float(np.linalg.norm(c - ref)))


def exp(r: np.ndarray) -> np.ndarray:
    """Unit quaternion of the rotation vector r."""
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * theta
    k = np.where(theta > 1e-12, np.sin(half) / np.maximum(theta, 1e-300), 0.5 - theta * theta / 48.0)
    return np.concatenate([r * k, np.cos(half)], axis=-1)


def continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs along a path (T, 4) so that neighbours are on the same hemisphere (q and −q are one rotation)."""
    dots = np.einsum("ij,ij->i", q[1:], q[:-1])
    signs = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
    return q * signs[:, None]


def _hat_terms(phi: np.ndarray, v: np.ndarray):
    theta = np.linalg.norm(phi, axis=-1, keepdims=True)
    c1 = np.cross(phi, v)
    c2 = np.cross(phi, c1)
    return theta, c1, c2


def right_jacobian_apply(phi: np.ndarray, v: np.ndarray) -> np.ndarray:
    """J_r(φ) v for SO(3): the body angular velocity of exp(φ) moving with φ̇ = v."""
    theta, c1, c2 = _hat_terms(phi, v)
    small = theta < 1e-6
    t = np.maximum(theta, 1e-6)
    a = np.where(small, 0.5 - theta ** 2 / 24.0, (1.0 - np.cos(t)) / t ** 2)
    b = np.where(small, 1.0 / 6.0 - theta ** 2 / 120.0, (t - np.sin(t)) / t ** 3)
    return v - a * c1 + b * c2


def right_jacobian_inv_apply(phi: np.ndarray, w: np.ndarray) -> np.ndarray:
    """J_r(φ)⁻¹ w: the φ̇ that gives body angular velocity w."""
    theta, c1, c2 = _hat_terms(phi, w)
    small = theta < 1e-6
    t = np.maximum(theta, 1e-6)                       # the small branch is taken below 1e-6
    b = np.where(small, 1.0 / 12.0 + theta ** 2 / 720.0, 1.0 / t ** 2 - (1.0 + np.cos(t)) / (2.0 * t * np.sin(t)))
    return w + 0.5 * c1 + b * c2


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle [rad] between unit quaternions, elementwise over (..., 4)."""
    d = np.abs(np.einsum("...i,...i->...", a, b))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))
