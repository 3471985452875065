"""scipy functions imported on first use: ``motiond plugins``, ``motiond info`` and a daemon's start do not pay
scipy's ~0.3 s of imports for modules that only need it when they compute."""

from __future__ import annotations


def cho_factor(*args, **kwargs):
    from scipy.linalg import cho_factor as f
    return f(*args, **kwargs)


def cho_solve(*args, **kwargs):
    from scipy.linalg import cho_solve as f
    return f(*args, **kwargs)


def solve_triangular(*args, **kwargs):
    from scipy.linalg import solve_triangular as f
    return f(*args, **kwargs)


def eigh(*args, **kwargs):
    from scipy.linalg import eigh as f
    return f(*args, **kwargs)


def make_interp_spline(*args, **kwargs):
    from scipy.interpolate import make_interp_spline as f
    return f(*args, **kwargs)
