"""Nested lists of floats read straight from a request's msgpack bytes, as typed arrays.

A JSON client (and most msgpack clients) sends a trajectory as nested lists: 601 rows of 7 floats are 4,800
Python objects for msgpack to make, then numpy to read back into one array and check (0.33 ms of a 601-point
check's decode). On the wire such a list is regular: an array header, then rows that are each a fixarray header
and k float64s (``0xcb`` and 8 big-endian bytes). Where the request's schema takes a nested list and a typed array
alike (:func:`daemon.schemas.array_paths`), :func:`unpack` checks that layout with numpy and reads the floats as
one strided view of the payload, and the field arrives as the typed array the client could have sent (~20 µs).

Anything else there (an integer among the floats, float32, rows of more than 15 values, NaN, a short list) is
decoded by msgpack as before, and the value check and the handler see the list.
"""

from __future__ import annotations

import msgpack
import numpy as np

MIN_ROWS = 32          # a shorter list is decoded by msgpack (an obstacle's size, a goal): cheaper than the check
MAX_WALKED = 64        # a map of more keys on the way to an array field is decoded by msgpack whole (no request has
                       #   so many fields): a walk key by key here costs ~1 µs a key
FLOAT64 = 0xCB
_BIG_ENDIAN = np.dtype(">f8")


#: the first byte of a msgpack map or array header: (kind, the length's bytes after it; 0: in the byte itself)
_LONG = {0xDC: ("array", 2), 0xDD: ("array", 4), 0xDE: ("map", 2), 0xDF: ("map", 4)}


def _header(data, o: int) -> tuple[str, int, int] | None:
    """("map" or "array", entries, header bytes) of the msgpack map or array starting at ``data[o]``, or None if
    none starts there (or its header is cut short)."""
    if o >= len(data):
        return None
    b = data[o]
    if 0x80 <= b <= 0x9F:
        return ("map" if b <= 0x8F else "array"), b & 0x0F, 1
    kind, size = _LONG.get(b, (None, 0))
    if kind is None or o + 1 + size > len(data):
        return None
    return kind, int.from_bytes(data[o + 1:o + 1 + size], "big"), 1 + size


def float_rows(data, o: int) -> tuple[np.ndarray, int] | None:
    """The array of finite float64s the msgpack list at ``data[o]`` holds, flat or as rows of 1–15 values each,
    and the offset where the list ends; None if the list is anything else."""
    head = _header(data, o)
    if head is None or head[0] != "array" or head[1] < MIN_ROWS:
        return None
    _, n, h = head
    start = o + h
    if start >= len(data):
        return None
    first = data[start]
    if first == FLOAT64:
        shape, stride, width, offset = (n,), (9,), 9, start + 1
    elif 0x91 <= first <= 0x9F:                 # rows: a fixarray of k floats each
        k = first & 0x0F
        width = 1 + 9 * k
        shape, stride, offset = (n, k), (width, 9), start + 2
    else:
        return None
    end = start + n * width
    if end > len(data):
        return None
    block = np.frombuffer(data, np.uint8, count=n * width, offset=start).reshape(n, width)
    if first == FLOAT64:
        if not (block[:, 0] == FLOAT64).all():
            return None
    elif not ((block[:, 0] == first).all() and (block[:, 1::9] == FLOAT64).all()):
        return None
    values = np.ndarray(shape, _BIG_ENDIAN, buffer=data, offset=offset, strides=stride).astype("<f8")
    if not np.isfinite(values).all():            # the value check names the first bad one in the list
        return None
    return values, end


def unpack(data, paths: frozenset, inner: frozenset, count, **options):
    """``msgpack.unpackb(data, **options)``, except that a nested list of floats at one of ``paths`` (tuples of
    keys) becomes a float64 typed-array map. The maps on the way to those paths (``inner``) are walked here,
    everything else is decoded by msgpack in one call (a list of obstacles too: a mesh's vertices stay lists). ``count`` is the
    caller's hook for every map and list (its budget)."""
    up = msgpack.Unpacker(max_buffer_size=max(len(data), 1), object_hook=count, list_hook=count, **options)
    up.feed(data)
    obj = _value(up, data, (), paths, inner, count)
    if up.tell() != len(data):
        raise msgpack.ExtraData(obj, data[up.tell():])
    return obj


def _value(up, data, path: tuple, paths: frozenset, inner: frozenset, count):
    """The value the unpacker ``up`` stands at, at ``path`` of the message. (A function of the module, not a
    closure: a closure that calls itself is a reference cycle, and the unpacker it held, with a copy of the
    payload, waited for the collector: 20 µs a request.)"""
    at = up.tell()
    if path in paths:
        got = float_rows(data, at)
        if got is not None:
            values, end = got
            up.read_bytes(end - at)       # past the list, unparsed: its layout was read above
            count(None)
            return {"dtype": "float64", "shape": list(values.shape), "data": values.tobytes()}
    head = _header(data, at) if path in inner else None
    if head is not None and head[0] == "map" and head[1] <= MAX_WALKED:      # a map on the way to an array field
        n = up.read_map_header()
        count(None)
        out = {}
        for _ in range(n):
            key = up.unpack()
            if type(key) not in (str, bytes):      # msgpack's strict_map_key
                raise ValueError(f"{type(key).__name__} is not allowed for map key")
            out[key] = _value(up, data, path + (key,), paths, inner, count)
        return out
    return up.unpack()
