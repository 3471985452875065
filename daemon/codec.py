"""msgpack codec and typed arrays (DESIGN.md, "Wire protocol v1" → "Arrays").

A typed array on the wire is ``{"dtype": "float64", "shape": [T, n], "data": <bin>}``,
little-endian, C order. It packs a 1000×7 float64 array in ~5 µs, against ~250 µs
as nested lists. Replies always use typed arrays; requests may use either form.
"""

from __future__ import annotations

import math
import sys
import threading

import msgpack
import numpy as np

from . import float_rows
from .errors import BadRequest, TooLarge
from .handoff import BIG_PAYLOAD, checkpoint

DTYPES = {
    "float64": np.dtype("<f8"),
    "float32": np.dtype("<f4"),
    "int64": np.dtype("<i8"),
    "uint8": np.dtype("u1"),
}
_WIRE_NAME = {v: k for k, v in DTYPES.items()}


def _default(obj):
    if isinstance(obj, np.ndarray):
        return typed_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def typed_array(a: np.ndarray) -> dict:
    """Encode a numpy array as a typed-array map (floats as float64 unless float32/int)."""
    a = np.asarray(a)
    if a.dtype.kind == "b" or a.dtype == np.uint8:
        target = "u1"
    elif a.dtype.kind in "iu":
        target = "<i8"
    elif a.dtype.kind == "f" and a.dtype.itemsize == 4:
        target = "<f4"
    else:
        target = "<f8"
    a = np.ascontiguousarray(a, dtype=target)
    return {"dtype": _WIRE_NAME[np.dtype(a.dtype.str)], "shape": list(a.shape), "data": a.tobytes()}


