"""The certified tube: how far the measured robot may be from a checked trajectory and still keep margin/2
from everything (the executed-motion guarantee the watch reads). A part of the gate: it tests with the
gate's collision setups."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..handoff import checkpoint
from .constants import MARGIN_STEP, MAX_TUBE, PROBE_PAIRS, SPAN_FINEST, SPAN_MIN, SPAN_REACH, TUBE_LEVELS
from .interpolation import curve_samples, followed_motion
from .setup import Setup


class TubeCertifier:
    """:class:`~daemon.safety.gate.Gate`'s tube methods (they use its setups, margins and pools)."""

    def tube(self, names: list[str], t: np.ndarray, X: np.ndarray, velocities=None, obstacles: list | None = None,
             extras=TUBE_LEVELS, moving_start: bool = False, spans: bool = True) -> dict:
        """How far the measured robot may be from a trajectory that passed :meth:`check` and still keep
        ``margin / 2`` from everything: the executed-motion guarantee.

        The followed curve is sampled densely (adjacent samples at most margin/4 of relative motion
        apart for every pair) and each sample is tested at a uniform margin of margin/2 + e, from the
        largest e of (0, *extras) down; at the largest, spans of samples are certified by one test inside
        each (the check's level 0, the straight-line motion between neighbours bounding their relative
        motion), so free space costs a test per span, not per sample. ``extra[i]`` is the largest e sample
        i passed (0 for every sample of a certified path: its clearance is ≥ margin/2). A configuration q is certified by sample i when,
        for every group g of collision pairs, Σ_j L_jg |q_j − x_ij| ≤ extra[i] (for pairs the
        trajectory never moves, ``static_allow``: their distance at the first point − margin/2): each
        pair then moves relative to itself by at most that much, so its clearance stays ≥ margin/2.
        A robot exactly on the curve is within margin/8 of a sample. ``moving_start``: the trajectory is the
        rest of a running one (a retarget's remainder), so the robot leaves its first point at that point's
        velocity, not at rest. ``spans=False`` tests every sample on its own from the widest level down (a few
        batched calls when the levels are few: a short stretch, e.g. the first of a retarget's remainder).
        Returns ``{t (N,), X (N, k), groups (k, G), extra (N,), static (G,), static_allow (G,), allow (N, G),
        half_margin}``, ``allow[i, g]`` what group g may move from sample i (``static_allow[g]`` for a static
        group, else ``extra[i]``)."""
        with self._lock:
            r = self.robot
            X = r.unwrap(names, np.asarray(X, dtype=float))
            t = np.asarray(t, dtype=float)
            V = None if velocities is None else np.asarray(velocities, dtype=float)
            S = followed_motion(t, X, V)[0]
            s = self.setup(list(obstacles or []))
            m = self.margin
            cols = self._joint_arrays(r.columns(names))[0]
            groups = s.groups[cols]
            if X.shape[0] < 2:
                td, Xd = t.copy(), X.copy()
                static = np.ones(groups.shape[1], dtype=bool)
            else:
                bound = S @ groups
                static = bound.max(axis=0) == 0
                step = m / 4
                n_sub = np.maximum(np.ceil(bound.max(axis=1) / step), 1)
                if n_sub.sum() > MAX_TUBE:
                    n_sub = np.maximum(np.ceil(n_sub * MAX_TUBE / n_sub.sum()), 1)
                if V is not None and not moving_start:  # the robot leaves the first point at rest (as check())
                    V = V.copy()
                    V[0] = 0.0
                Xd, seg, lam = curve_samples(t, X, V, np.arange(len(n_sub)), n_sub, first=0)
                td = np.concatenate([t[seg] + lam * (t[seg + 1] - t[seg]), t[-1:]])
                Xd = np.vstack([Xd, X[-1:]])
            Q = r.to_q_columns(names, Xd)
            # pairs the trajectory never moves: their own distance, once (what the deviation may use of it)
            static_allow = np.full(groups.shape[1], np.inf)
            pairs = np.nonzero(static[s.pair_group])[0]
            if pairs.size:
                pin.updateGeometryPlacements(r.model, r.data, s.geom, s.gdata, Q[:, 0])
                for k in pairs.tolist():
                    dist = pin.computeDistance(s.geom, s.gdata, k).min_distance
                    g = s.pair_group[k]
                    static_allow[g] = min(static_allow[g], max(dist - 0.5 * m, 0.0))
            N = Xd.shape[0]
            extra = np.zeros(N)
            pending = np.ones(N, dtype=bool)
            Sd = np.abs(np.diff(Xd, axis=0))  # the straight-line motion between neighbours bounds theirs
            # from the widest level down, span by span (the check's level 0 on the samples): a span that passes
            # at margin/2 + e + R certifies all its samples at e with one test, so free space costs a test per
            # span at the widest level; the samples no span certified are then tested one by one, from the
            # widest level down, and the others climb on their own (below)
            for e in sorted(extras, reverse=True):
                if not spans or not pending.any() or N <= SPAN_MIN:
                    break
                between = pending[:-1] | pending[1:]   # spans may take in certified samples: they keep theirs
                left, _ = self._spans(s, Q, Sd, groups, 0.5 * m + e, ~static, between)
                closed = between.copy()
                closed[left] = False
                cert = np.zeros(N, dtype=bool)
                cert[:-1] |= closed
                cert[1:] |= closed
                cert &= pending
                extra[cert] = e
                pending &= ~cert
            self._set_active(s, ~static[s.pair_group])
            # a span's R takes a little of its samples' clearance: each sample a span certified climbs on its
            # own, one level up at a time until one fails — so every sample ends at the widest level it
            # passes alone (what testing each sample at every level gave), at one or two tests per sample
            climbing = ~pending
            for e in sorted(extras):
                cand = np.nonzero(climbing & (extra < e))[0]
                if cand.size == 0:
                    continue
                ok = self._free_at(s, Q, cand, 0.5 * m + e)
                extra[cand[ok]] = e
                climbing[cand[~ok]] = False
            rest = np.nonzero(pending)[0]
            for e in sorted(extras, reverse=True):
                if rest.size == 0:
                    break
                ok = self._free_at(s, Q, rest, 0.5 * m + e)
                extra[rest[ok]] = e
                rest = rest[~ok]
            static_allow = np.where(static, static_allow, 0.0)
            return {"t": td, "X": Xd, "groups": groups, "extra": extra, "static": static, "static_allow": static_allow,
                    "allow": np.where(static[None, :], static_allow[None, :], extra[:, None]), "half_margin": 0.5 * m}

    def _spans(self, s: Setup, Q: np.ndarray, S: np.ndarray, G: np.ndarray, m: float,
               moving: np.ndarray, open_: np.ndarray | None = None) -> tuple[np.ndarray, int]:
        """Level 0 (module docstring): certify spans of segments by one test inside each.

        A span [a, b] of segments is tested at a point c inside it with each pair's margin inflated to m + R,
        R the pair group's largest relative motion from c to anywhere on the followed curve in the span (the
        cumulative segment bounds from c back to a and on to b; the largest over the spans tested together,
        rounded up to MARGIN_STEP). A pass certifies clearance ≥ m on the whole curve of the span. Spans are
        cut where the cumulative motion W (the largest group's, summed over segments) crosses a multiple of
        2ρ, for ρ = SPAN_REACH, SPAN_REACH/2, … down to SPAN_FINEST: each ρ halves the last one's uncertified
        spans (the cuts nest), so a test costs one configuration per span still open. Spans of fewer than
        SPAN_MIN segments are left to level 1.

        Groups that are close all along (a wrist next to its forearm) would fail every span for everyone: the
        first level's middle span is probed pair by pair (before its first test when there are few pairs,
        else after a first level that mostly failed); the slow groups colliding there are split off and
        certified on their own spans (cut by their own, smaller motion) with only their pairs active, and the
        others start at the level their motion fits the gap they had. ``moving`` are the groups to certify, ``open_`` (T-1,) the segments to (default: all). Returns
        the segments no span certified (level 1 tests them with every pair) and the number of configurations
        tested."""
        T = Q.shape[1]
        start = np.ones(T - 1, dtype=bool) if open_ is None else open_.copy()
        if T <= SPAN_MIN or not moving.any():
            return np.nonzero(start)[0], 0
        CS = np.vstack([np.zeros((1, S.shape[1])), np.cumsum(S, axis=0)])  # cumulative joint motion (T, k)
        still = np.zeros(T - 1, dtype=bool)
        jobs = [(moving, start, SPAN_REACH)]
        tested, probe = 0, True
        while jobs:
            cls, open_, rho = jobs.pop()
            open_, n, split = self._span_pass(s, Q, CS, G, m, cls, open_, rho, probe)
            tested += n
            if split is not None:
                probe = False
                jobs.append(split)
            still |= open_
        return np.nonzero(still)[0], tested

    def _span_pass(self, s: Setup, Q, CS, G, m: float, cls: np.ndarray, open_: np.ndarray, rho: float,
                   probe: bool):
        """The coarse-to-fine span tests of :meth:`_spans` for the groups ``cls`` (a mask) on the segments ``open_``,
        from span reach ``rho`` down. With ``probe``, the first level's middle span is first tested pair by
        pair: the groups failing there are split off. Returns the segments left open, the configurations
        tested and, when groups were split off, (those groups, the segments open when they were, the reach
        to start them at: where R, about 2ρ, fits in the clearance they had there)."""
        T = Q.shape[1]
        split, tested, W_of = None, 0, None
        while rho >= SPAN_FINEST * (1 - 1e-9) and open_.any():
            checkpoint()
            if W_of is not cls:           # per class: its motion, cumulative, and its pairs
                Gc = G[:, cls]
                W = CS @ Gc.max(axis=1)   # bounds the motion of every group of the class: cuts spans
                CG = CS @ Gc              # each group's cumulative motion (T, groups of the class)
                W_of, n_cls, act = cls, int(cls.sum()), cls[s.pair_group]
                self._set_active(s, act)
            level = np.floor(W * (0.5 / rho))
            cuts = (level[1:] != level[:-1]).nonzero()[0] + 1          # the first point past each multiple
            lo = np.concatenate(([0], cuts))
            hi = np.concatenate((cuts, [T - 1]))
            keep = (hi - lo >= SPAN_MIN) & open_[np.minimum(lo, T - 2)]
            lo, hi = lo[keep], hi[keep]
            if lo.size == 0:
                rho *= 0.5
                continue
            c = np.minimum(np.maximum(np.searchsorted(W, 0.5 * (W[lo] + W[hi])), lo + 1), hi - 1)
            Cc = CG[c]
            R = np.maximum(Cc - CG[lo], CG[hi] - Cc).max(axis=0)   # (groups of the class,)
            mu = np.zeros(G.shape[1])
            mu[cls] = np.ceil((m + R) / MARGIN_STEP) * MARGIN_STEP
            self._set_margins(s, mu[s.pair_group])
            # the probe (module docstring): before the first test when it is cheap (few pairs), else only
            # after a first level that mostly failed
            done = False
            if probe and n_cls > 1 and int(act.sum()) > PROBE_PAIRS:
                passed = self._certify(s, Q, lo, hi, c, open_)
                tested += lo.size
                done, probe = True, 2 * passed < lo.size
            if probe and n_cls > 1:
                probe = False
                gap = self._group_gaps(s, Q[:, c[lo.size // 2]])
                tested += 1
                # slow groups that fail anyway are close all along: they would drag the fast ones down to
                # spans of their own scale (the fast ones that fail are resolved by the same halvings)
                slow = mu - m < 0.5 * float((mu[cls] - m).max())
                close = cls & np.isfinite(gap) & slow
                if close.any() and (cls & ~close).any():
                    # their reach: what fits the gap with room for the margins' rounding up (without it, a
                    # ±1 cm change of the panda gesture tipped one in six checks over: a level failing 56 of 90)
                    reach = 0.5 * (float(gap[close].min()) - m - 0.5 * MARGIN_STEP)
                    split = (close, open_.copy(), max(reach, SPAN_FINEST))
                    cls = cls & ~close
                # the others that fail here start at the level where their motion fits the gap they had (R
                # shrinks about in proportion to ρ): the levels above it would fail wholesale
                hit = cls & np.isfinite(gap)
                if hit.any():
                    fits = float(np.min(np.maximum(gap[hit] - m, 0.0) / np.maximum(mu[hit] - m, 1e-12)))
                    rho = max(rho * min(fits, 1.0), SPAN_FINEST)
                if close.any() or hit.any():
                    continue                  # this level again (or a finer one), as decided
            probe = False
            if not done:
                self._certify(s, Q, lo, hi, c, open_)
                tested += lo.size
            rho *= 0.5
        return open_, tested, split

    def _certify(self, s: Setup, Q, lo, hi, c, open_) -> int:
        """Test the spans [lo, hi] at their points c under the pool's margins; close (in ``open_``, in place)
        the segments of those that pass. Returns how many passed."""
        bad = self._collide(s, np.ascontiguousarray(Q[:, c]))
        if bad.size == lo.size:
            return 0
        ok = np.ones(lo.size, dtype=bool)
        ok[bad] = False
        edge = np.zeros(Q.shape[1], dtype=np.int64)
        edge[lo[ok]] += 1                     # spans do not overlap: each index once per array
        edge[hi[ok]] -= 1
        open_ &= np.cumsum(edge[:-1]) == 0
        return int(ok.sum())

    def _group_gaps(self, s: Setup, q: np.ndarray) -> np.ndarray:
        """Each group's smallest distance at q among its pairs found colliding under the pool's current margins
        and activations (inf for the groups with none), pair by pair on a geometry data of the gate's own."""
        if s.probe_gdata is None:
            s.probe_gdata = pin.GeometryData(s.geom)
        gd = s.probe_gdata
        gd.setSecurityMargins(s.geom, self._table(s, s.margins), True, True)
        gd.setActiveCollisionPairs(s.geom, self._table(s, s.active), True)
        r = self.robot
        checkpoint()
        pin.computeCollisions(r.model, r.data, s.geom, gd, q, False)
        res = gd.collisionResults
        gap = np.full(s.groups.shape[1], np.inf)
        for k in np.nonzero(s.active)[0].tolist():
            if res[k].isCollision():
                checkpoint()                         # a distance is a GJK/EPA run, the GIL held
                g = s.pair_group[k]
                gap[g] = min(gap[g], pin.computeDistance(s.geom, gd, k).min_distance)
        return gap

    def _free_at(self, s: Setup, Q: np.ndarray, idx: np.ndarray, margin: float) -> np.ndarray:
        """Whether each configuration ``Q[:, idx]`` is free at a uniform ``margin`` (the pool's active pairs)."""
        self._set_margins(s, np.full(len(s.pair_group), margin))
        ok = np.ones(idx.size, dtype=bool)
        ok[self._collide(s, Q[:, idx])] = False
        return ok
