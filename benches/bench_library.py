"""Motion library on the UCI character trajectories: recognition against d and observed fraction.

5-fold cross-validation on the 1000 development characters (20 letters); the
baseline is nearest neighbour on positions resampled to the same length and
shifted to start at 0. Also: build time for all 1000 demos, update time per demo.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from benches.common import row
from daemon.learning import Demo
from plugins.learners.library_forces import resample
from plugins.learners.motion_library import MotionLibraryLearner

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "uci_character_trajectories" / "characters_dev.npz"
DT = 0.005
FOLDS = 5


def load_characters(path: Path = DATA) -> list[Demo]:
    with np.load(path) as d:        # each d[key] decompresses again: read every array once
        samples, lengths, labels = d["samples"], d["lengths"], d["labels"]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    out = []
    for s, n, lab in zip(starts, lengths, labels):
        xy = np.cumsum(samples[s:s + n, :2], axis=0)
        out.append(Demo(t=np.arange(n) * DT, positions=xy, joint_names=["x", "y"], label=str(lab), id=f"uci-{s}"))
    return out


def head(demo: Demo, fraction: float) -> Demo:
    """The first ``fraction`` of a demo (by time)."""
    m = max(6, int(round((len(demo.t) - 1) * fraction)) + 1)
    return Demo(t=demo.t[:m], positions=demo.positions[:m], joint_names=demo.joint_names, label=demo.label)


def folds(n: int, k: int = FOLDS, seed: int = 0):
    perm = np.random.default_rng(seed).permutation(n)
    return np.array_split(perm, k)


def splits(parts):
    """(train, test) index arrays of each fold."""
    for k, te in enumerate(parts):
        yield np.concatenate([p for j, p in enumerate(parts) if j != k]), te


def nn_baseline(demos, parts, fraction=1.0, T=100) -> float:
    """Nearest neighbour on positions (shifted to start at 0) over the observed rows of the grid, k-fold."""
    return float(np.mean([nn_accuracy(demos, tr, te, fraction, T) for tr, te in splits(parts)]))


_GRIDS: dict = {}      # (demo id, fraction, T) -> the baseline's positions of that demo (ids are per sample)


def _grid(demo: Demo, fraction: float, T: int) -> np.ndarray:
    """The demo's first ``fraction`` resampled to its rows of a T-point grid, shifted to start at 0 (computed
    once per demo: the k folds and splits resample the same demos)."""
    key = (demo.id, fraction, T) if demo.id is not None else None
    if key in _GRIDS:
        return _GRIDS[key]
    rows = int(round(fraction * (T - 1))) + 1
    h = demo if fraction == 1.0 else head(demo, fraction)
    Y = resample(h.t, h.positions, fraction, rows)[0]
    out = (Y - Y[0]).T.ravel()
    if key is not None:
        _GRIDS[key] = out
    return out


def nn_accuracy(demos, train, test, fraction=1.0, T=100) -> float:
    """Nearest neighbour's accuracy on the demos indexed by ``test`` among those indexed by ``train``."""
    rows = int(round(fraction * (T - 1))) + 1
    P = np.stack([_grid(demos[i], 1.0, T).reshape(-1, T)[:, :rows].ravel() for i in train])
    Q = np.stack([_grid(demos[i], fraction, T) for i in test])
    dist = (Q ** 2).sum(1)[:, None] - 2 * Q @ P.T + (P ** 2).sum(1)[None]
    y = np.array([d.label for d in demos])
    return float((y[train][dist.argmin(1)] == y[test]).mean())


def ncm_accuracy(demos, train, test, fraction=1.0, T=100) -> float:
    """Nearest class mean's accuracy (each label's mean of the resampled positions, the closest one wins): the
    baseline a recogniser of statistics must beat by a clear margin."""
    rows = int(round(fraction * (T - 1))) + 1
    y = np.array([d.label for d in demos])
    P = np.stack([_grid(demos[i], 1.0, T).reshape(-1, T)[:, :rows].ravel() for i in train])
    labels = np.array(sorted(set(y[train])))
    M = np.stack([P[y[train] == lab].mean(0) for lab in labels])
    Q = np.stack([_grid(demos[i], fraction, T) for i in test])
    dist = (Q ** 2).sum(1)[:, None] - 2 * Q @ M.T + (M ** 2).sum(1)[None]
    return float((labels[dist.argmin(1)] == y[test]).mean())