def pack(obj) -> bytes:
    """Serialise a reply: maps with string keys, numpy arrays as typed arrays."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


MAX_DEPTH = 32             # nesting of maps and arrays in one message
SMALL_LIST = 32            # a list shorter than this is checked item by item, not by numpy: an obstacle's size,
                           #   position and orientation took ~3 µs each as an array, 200 obstacles 2 ms
#: maps and arrays one payload may hold: MIN_CONTAINERS + one per BYTES_PER_CONTAINER bytes. A trajectory row of 7
#: floats is 64 bytes, an obstacle's vertex 28; two million empty maps in 2 MB were 5 s of decoding and checks
MIN_CONTAINERS = 10_000
BYTES_PER_CONTAINER = 16
MAX_STRING = 65536         # characters of one string


def check_values(obj, field: str = "payload") -> None:
    """Reject what no field of the protocol means: NaN or infinite numbers, nesting deeper than MAX_DEPTH,
    strings longer than MAX_STRING. Iterative (a deeply nested message cannot exhaust the stack).

    A first pass, level by level, only says whether anything is wrong — a list that numpy reads as an array of
    numbers (a trajectory's rows, nested) is checked at once, and no value's path is built; only when something
    is, :func:`_name_the_bad_value` walks again to name it (2 M empty maps took 2.6 s with a path made for every
    value, a 500 000 × 7 trajectory as nested lists 1.1 s)."""
    if not _anything_wrong(obj):
        return
    _name_the_bad_value(obj, field)
    raise BadRequest(f"{field}: a value no field of the protocol takes")      # (the walk above names it)


_NONE = type(None)
_ROWS = (float, int, list)        # what a list numpy may read as an array of numbers starts with


def _anything_wrong(obj) -> bool:
    level, depth = [obj], 0
    while level:
        nxt = []
        for i, v in enumerate(level):
            if not i & 63:
                checkpoint()          # small numpy calls below never let a due real-time thread in otherwise
            t = type(v)
            if t is float:
                if not math.isfinite(v):
                    return True
            elif t is str:
                if len(v) > MAX_STRING:
                    return True
            elif t is dict:
                if depth >= MAX_DEPTH:
                    return True
                if "dtype" in v and "shape" in v and "data" in v:
                    try:
                        check_typed_array(v, "")
                    except BadRequest:
                        return True
                else:
                    nxt.extend(v.values())
            elif t is list:
                if depth >= MAX_DEPTH:
                    return True
                if len(v) < SMALL_LIST or type(v[0]) not in _ROWS or not _numeric_block(v, depth):
                    nxt.extend(v)             # a short list's items (or maps, strings) one by one
            elif t not in (int, bool, bytes, bytearray, _NONE):
                return True
        level, depth = nxt, depth + 1
    return False


def _numeric_block(v: list, depth: int) -> bool:
    """Whether numpy reads the (nested) list at ``depth`` as a rectangular array of finite numbers, nested no
    deeper than the limit allows (strings, None, maps or ragged rows: False, and the caller looks at each item).
    The array it built is kept for :func:`as_array` (:func:`_keep`)."""
    a = _converted(v)
    if a is None:
        return False
    ok = (a.dtype.kind in "fiub" and depth + a.ndim <= MAX_DEPTH
          and (a.dtype.kind != "f" or bool(np.isfinite(a).all())))
    if ok:
        _keep(v, a)
    return ok


ROWS_AT_ONCE = 4096         # rows of a long nested list numpy converts in one call (~1 ms for rows of 7 numbers)


def _converted(v: list) -> np.ndarray | None:
    """``np.array(v)``, or None where numpy cannot read it as one array. A long list goes in pieces of
    ROWS_AT_ONCE rows (of 8 × that many numbers when flat) with a checkpoint between them: numpy holds the GIL
    for a whole conversion, and a 58 MB check of 800,000 × 7 numbers as nested lists kept a real-time thread
    waiting 190 ms in one call."""
    step = ROWS_AT_ONCE if type(v[0]) is list else 8 * ROWS_AT_ONCE
    try:
        if len(v) <= step:
            return np.array(v)
        parts = []
        for a in range(0, len(v), step):
            parts.append(np.array(v[a:a + step]))
            if parts[-1].shape[1:] != parts[0].shape[1:] or parts[-1].dtype.kind not in "fiub":
                return None                     # ragged between pieces, or not numbers: the caller walks it
            checkpoint()
        return np.concatenate(parts)
    except (ValueError, TypeError, OverflowError):
        return None


#: the arrays :func:`_numeric_block` built from this thread's request, by the id of their list: the handler's
#: :func:`as_array` takes each once instead of converting the list again (a 601 × 7 trajectory's rows: 0.12 ms a
#: conversion, twice per field). Emptied when the next payload is decoded and when the request ends (:func:`forget`).
_kept = threading.local()


def _keep(v: list, a: np.ndarray) -> None:
    arrays = getattr(_kept, "arrays", None)
    if arrays is None:
        arrays = _kept.arrays = {}
    arrays[id(v)] = (v, a)


def _taken(v: list) -> np.ndarray | None:
    """The array built from list ``v`` while its payload was checked (once: a second call converts again)."""
    arrays = getattr(_kept, "arrays", None)
    entry = arrays.pop(id(v), None) if arrays else None
    return entry[1] if entry is not None and entry[0] is v else None


def forget() -> None:
    """The end of a request on this thread: the arrays kept from its payload are let go."""
    _kept.arrays = None


RELEASE_CONTAINERS = 100_000     # containers :func:`release` looks at, at most (the rest is freed as before)


def release(obj) -> None:
    """A decoded message at the end of its request: its long lists that nothing else holds emptied in pieces
    (ROWS_AT_ONCE rows at a time), with a checkpoint between them, before the rest is freed. Freeing frees
    every row and number of a list at once, the GIL held: 29 MB of nested lists took 82 ms. A list that
    something else still holds (a reply, the scene, a plan kept in memory: more references than its container
    and this walk's) is left as it is."""
    forget()                                  # the kept arrays hold their lists too
    stack, budget = [obj], RELEASE_CONTAINERS
    while stack and budget > 0:
        c = stack.pop()
        budget -= 1
        for k in (list(c) if type(c) is dict else range(len(c))):
            v = c[k]
            t = type(v)
            if t is dict:
                stack.append(v)
            elif t is list:
                if len(v) <= ROWS_AT_ONCE:
                    if len(v) >= SMALL_LIST:
                        stack.append(v)
                elif sys.getrefcount(v) == 3:        # its container's, ``v`` and getrefcount's own
                    step = ROWS_AT_ONCE if type(v[0]) in (list, dict) else 8 * ROWS_AT_ONCE
                    while len(v) > step:
                        del v[-step:]
                        checkpoint()
            v = None


def _name_the_bad_value(obj, field: str) -> None:
    """The walk that names the first wrong value it finds (BadRequest with its path)."""
    stack = [(obj, field, 0)]
    while stack:
        v, where, depth = stack.pop()
        if isinstance(v, float):
            if not math.isfinite(v):
                raise BadRequest(f"{where}: {v!r} is not a finite number")
        elif isinstance(v, str):
            if len(v) > MAX_STRING:
                raise BadRequest(f"{where}: a string of {len(v)} characters (at most {MAX_STRING})")
        elif isinstance(v, dict):
            if depth >= MAX_DEPTH:
                raise BadRequest(f"{where}: nested deeper than {MAX_DEPTH} levels")
            if is_typed_array(v):
                check_typed_array(v, where)     # a map shaped like one is one: readable back, or refused now
                continue
            for k, x in v.items():
                stack.append((x, f"{where}.{k}" if where != "payload" else str(k), depth + 1))
        elif isinstance(v, list):
            if depth >= MAX_DEPTH:
                raise BadRequest(f"{where}: nested deeper than {MAX_DEPTH} levels")
            for i, x in enumerate(v):
                stack.append((x, f"{where}[{i}]", depth + 1))
        elif not (v is None or isinstance(v, (int, bytes, bytearray))):     # bool is an int
            # msgpack extension types (a Timestamp, ExtType): no field of the protocol is one, and a JSON
            # client could never be sent it back
            raise BadRequest(f"{where}: a msgpack {type(v).__name__} is not part of the protocol "
                             "(numbers, strings, bin, arrays and maps are)")


#: the smallest payload worth looking for lists of floats in: one of MIN_ROWS floats (9 bytes each)
MIN_ROWS_PAYLOAD = 9 * float_rows.MIN_ROWS


def unpack(data: bytes, max_size: int, check: bool = True, arrays: tuple | None = None) -> dict:
    """Parse a request payload (an empty payload is ``{}``); raise BadRequest/TooLarge.

    ``check`` (default): refuse NaN/inf, deep nesting and huge strings anywhere (:func:`check_values`).
    ``arrays``: the request schema's array fields (:func:`daemon.schemas.array_paths`); a nested list of floats
    at one arrives as a typed array (:mod:`daemon.float_rows`)."""
    if len(data) > max_size:
        raise TooLarge(f"payload is {len(data)} bytes, the limit is {max_size} (config max_payload)")
    if not data:
        return {}
    budget = MIN_CONTAINERS + len(data) // BYTES_PER_CONTAINER
    made = 0

    def count(x):                   # every map and array as it is decoded: the work stops at the budget
        nonlocal made
        made += 1
        if not made & 1023:
            checkpoint()
        if made > budget:
            raise TooLarge(f"payload: more than {budget} maps and arrays in {len(data)} bytes (one per "
                           f"{BYTES_PER_CONTAINER} bytes, + {MIN_CONTAINERS}); send numbers as typed arrays or rows")
        return x
    options = dict(raw=False, strict_map_key=True, max_bin_len=max_size, max_str_len=max_size,
                   max_array_len=max_size, max_map_len=max_size)
    try:
        obj = None
        if arrays and arrays[1] and len(data) >= MIN_ROWS_PAYLOAD:      # an array field that maps lead to
            try:        # no list of MIN_ROWS items or more (typed arrays): msgpack alone, 3× faster than the walk
                obj = msgpack.unpackb(data, object_hook=count, list_hook=count,
                                      **{**options, "max_array_len": float_rows.MIN_ROWS - 1})
            except ValueError:        # a long list (or a fault, which the walk meets and names again)
                made = 0
                obj = float_rows.unpack(data, *arrays, count, **options)
        if obj is None:
            obj = msgpack.unpackb(data, object_hook=count, list_hook=count, **options)
    except TooLarge:
        raise
    except Exception as e:  # msgpack raises several unrelated types
        raise BadRequest(f"payload: not decodable as msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise BadRequest(f"payload: expected a msgpack map, got {type(obj).__name__}")
    if check:
        forget()                    # the last request's arrays, if its handler did not say it had ended
        check_values(obj)
    return obj


def is_typed_array(v) -> bool:
    return isinstance(v, dict) and "dtype" in v and "shape" in v and "data" in v


#: the largest magnitude any number in an array field may have (Unix times are 1.8e9; squares of 1e12 stay far
#: from float64's overflow, values of 1e300 made the learners' integration return NaN)
MAX_MAGNITUDE = 1e12


MAX_DIM = 2 ** 31 - 1     # one dimension of a typed array, and the values of its non-zero ones (numpy refuses
                          # some shapes beyond, even with a 0 beside them)


def check_typed_array(value: dict, field: str) -> None:
    """A typed-array map's dtype, shape and data, without allocating anything: dtype one of DTYPES, shape at most
    8 integers in 0 … MAX_DIM, data bin of exactly the size they need. BadRequest naming ``field``."""
    name, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(name, str) or name not in DTYPES:
        raise BadRequest(f"{field}.dtype: unknown dtype {str(name)[:40]!r} (one of {', '.join(DTYPES)})")
    if (not isinstance(shape, list) or len(shape) > 8
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_DIM for s in shape)):
        raise BadRequest(f"{field}.shape: must be a list of at most 8 integers in 0 … {MAX_DIM}")
    if math.prod(s for s in shape if s) > MAX_DIM:   # a 0 beside huge dimensions: empty data, no shape numpy takes
        raise BadRequest(f"{field}.shape: {shape} holds more than {MAX_DIM} values in its non-zero dimensions")
    if not isinstance(data, (bytes, bytearray)):
        raise BadRequest(f"{field}.data: must be msgpack bin, got {type(data).__name__}")
    need = math.prod(shape) * DTYPES[name].itemsize
    if len(data) != need:
        raise BadRequest(f"{field}.data: {len(data)} bytes, shape {shape} of {name} needs {need}")


def as_array(value, field: str, *, ndim: int | None = None, cols: int | None = None,
             rows: int | None = None, finite: bool = True, dtype=np.float64) -> np.ndarray:
    """Turn a request field (nested lists or a typed array) into a numpy array.

    Raises BadRequest naming ``field`` when the value is not an array of numbers,
    has the wrong number of dimensions or columns, or holds NaN/inf.
    """
    if is_typed_array(value):
        check_typed_array(value, field)
        arr = np.frombuffer(value["data"], dtype=DTYPES[value["dtype"]]).reshape(value["shape"]).astype(dtype)
    else:
        if isinstance(value, (dict, str, bytes)) or value is None:
            raise BadRequest(f"{field}: expected an array of numbers, got {type(value).__name__}")
        arr = _taken(value) if isinstance(value, list) else None
        if arr is None:
            try:
                arr = np.array(value)
            except (ValueError, TypeError, OverflowError):
                raise BadRequest(f"{field}: expected a rectangular array of numbers") from None
        if arr.dtype.kind not in "fiu":      # numpy would read "1.5" and true as numbers: no field means them
            raise BadRequest(f"{field}: expected an array of numbers, got "
                             f"{'booleans' if arr.dtype.kind == 'b' else 'strings or other values'}")
        arr = arr.astype(dtype, copy=False)
    if ndim is not None and arr.ndim != ndim:
        raise BadRequest(f"{field}: expected {ndim} dimension(s), got shape {list(arr.shape)}")
    if cols is not None and arr.ndim >= 2 and arr.shape[-1] != cols:
        raise BadRequest(f"{field}: has {arr.shape[-1]} columns, expected {cols}")
    if cols is not None and arr.ndim == 1 and ndim == 1 and arr.shape[0] != cols:
        raise BadRequest(f"{field}: has {arr.shape[0]} values, expected {cols}")
    if rows is not None and arr.shape[0] != rows:
        raise BadRequest(f"{field}: has {arr.shape[0]} rows, expected {rows} (one per time step)")
    if finite and arr.size:
        top = float(np.abs(arr).max())   # one pass when the values are fine: NaN or inf exactly when one is
        if not top <= MAX_MAGNITUDE:
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                bad = np.argwhere(~np.isfinite(arr))[0].tolist()
                raise BadRequest(f"{field}: holds NaN or inf (first at index {bad})")
            bad = np.argwhere(np.abs(arr) > MAX_MAGNITUDE)[0].tolist()
            raise BadRequest(f"{field}: values beyond ±{MAX_MAGNITUDE:.0e} (first at index {bad}: {arr[tuple(bad)]:.3g}); "
                             "no position, time or velocity is that large, and integrating one overflows")
    return arr


def decode_arrays(v):
    """Typed-array maps anywhere in a decoded message → numpy arrays (recursively)."""
    if is_typed_array(v):
        return as_array(v, "array", finite=False, dtype=DTYPES.get(v["dtype"], np.float64))
    if isinstance(v, dict):
        return {k: decode_arrays(x) for k, x in v.items()}
    if isinstance(v, list):
        return [decode_arrays(x) for x in v]
    return v


def _json_float(s: str) -> float:
    return float(s)


TEXT_AT_ONCE = 1 << 20     # bytes of a JSON request scanned or decoded in one C call (~1 ms): a checkpoint between


def _text(data: bytes) -> str | bytes:
    """A UTF-8 JSON text decoded in pieces with checkpoints (61 MB at once held the GIL 44 ms); other encodings
    (json reads UTF-16 and UTF-32 too) and short texts as they are."""
    import codecs
    import json
    if len(data) <= TEXT_AT_ONCE or json.detect_encoding(data) != "utf-8":
        return data
    decoder, parts = codecs.getincrementaldecoder("utf-8")("surrogatepass"), []
    for a in range(0, len(data), TEXT_AT_ONCE):
        parts.append(decoder.decode(data[a:a + TEXT_AT_ONCE]))
        checkpoint()
    parts.append(decoder.decode(b"", final=True))
    return "".join(parts)


def _pack_in_pieces(obj) -> bytes:
    """``msgpack.packb(obj)`` of a decoded JSON request, its long lists ROWS_AT_ONCE items at a time with a
    checkpoint between (61 MB of rows in one call held the GIL 89 ms); maps are walked, short lists packed whole."""
    packer, out = msgpack.Packer(use_bin_type=True), []

    def emit(v, depth: int) -> None:
        if type(v) is dict and depth < MAX_DEPTH:
            out.append(packer.pack_map_header(len(v)))
            for k, x in v.items():
                out.append(packer.pack(k))
                emit(x, depth + 1)
        elif type(v) is list and len(v) > ROWS_AT_ONCE and depth < MAX_DEPTH:
            out.append(packer.pack_array_header(len(v)))
            for a in range(0, len(v), ROWS_AT_ONCE):
                out.append(b"".join(map(packer.pack, v[a:a + ROWS_AT_ONCE])))
                checkpoint()
        else:
            out.append(packer.pack(v))
    emit(obj, 0)
    return b"".join(out)


def json_to_msgpack(data: bytes) -> bytes:
    """A JSON request as the msgpack the services read; raises BadRequest naming the position of a syntax error."""
    import json
    if not data.strip():
        return b""
    budget = MIN_CONTAINERS + len(data) // BYTES_PER_CONTAINER
    opened = 0                      # at C speed, before any parsing (brackets in strings count), in pieces
    for a in range(0, len(data), TEXT_AT_ONCE):
        opened += data.count(b"{", a, a + TEXT_AT_ONCE) + data.count(b"[", a, a + TEXT_AT_ONCE)
        checkpoint()
    if opened > budget:
        raise TooLarge(f"payload: {opened} objects and arrays in {len(data)} bytes of JSON, more than {budget} (one "
                       f"per {BYTES_PER_CONTAINER} bytes, + {MIN_CONTAINERS}); send numbers as rows or typed arrays")
    try:
        # NaN/Infinity and integers beyond 64 bits (msgpack has none) become floats, refused or range-checked
        # later by the field's path like any other number
        # every number through a Python function: json's scanner holds the GIL for the whole text otherwise
        # (61 MB of trajectory rows: 663 ms), and a Python call is where a waiting real-time thread gets it
        obj = json.loads(_text(data), parse_constant=lambda c: float(c), parse_float=_json_float,
                         parse_int=lambda s: int(s) if len(s.lstrip("-")) < 19 else float(s))
    except (ValueError, UnicodeDecodeError) as e:
        raise BadRequest(f"payload: not valid JSON ({e})") from None
    except RecursionError:
        raise BadRequest(f"payload: nested deeper than {MAX_DEPTH} levels") from None
    big = len(data) >= BIG_PAYLOAD           # what a smaller request's C calls hold costs less than the walks
    try:
        out = _pack_in_pieces(obj) if big else msgpack.packb(obj, use_bin_type=True)
    except UnicodeEncodeError:      # a lone UTF-16 surrogate (\\ud800): valid JSON text, not a Unicode string
        raise BadRequest(f"{_surrogate(obj)}: a string holds a lone UTF-16 surrogate (not valid Unicode)") from None
    if big:
        release(obj)
    return out


def _surrogate(obj, where: str = "payload") -> str:
    """The path of the first key or string in ``obj`` that UTF-8 cannot encode."""
    stack = [(obj, where)]
    while stack:
        v, at = stack.pop()
        if isinstance(v, str):
            try:
                v.encode()
            except UnicodeEncodeError:
                return at
        elif isinstance(v, dict):
            for k, x in v.items():
                name = f"{at}.{k}" if at != "payload" else str(k)
                try:
                    str(k).encode()
                except UnicodeEncodeError:
                    return name.encode("utf-8", "backslashreplace").decode()
                stack.append((x, name))
        elif isinstance(v, list):
            stack.extend((x, f"{at}[{i}]") for i, x in enumerate(v))
    return where


def _plain(v):
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (bytes, bytearray)):
        return v.hex()
    return v


def msgpack_to_json(data: bytes) -> bytes:
    """A msgpack reply as JSON: typed arrays as nested lists, NaN/inf as null, bin as hex."""
    import json
    obj = decode_arrays(msgpack.unpackb(data, raw=False))
    return json.dumps(_plain(obj)).encode()
