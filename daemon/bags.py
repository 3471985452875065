"""Demonstrations from ROS bags: rosbag2 (a folder of sqlite3 or mcap storage, or a lone ``.mcap`` / ``.db3``)
and ROS 1 ``.bag`` files, read with ``rosbags`` (the only module that imports it; no ROS install needed).

    motiond demos add run.mcap --topic /joint_states --robot panda --split --label reach

A ``sensor_msgs/JointState`` topic becomes joint columns sampled at the times of its fullest messages (those
naming the most joints: an arm's broadcaster); each joint takes the value of the last message that named it (an
arm and a gripper published apart are joined), from the first moment every joint is known. Times
are the messages' header stamps, the bag's receive time where a stamp is 0, made relative to the first sample;
samples out of time order are dropped. ``split`` cuts one recording into one demo per movement at the arm's rests.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
REST_SPEED = 0.02      # [rad/s] the arm is at rest below this (every joint) ...
REST_S = 0.3           # [s] ... for at least this long: a cut between two movements
KEEP_REST_S = 0.1      # [s] of the rest kept on each side of a movement
MIN_MOVE_S = 0.3       # [s] shorter movements are dropped (a twitch)
MIN_MOVE_RAD = 0.02    # [rad] and so are movements that travel less than this


class BagError(ValueError):
    """A bag that cannot be read as asked: the message names the file and what is wrong."""


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` is a bag: a rosbag2 folder (with ``metadata.yaml``) or a .bag / .mcap / .db3 file."""
    p = Path(path)
    return (p.is_dir() and (p / "metadata.yaml").exists()) or p.suffix.lower() in BAG_SUFFIXES


@dataclass
class JointRecording:
    """A joint-state topic of a bag: times t (T,) [s] from its first sample, joint names, positions (T, n)."""
    t: np.ndarray
    names: list[str]
    positions: np.ndarray
    messages: int            # JointState messages read
    dropped: int             # samples dropped (out of time order, or before every joint was known)


