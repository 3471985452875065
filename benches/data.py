"""The shared data sets, loaded one way for every bench and test: with their real times.

The EPFL LASA 3-D kinesthetic demos (``../shared/data/epfl_kuka_3d_kinesthetic``) skip samples
here and there: a one-step jump of up to ~10 cm between consecutive rows. Taking the rows as
``arange · dt`` turns each hole into a 10 m/s jump (a bench once drew a research conclusion from
those). The files store the velocity at every row too, so each hole gets its real duration: a
step longer than 1.5 × what the stored speed covers in dt is a hole, and lasts its length over the
mean stored speed of its two ends.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
EPFL = SHARED / "epfl_kuka_3d_kinesthetic"


def retime(P: np.ndarray, V: np.ndarray, dt: float) -> np.ndarray:
    """Time stamps (T,) for positions P (T, 3) recorded every ``dt`` with holes, from the stored velocities V."""
    step = np.linalg.norm(np.diff(P, axis=0), axis=1)
    speed = 0.5 * (np.linalg.norm(V[1:], axis=1) + np.linalg.norm(V[:-1], axis=1))
    # a row farther from the last than its stored speed carries it in one dt (with half again to spare) follows
    # a hole: it gets the duration that speed needs
    hole = step > 1.5 * np.maximum(speed * dt, np.median(step))
    dts = np.where(hole, np.maximum(step / np.maximum(speed, 1e-9), dt), dt)
    return np.concatenate([[0.0], np.cumsum(dts)])


def epfl_file(path: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every demo of one EPFL .mat file as (t (T,) [s], positions (T, 3) [m], velocities (T, 3) [m/s]), re-timed
    across its holes (two files store no dt: about 0.01 s, says their SOURCE.md)."""
    import scipy.io as sio
    m = sio.loadmat(str(path))
    dt = float(m["dt"].item()) if "dt" in m else 0.01
    out = []
    for cell in m["data"]:
        P, V = cell[0][:3].T.astype(float), cell[0][3:6].T.astype(float)
        out.append((retime(P, V, dt), P, V))
    return out


def epfl_files() -> list[Path]:
    return sorted(EPFL.glob("*.mat"))
