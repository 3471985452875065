"""Smoothing a recorded demo at ``record/stop`` (scipy, no hand-written filters).

``smoothing`` in the stop request (all fields optional):

    {"method": "spline",      # "none" | "resample" | "spline" | "lowpass"
     "dt": 0.02,              # output step [s] (resample, spline, lowpass)
     "keep_every": null,      # spline: knot spacing in samples (default: ~0.14 s, seed 002 kept
                              #   every 7th sample at 50 Hz)
     "cutoff": 5.0,           # lowpass: Butterworth cut-off [Hz], zero-phase (sosfiltfilt)
     "order": 4,
     "trim": true,            # drop the still start and end
     "still": 0.02}           # trim: speed below which the demo is "still" [unit/s]
"""

from __future__ import annotations

import math

import numpy as np
from .lazy_scipy import make_interp_spline

from .errors import BadRequest

METHODS = ("none", "resample", "spline", "lowpass")
MAX_SAMPLES = 200_000       # samples one smoothing may produce (a plan's cap, too)
MIN_DT = 1e-6               # [s] the finest output step

DEFAULTS = {"method": "spline", "dt": 0.02, "keep_every": None, "cutoff": 5.0, "order": 4,
            "trim": True, "still": 0.02}


def options(raw: dict | str | None) -> dict:
    if raw is None:
        raw = {}
    if isinstance(raw, str):
        raw = {"method": raw}
    if not isinstance(raw, dict):
        raise BadRequest("smoothing: expected a method name or a map of options")
    unknown = sorted(set(raw) - set(DEFAULTS))
    if unknown:
        raise BadRequest(f"smoothing: unknown option(s) {unknown}; known: {sorted(DEFAULTS)}")
    o = {**DEFAULTS, **raw}
    if o["method"] not in METHODS:
        raise BadRequest(f"smoothing.method: {o['method']!r} is not one of {METHODS}")
    for k in ("dt", "cutoff", "still"):
        if not isinstance(o[k], (int, float)) or isinstance(o[k], bool) or not math.isfinite(o[k]) or o[k] <= 0:
            raise BadRequest(f"smoothing.{k}: expected a positive number")
    if o["dt"] < MIN_DT:
        raise BadRequest(f"smoothing.dt: {o['dt']:.3g} s is below the finest output step, {MIN_DT:g} s")
    if o["keep_every"] is not None and (not isinstance(o["keep_every"], int) or isinstance(o["keep_every"], bool)
                                        or not 1 <= o["keep_every"] <= 100_000):
        raise BadRequest("smoothing.keep_every: expected a positive integer")
    if not isinstance(o["order"], int) or isinstance(o["order"], bool) or not 1 <= o["order"] <= 12:
        raise BadRequest(f"smoothing.order: expected a Butterworth order, an integer from 1 to 12, got {o['order']!r}")
    if o["method"] == "none":
        o["trim"] = raw.get("trim", False)
    return o


def trim_still(t: np.ndarray, y: np.ndarray, still: float) -> tuple[int, int]:
    """First and last index of the moving part (speed above ``still``)."""
    if len(t) < 3:
        return 0, len(t) - 1
    speed = np.linalg.norm(np.gradient(y, t, axis=0), axis=1)
    moving = np.nonzero(speed > still)[0]
    if moving.size == 0:
        return 0, len(t) - 1
    return max(int(moving[0]) - 1, 0), min(int(moving[-1]) + 1, len(t) - 1)


def smooth(t: np.ndarray, y: np.ndarray, opts: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    """Smooth samples y (T, n) at times t (T,); returns new t, y and a report of what was done."""
    report = {"method": opts["method"], "samples_in": int(len(t))}
    if opts["trim"]:
        a, b = trim_still(t, y, opts["still"])
        t, y = t[a:b + 1], y[a:b + 1]
        report["trimmed"] = [a, int(report["samples_in"] - 1 - b)]
    if opts["method"] == "none" or len(t) < 4:
        report["samples_out"] = int(len(t))
        return t, y, report
    dt = float(opts["dt"])
    n_out = (t[-1] - t[0]) / dt + 1
    if n_out > MAX_SAMPLES:
        raise BadRequest(f"smoothing.dt: {dt:.3g} s over {t[-1] - t[0]:.4g} s makes {n_out:.3g} samples; at most "
                         f"{MAX_SAMPLES} (use a larger dt)")
    tu = t[0] + np.arange(int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1) * dt
    if tu[-1] < t[-1] - 1e-9:
        tu = np.append(tu, t[-1])
    if opts["method"] == "resample":
        out = make_interp_spline(t, y, k=3)(tu)
    elif opts["method"] == "spline":
        step = opts["keep_every"] or max(1, int(round(0.14 / float(np.median(np.diff(t))))))
        idx = np.unique(np.r_[np.arange(0, len(t), step), len(t) - 1])
        k = 3 if len(idx) >= 4 else 1
        out = make_interp_spline(t[idx], y[idx], k=k, bc_type="clamped" if k == 3 else None)(tu)
        report["keep_every"] = int(step)
    else:
        fs = 1.0 / dt
        if opts["cutoff"] >= fs / 2:
            raise BadRequest(f"smoothing.cutoff: {opts['cutoff']} Hz is not below the Nyquist rate {fs / 2} Hz")
        yu = make_interp_spline(t, y, k=1)(tu)
        from scipy.signal import butter, sosfiltfilt   # here: scipy.signal costs ~0.9 s to import
        sos = butter(opts["order"], opts["cutoff"], fs=fs, output="sos")
        padlen = min(3 * (2 * len(sos) + 1), len(tu) - 1)
        out = sosfiltfilt(sos, yu, axis=0, padlen=padlen)
        report["cutoff"] = opts["cutoff"]
    report["samples_out"] = int(len(tu))
    report["dt"] = dt
    return tu, out, report