def _reader(p: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    return AnyReader([p], default_typestore=get_typestore(Stores.ROS2_JAZZY))


def topics(path: str | Path) -> dict[str, str]:
    """topic → message type of every connection in the bag."""
    with _reader(Path(path)) as r:
        return {c.topic: c.msgtype for c in r.connections}


def read_joint_states(path: str | Path, topic: str = "/joint_states", start: float | None = None,
                      end: float | None = None) -> JointRecording:
    """The JointState messages of ``topic`` between ``start`` and ``end`` [s from the bag's first message on the
    topic] as joint columns (module docstring)."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: no such file or folder")
    try:
        reader = _reader(p)
        reader.open()
    except Exception as e:  # noqa: BLE001 - rosbags raises its own errors for foreign or broken files
        raise BagError(f"{p}: not a readable bag ({type(e).__name__}: {e})") from None
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            known = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
            raise BagError(f"{p}: no topic {topic!r}; the bag has {', '.join(known) or 'no topics'}")
        bad = [c.msgtype for c in conns if not c.msgtype.endswith("JointState")]
        if bad:
            raise BagError(f"{p}: {topic} carries {bad[0]}, not sensor_msgs/msg/JointState")
        msgs = [(conn.msgtype, int(bag_time), bytes(raw)) for conn, bag_time, raw in reader.messages(connections=conns)]
        stamps: list = [0] * len(msgs)
        rows: list = [None] * len(msgs)
        slow = _fast_cdr(msgs, stamps, rows) if getattr(reader, "is2", False) else range(len(msgs))
        for k in slow:                      # what the fast path did not take: rosbags' own deserialisation
            msgtype, bag_time, raw = msgs[k]
            m = reader.deserialize(raw, msgtype)
            s = m.header.stamp
            stamp = int(s.sec) * 1_000_000_000 + int(s.nanosec)      # [ns]: a float of Unix seconds keeps 0.2 µs
            stamps[k] = stamp if stamp > 0 else bag_time
            rows[k] = (list(m.name), np.asarray(m.position, dtype=float))
    finally:
        reader.close()
    ns = np.asarray(stamps, dtype=np.int64)
    return _columns(p, topic, (ns - ns.min()) * 1e-9, rows, start, end)


def _layout(raw: bytes):
    """A little-endian CDR JointState's joint names and where its positions are: (names, offset, count), or None.
    CDR aligns each field to its size, counted from the end of the 4-byte encapsulation header."""
    if len(raw) < 16 or raw[0] != 0 or raw[1] != 1:
        return None

    def align(o: int, n: int) -> int:
        return 4 + (o - 4 + n - 1) // n * n

    def u32(o: int) -> int:
        return int.from_bytes(raw[o:o + 4], "little")
    try:
        o = 12 + 4 + u32(12)                           # stamp (sec, nanosec), then frame_id's length and bytes
        o = align(o, 4)
        n, o = u32(o), o + 4
        names = []
        for _ in range(n):
            o = align(o, 4)
            length = u32(o)
            names.append(raw[o + 4:o + 4 + length - 1].decode())
            o += 4 + length
        o = align(o, 4)
        count, o = u32(o), o + 4
        o = align(o, 8)
    except (UnicodeDecodeError, IndexError):
        return None
    return (names, o, count) if o + 8 * count <= len(raw) else None


def _fast_cdr(msgs, stamps, rows) -> list[int]:
    """Columns of the messages that share one layout (a broadcaster's: the same names, the same sizes), read as
    arrays at once (rosbags' per-message deserialisation was most of a bag's import); the others' indices."""
    by_len: dict[int, list[int]] = {}
    for k, (_, _, raw) in enumerate(msgs):
        by_len.setdefault(len(raw), []).append(k)
    slow = []
    for length, idx in by_len.items():
        lay = _layout(msgs[idx[0]][2]) if len(idx) > 1 else None
        if lay is None:
            slow.extend(idx)
            continue
        names, off, count = lay
        block = np.frombuffer(b"".join(msgs[k][2] for k in idx), dtype=np.uint8).reshape(len(idx), length)
        same = (block[:, 12:off] == block[0, 12:off]).all(axis=1)       # the same frame_id, names and sizes
        sec = block[:, 4:8].copy().view("<i4")[:, 0].astype(np.int64)
        nsec = block[:, 8:12].copy().view("<u4")[:, 0].astype(np.int64)
        pos = block[:, off:off + 8 * count].copy().view("<f8")
        for r, k in enumerate(idx):
            if not same[r]:
                slow.append(k)
                continue
            stamp = int(sec[r]) * 1_000_000_000 + int(nsec[r])
            stamps[k] = stamp if stamp > 0 else msgs[k][1]
            rows[k] = (names, pos[r])
    return slow


def _columns(p, topic, stamps, rows, start, end) -> JointRecording:
    """Messages (names, positions) at ``stamps`` → forward-filled joint columns in time order."""
    if not rows:
        raise BagError(f"{p}: {topic} has no messages")
    names: list[str] = []
    index: dict[str, int] = {}
    for ns, _ in rows:
        for n in ns:
            if n not in index:
                index[n] = len(names)
                names.append(n)
    order = np.argsort(stamps, kind="stable")
    rank = np.empty(len(order), dtype=np.intp)
    rank[order] = np.arange(len(order))
    Q = np.full((len(rows), len(names)), np.nan)
    groups: dict[tuple, list[int]] = {}                 # messages naming the same joints: filled at once
    for k, (ns, pos) in enumerate(rows):
        groups.setdefault((tuple(ns), len(pos)), []).append(k)
    for (ns, n_pos), ks in groups.items():
        m = min(len(ns), n_pos)
        if not m:
            continue
        cols = np.array([index[n] for n in ns[:m]])
        Q[rank[ks][:, None], cols[None, :]] = np.stack([rows[k][1][:m] for k in ks])
    t = stamps[order]
    # the last value of each joint carried forward (numpy: the index of the last row that set it)
    filled = np.where(~np.isnan(Q), np.arange(len(Q))[:, None], 0)
    np.maximum.accumulate(filled, axis=0, out=filled)
    Q = Q[filled, np.arange(len(names))[None, :]]
    known = ~np.isnan(Q).any(axis=1)
    sizes = np.array([len(rows[k][0]) for k in order])
    keep = known & (sizes == sizes.max())          # samples at the fullest messages' times (the arm's broadcaster)
    keep[:-1] &= np.diff(t) > 0                    # one sample per time (the later message wins where equal)
    t0 = t[int(np.argmax(known))] if known.any() else t[0]
    lo = -np.inf if start is None else t0 + start
    hi = np.inf if end is None else t0 + end
    keep &= (t >= lo) & (t <= hi)
    if keep.sum() < 2:
        raise BagError(f"{p}: {topic} has fewer than 2 samples with every joint known"
                       + ("" if start is None and end is None else f" between {start} s and {end} s"))
    t, Q = t[keep], Q[keep]
    return JointRecording(t - t[0], names, Q, len(rows), int(len(rows) - keep.sum()))


def split_at_rests(t: np.ndarray, X: np.ndarray, rest_speed: float = REST_SPEED, rest_s: float = REST_S,
                   keep_s: float = KEEP_REST_S) -> list[slice]:
    """The movements of one recording: stretches between rests of at least ``rest_s`` (every joint slower than
    ``rest_speed``), each with ``keep_s`` of its rests. Speeds are smoothed over 50 ms (a 1 kHz encoder's steps
    are not movements); movements shorter than MIN_MOVE_S or travelling less than MIN_MOVE_RAD are dropped."""
    if len(t) < 3:
        return [slice(0, len(t))]
    v = np.abs(np.diff(X, axis=0)) / np.maximum(np.diff(t), 1e-9)[:, None]
    speed = np.concatenate([[0.0], v.max(axis=1)])
    dt = float(np.median(np.diff(t)))
    w = max(1, int(round(0.05 / max(dt, 1e-6))))
    speed = np.convolve(speed, np.ones(w) / w, mode="same")
    moving = speed > rest_speed
    edges = np.flatnonzero(np.diff(np.concatenate([[0], moving.astype(np.int8), [0]])))
    runs = list(zip(edges[::2], edges[1::2]))           # [begin, end) of each moving stretch
    merged: list[list[int]] = []
    for a, b in runs:                                    # rests shorter than rest_s do not cut
        if merged and t[a] - t[merged[-1][1] - 1] < rest_s:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    out = []
    for a, b in merged:
        lo = int(np.searchsorted(t, t[a] - keep_s))
        hi = int(np.searchsorted(t, t[b - 1] + keep_s, side="right"))
        seg = X[lo:hi]
        if t[hi - 1] - t[lo] >= MIN_MOVE_S and (seg.max(axis=0) - seg.min(axis=0)).max() >= MIN_MOVE_RAD:
            out.append(slice(lo, hi))
    return out