def rows() -> list[dict]:
    if not DATA.exists():
        print(f"  library: skipped, {DATA} is absent", file=sys.stderr)
        return []
    demos = load_characters()
    learner = MotionLibraryLearner()
    build = math.inf
    for _ in range(3):          # the best of three: single timings on these 2-core machines swing ±50 %
        t0 = time.perf_counter()
        model, _ = learner.fit(demos, {})
        build = min(build, time.perf_counter() - t0)
    # update cost per demo: fit on 999, add the last one
    base, _ = learner.fit(demos[:-1], {})
    t0 = time.perf_counter()
    for _ in range(5):
        learner.update(base, [demos[-1]])
    per_update = (time.perf_counter() - t0) / 5
    parts = folds(len(demos))
    ds = (5, 10, 20, 30, 40)
    fractions = (0.25, 0.5, 0.75, 1.0)
    acc = {(d, f): [] for d in ds for f in fractions}
    lda = {f: [] for f in fractions}
    kern = {f: [] for f in fractions}
    arch = {(a, f): [] for a in ("independent", "independent_blocks") for f in (0.5, 1.0)}
    for tr, te in splits(parts):
        lib, _ = learner.fit([demos[i] for i in tr], {})
        for f in fractions:
            obs = [demos[i] if f >= 1 else head(demos[i], f) for i in te]
            for d in ds:
                hit = [lib.recognize(o, f, d, "eigenforces")["label"] == demos[i].label for o, i in zip(obs, te)]
                acc[(d, f)].append(np.mean(hit))
            lda[f].append(np.mean([lib.recognize(o, f, None, "positions")["label"] == demos[i].label
                                   for o, i in zip(obs, te)]))
            kern[f].append(np.mean([lib.recognize(o, f, None, "kernel")["label"] == demos[i].label
                                    for o, i in zip(obs, te)]))
            if f in (0.5, 1.0):
                for a in ("independent", "independent_blocks"):
                    view = lib.view(a)
                    arch[(a, f)].append(np.mean([view.recognize(o, f, None, "eigenforces")["label"] == demos[i].label
                                                 for o, i in zip(obs, te)]))
    nn = {f: nn_baseline(demos, parts, f) for f in fractions}
    say(f"  motion library, UCI characters ({len(demos)} demos, 20 letters, {FOLDS}-fold CV):")
    say("    d \\ observed   " + "  ".join(f"{int(f * 100):>5d}%" for f in fractions))
    for d in ds:
        say(f"    d = {d:<10d} " + "  ".join(f"{100 * np.mean(acc[(d, f)]):5.1f}%" for f in fractions))
    say("    kernel         " + "  ".join(f"{100 * np.mean(kern[f]):5.1f}%" for f in fractions)
        + "   the default: LDA on random Fourier features of the positions (statistics only)")
    say("    positions (LDA)" + "  ".join(f"{100 * np.mean(lda[f]):5.1f}%" for f in fractions)
        + "   per-label Gaussians of positions, pooled shrunk covariance (statistics only)")
    say("    baseline (NN)  " + "  ".join(f"{100 * nn[f]:5.1f}%" for f in fractions)
        + "   nearest neighbour on resampled positions (keeps all demos)")
    for a in ("independent", "independent_blocks"):
        say(f"    eigenforces, architecture {a:<18s} d = {model.d}: {100 * np.mean(arch[(a, 1.0)]):.1f}% whole, "
            f"{100 * np.mean(arch[(a, 0.5)]):.1f}% first half")
    n_dim = model.T * model.n
    D = len(model.kern["within"])
    say(f"    memory, whatever the number of demos: eigenforce and position statistics "
        f"{8 * (3 * n_dim * n_dim + 2 * model.n * model.T ** 2 + 4 * len(model.labels) * n_dim) / 1e6:.1f} MB, "
        f"kernel statistics {8 * (D * D + len(model.labels) * D) / 1e6:.1f} MB (D = {D}); nearest neighbour keeps "
        f"{len(demos)} × {n_dim} values = {8 * len(demos) * n_dim / 1e6:.1f} MB and grows with every demo")
    say(f"    build (1000 demos): {build * 1e3:.0f} ms (target < 1000); update: {per_update * 1e3:.1f} ms per demo")
    epfl_rows()
    clustering = clustering_row(demos)
    d0 = model.d
    return [row("library_build_1000_demos", build, "target 1 s", 1.0,
                accuracy_full=float(np.mean(kern[1.0])), accuracy_half=float(np.mean(kern[0.5])),
                positions_full=float(np.mean(lda[1.0])), positions_half=float(np.mean(lda[0.5])),
                eigenforces_full=float(np.mean(acc[(d0, 1.0)])), eigenforces_half=float(np.mean(acc[(d0, 0.5)])),
                nn_baseline_full=nn[1.0], nn_baseline_half=nn[0.5], d=d0),
            row("library_update_one_demo", per_update, "rebuild from 1000 demos", build), clustering]


