"""Recognition (seed 000 eq. 3.12, §3.4.1) as a part of ``MotionLibrary``: from positions by the kernel
discriminant (the default) or LDA on positions, from forces in the eigenforce space per library, and the goal of
a partial movement."""

from __future__ import annotations

import math

import numpy as np
from daemon.lazy_scipy import cho_factor, cho_solve

from daemon.errors import BadRequest
from daemon.learning import Demo

from .library_forces import MIN_SAMPLES, flat, grid_positions, resample
from .library_kernel import KERNEL_SHRINK
from .library_stats import Whitened, mahalanobis_scores, shrunk


class Recognition:
    """Mixed into ``MotionLibrary``: recognise a whole or partial movement."""

    # ---- recognition from positions (the default) ----
    SHRINK = 0.1     # pooled covariance shrunk towards its mean variance: (1 − α) S + α s̄ I

    CACHED = 48      # factorisations kept per model (one per observed row count and kind; the oldest goes first)

    def _cached(self, key, build):
        """The value cached under ``key``, built by ``build()`` when absent (the value built is returned, even
        if another request's recognition evicts it at once). At most CACHED entries: a client asking for every
        fraction cannot grow a model by (T·n)² floats a row count (a 7-DoF library on 100 rows: 4 MB each)."""
        value = self._pos.get(key)
        if value is None:
            value = build()
            while len(self._pos) >= self.CACHED:
                try:
                    self._pos.pop(next(iter(self._pos)))
                except (RuntimeError, KeyError, StopIteration):      # another request's recognition changed it
                    break
            self._pos[key] = value
        return value

    def _within_dof(self) -> float:
        """Degrees of freedom of the pooled within-label scatters: demos − labels (at least 1)."""
        return max(float(self.label_count.sum()) - len(self.labels), 1.0)

    def _pos_stats(self, rows: int) -> Whitened:
        """The label means on observed rows 1..rows−1 of each DoF (row 0 is 0 after the shift), whitened under
        the shrunk pooled within-label covariance there."""
        def build():
            idx = self.rows(list(range(self.n)), np.arange(1, rows))
            S = shrunk(self.pos_within[np.ix_(idx, idx)] / self._within_dof(), self.SHRINK)
            return Whitened(self.pos_mean[:, idx], cho_factor(S, lower=True))
        return self._cached(rows, build)

    def observed_positions(self, demo: Demo, fraction: float) -> tuple[np.ndarray, int, np.ndarray]:
        """The observed demo on the library's own grid rows u = r/(T−1) ≤ fraction (start-shifted, row 0
        dropped), how many rows that is, and the start."""
        if demo.positions.shape[1] != self.n:
            raise BadRequest(f"demo: {demo.positions.shape[1]} columns, the library has {self.n} DoFs "
                             f"{self.joint_names}")
        rows = int(math.floor(fraction * (self.T - 1) + 1e-9)) + 1
        if rows < 3:
            raise BadRequest(f"fraction: {fraction} covers fewer than 3 of the library's {self.T} samples")
        Y = grid_positions(demo.t, demo.positions, fraction, rows, self.T)
        return flat(Y[1:] - Y[0]), rows, Y[0]

    def recognize_per_dof(self, demo: Demo, fraction: float, d: int) -> list[dict]:
        """The seed's independent architecture: each DoF's own library scores its column; the distances add
        in quadrature (the DoFs taken as independent)."""
        total = np.zeros(len(self.labels))
        for j in range(self.n):
            col = Demo(t=demo.t, positions=demo.positions[:, j:j + 1], joint_names=[self.joint_names[j]])
            rec = self.dof_library(j).recognize(col, fraction, d, "eigenforces")
            for sc in rec["scores"]:
                total[self.labels.index(sc["label"])] += sc["distance"] ** 2
        return [{"label": self.labels[i], "distance": float(math.sqrt(total[i]))} for i in np.argsort(total)]

    def _kern_stats(self, k: int) -> Whitened:
        """The label means of the first k features, whitened under their shrunk pooled covariance."""
        def build():
            S = shrunk(self.kern["within"][:k, :k] / self._within_dof(), KERNEL_SHRINK)
            return Whitened(self.kern["mean"][:, :k], cho_factor(S, lower=True))
        return self._cached(("kernel", k), build)

    def recognize_kernel(self, seen) -> list[dict] | None:
        """Scores from the random Fourier features of the observed positions ``seen`` (observed_positions'
        result): a kernel discriminant, a Gaussian per label with a pooled shrunk covariance; None when the
        observed rows cover no feature level."""
        obs, rows, _ = seen
        k = self.features.count(rows)
        if k == 0:
            return None
        X = np.hstack([np.zeros((self.n, 1)), obs.reshape(self.n, rows - 1)]).reshape(1, -1)
        return self._kern_stats(k).scores(self.labels, self.features(X, rows)[0])

    def recognize_positions(self, seen) -> list[dict]:
        """Scores from the observed positions ``seen``: a Gaussian per label with a pooled, shrunk covariance
        (LDA) on the observed part of normalised time. Statistics only: memory O((T·n)²), independent of the
        demos."""
        obs, rows, _ = seen
        return self._pos_stats(rows).scores(self.labels, obs)

    def goal_estimate(self, seen, label: str) -> tuple[np.ndarray, np.ndarray]:
        """The goal of a partial movement (``seen``: observed_positions' result) and its standard deviation: the
        last grid row conditioned on the observed rows under ``label``'s Gaussian of start-shifted positions
        (the mean with a ridge of 1e-9 · s̄, the spread under the shrunk covariance)."""
        obs, rows, y0 = seen
        i = self.labels.index(label)
        o, g, cf, Sgo, std = self._goal_stats(rows)
        return y0 + self.pos_mean[i, g] + Sgo @ cho_solve(cf, obs - self.pos_mean[i, o]), std

    def _goal_stats(self, rows: int):
        """What goal_estimate needs of the observed rows 1..rows−1, whatever the query: the rows, the factor of
        their covariance (with its ridge), the goal's covariance with them and the goal's spread (factored once
        per row count: two factorisations a query were most of a half movement's recognition)."""
        def build():
            o = self.rows(list(range(self.n)), np.arange(1, rows))
            g = self.rows(list(range(self.n)), np.array([self.T - 1]))
            S = self.pos_within / self._within_dof()
            Soo = S[np.ix_(o, o)]
            ridge = 1e-9 * max(float(np.trace(Soo)) / max(len(o), 1), 1e-18)
            cf = cho_factor(Soo + ridge * np.eye(len(o)), lower=True)
            # the spread: under the shrunk covariance (as recognition uses), which also carries the variance the
            # few demos leave out (the unshrunk one has rank N − labels and would claim certainty)
            Sh = shrunk(S, self.SHRINK)
            Sho = Sh[np.ix_(g, o)]
            cov = Sh[np.ix_(g, g)] - Sho @ cho_solve(cho_factor(Sh[np.ix_(o, o)], lower=True), Sho.T)
            return o, g, cf, S[np.ix_(g, o)], np.sqrt(np.maximum(np.diag(cov), 0.0))
        return self._cached(("goal", rows), build)

    # ---- recognition ----
    def observe(self, demo: Demo, fraction: float):
        """The observed force rows: (b, selection operator rows, y0, ẏ0, ÿ0, duration of the whole)."""
        if demo.positions.shape[1] != self.n:
            raise BadRequest(f"demo: {demo.positions.shape[1]} columns, the library has {self.n} DoFs "
                             f"{self.joint_names}")
        if demo.joint_names and demo.joint_names != self.joint_names:
            raise BadRequest(f"demo.joint_names: {demo.joint_names} differ from the library's {self.joint_names}")
        if len(demo.t) < MIN_SAMPLES:
            raise BadRequest(f"demo: needs at least {MIN_SAMPLES} samples, got {len(demo.t)}")
        rows = int(round(fraction * (self.T - 1))) + 1
        if rows < 3:
            raise BadRequest(f"fraction: {fraction} covers fewer than 3 of the library's {self.T} samples")
        Y, Yd, Ydd = resample(demo.t, demo.positions, fraction, rows)
        Dg = 2.0 * math.sqrt(self.K)
        idx = self.rows(list(range(self.n)), np.arange(rows))
        b = Ydd + Dg * Yd + self.K * Y
        tau = demo.duration / fraction
        if fraction >= 1.0:
            f = b - self.K * Y[-1]
            return flat(f), None, Y[0], Yd[0] / tau, Ydd[0] / tau ** 2, tau, np.linalg.norm(f)
        # goal unknown: relative to the first row (exact, goal-free). The operator M taking a whole force to
        # these rows is "row s minus row f" (f: the first row of the same DoF); kept as the two index lists.
        rel = flat(b - b[0])
        keep = np.tile(np.arange(rows) != 0, self.n)
        first = np.repeat(np.arange(self.n) * self.T, rows)
        return rel[keep], (idx[keep], first[keep]), Y[0], Yd[0] / tau, Ydd[0] / tau ** 2, tau, None

    def recognize(self, demo: Demo, fraction: float = 1.0, d: int | None = None, method: str | None = None) -> dict:
        """Label scores, the weights and the completed normalised force of a (partial) demo.

        ``method``: ``kernel`` (the default when the library has its statistics: a kernel discriminant on
        random Fourier features of the start-shifted positions), ``positions`` (LDA on those positions; the
        default of libraries without kernel statistics, and what ``kernel`` falls back to when too little of
        the movement is observed) or ``eigenforces`` (the seed's: the Mahalanobis distance of the force's
        weights on the first d eigenforces). A partial demo also gets its goal estimate and std."""
        if method not in (None, "kernel", "positions", "eigenforces"):
            raise BadRequest(f"method: {method!r} is not one of kernel, positions, eigenforces")
        if method in ("kernel", "positions") and self.pos_mean is None:
            raise BadRequest("method: this library has no position statistics (learn it again to get them)")
        if method == "kernel" and self.kern is None:
            raise BadRequest("method: this library has no kernel statistics (it was learnt before they existed or "
                             "with kernel_features 0; learn it again, or use positions)")
        use_positions = method != "eigenforces" and self.pos_mean is not None and bool(self.labels)
        use_kernel = use_positions and method != "positions" and self.kern is not None
        d = self.checked_d(d)
        b, M, y0, v0, a0, tau, norm = self.observe(demo, fraction)
        Sig, means = self.label_model(d)
        if M is None:
            c = 1.0 / max(norm, 1e-300)
            obs, S, Mmeans = c * b, Sig, means
        else:
            sel, first = M
            ix = np.ix_
            # the expected energy of the library in these rows sets the unknown norm
            second = self.scatter / max(self.N, 1) + np.outer(self.mean, self.mean)
            share = math.sqrt(max(float(np.sum(second[sel, sel] - 2 * second[sel, first] + second[first, first])),
                                  1e-300))
            c = share / max(float(np.linalg.norm(b)), 1e-300)
            obs = c * b
            S = Sig[ix(sel, sel)] - Sig[ix(sel, first)] - Sig[ix(first, sel)] + Sig[ix(first, first)]
            Mmeans = means[:, sel] - means[:, first]
        cf = cho_factor(S + 1e-12 * np.trace(S) / len(S) * np.eye(len(S)), lower=True)
        scores = []
        seen = self.observed_positions(demo, fraction) if use_positions else None
        if self.labels:
            scores = self.recognize_kernel(seen) if use_kernel else None
            use_kernel = scores is not None
            if scores is None and use_positions:
                scores = self.recognize_positions(seen)
            elif scores is None and self.architecture == "independent" and self.dof is not None:
                scores = self.recognize_per_dof(demo, fraction, d)
            elif scores is None:
                scores = mahalanobis_scores(self.labels, obs[None, :] - Mmeans, cf)
            prior = means[self.labels.index(scores[0]["label"])]
        else:
            prior = self.mean
        if M is None:
            fhat = obs
        else:
            # the most plausible whole force: the conditional mean given the observed rows
            fhat = prior + (Sig[:, sel] - Sig[:, first]) @ cho_solve(cf, obs - (prior[sel] - prior[first]))
        out = {"label": scores[0]["label"] if scores else None, "scores": scores,
               "weights": self.weights_of(fhat, d), "force": fhat, "scale": c,
               "y0": y0, "v0": v0, "a0": a0, "tau": tau,
               "method": "kernel" if use_kernel else "positions" if use_positions else "eigenforces"}
        if use_positions and fraction < 1.0:
            out["goal"], out["goal_std"] = self.goal_estimate(seen, out["label"])
        return out
