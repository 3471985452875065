"""A robot's collision model for one obstacle list: the geometry, its pools and the margins and pairs the
next test uses (built by the gate, read by the tube)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Setup:
    geom: object          # pin.GeometryModel with obstacles
    gdata: object         # pin.GeometryData (pair-by-pair diagnosis)
    pool: object          # broad-phase manager pool
    groups: np.ndarray    # (n_joints, n_groups) relative-motion lever arms
    pair_group: np.ndarray  # group index of each collision pair
    names: list
    margins: np.ndarray | None = None  # per-pair security margins the next _collide uses (set in a pool then)
    active: np.ndarray | None = None   # pairs the next _collide tests (activated in a pool then)
    static_gdata: object = None        # pin.GeometryData with only the static pairs active (at the margin)
    static_mask: np.ndarray | None = None
    pair_flat: np.ndarray | None = None          # (pairs,) each collision pair's index in a flat geometry map
    margins_key: bytes | None = None             # the bytes of ``margins`` (compared with a pool's)
    active_key: bytes | None = None              # the bytes of ``active``
    n_active: int = 0                            # pairs ``active``
    wide: bool = False                           # some margin of ``margins`` is over twice the gate's
    probe_gdata: object = None                    # pin.GeometryData for level 0's pair-by-pair probe
    plain_pool: object = None                     # pin.GeometryPool: tests of a few pairs (no broad phase)
    applied: dict = field(default_factory=dict)   # id(pool) -> [margins, activations set, its datas]
    listed: list = field(default_factory=list)   # every obstacle checked, in order (those out of reach: no pairs)