def clustering_row(demos) -> dict:
    """A library that finds its own labels: ``learn {params: {clusters: 20}}`` on the 1000 UCI characters with
    their labels hidden, its purity against them next to k-means (the same seeding and restarts) on the
    start-shifted positions resampled to the library's grid — the same run."""
    from plugins.learners.motion_library import best_kmeans, purity
    truth = np.array([d.label for d in demos])
    k = len(set(truth))
    t0 = time.perf_counter()
    # with clusters the demos' labels are not used; the fit report scores the clusters against them
    model, fit = MotionLibraryLearner().fit(demos, {"clusters": k})
    ours = time.perf_counter() - t0
    labels = model.labels
    P = np.stack([(lambda Y: (Y - Y[0]).T.ravel())(resample(d.t, d.positions, 1.0, 100)[0]) for d in demos])
    t0 = time.perf_counter()
    _, assign = best_kmeans(P, k)
    theirs = time.perf_counter() - t0
    purity_pos = purity(assign, truth)
    say(f"    clustering without labels (k = {k}, {len(labels)} clusters found): purity {100 * fit['clustering']['purity']:.1f} % "
        f"in the first {fit['clustering']['d']} eigenforce weights vs {100 * purity_pos:.1f} % k-means on positions")
    return row("library clustering, 1000 UCI characters, labels hidden", ours,
               "k-means on resampled positions (clustering alone; motiond builds the whole library)",
               theirs, purity=fit["clustering"]["purity"], purity_kmeans_positions=purity_pos, clusters=k)


def epfl_rows() -> None:
    """The recognisers on a second, robot data set: the 86 EPFL kinesthetic 3-D paths, the 7 files as labels."""
    from benches.bench_refine import DATA as VIA
    files = sorted(VIA.parent.glob("*.mat"))
    if not files:
        print(f"  library: EPFL skipped, {VIA.parent} is absent", file=sys.stderr)
        return
    from benches.bench_refine import load_demos
    demos = [d for f in files for d in load_demos(f, label=f.stem)]
    parts = folds(len(demos))
    fractions = (0.25, 0.5, 1.0)
    methods = ("kernel", "positions", "eigenforces")
    acc = {(m, f): [] for m in methods + ("nn",) for f in fractions}
    for tr, te in splits(parts):
        lib, _ = MotionLibraryLearner().fit([demos[i] for i in tr], {})
        for f in fractions:
            obs = [demos[i] if f >= 1 else head(demos[i], f) for i in te]
            for m in methods:
                acc[(m, f)].append(np.mean([lib.recognize(o, f, None, m)["label"] == demos[i].label
                                            for o, i in zip(obs, te)]))
            acc[("nn", f)].append(nn_accuracy(demos, tr, te, f))
    say(f"  motion library, EPFL kinesthetic paths ({len(demos)} demos, {len(files)} tasks, {FOLDS}-fold CV):")
    say("    recogniser \\ observed " + "  ".join(f"{int(f * 100):>5d}%" for f in fractions))
    for m in methods + ("nn",):
        say(f"    {m:<21s}" + "  ".join(f"{100 * np.mean(acc[(m, f)]):5.1f}%" for f in fractions))


def say(text: str) -> None:
    sys.stdout.flush()
    print(text, file=sys.stderr)


if __name__ == "__main__":
    rows()
