"""Load ``schemas/`` (the language-neutral contract) and validate messages at the edge."""

from __future__ import annotations

import itertools
import json
import reprlib
from functools import lru_cache
from pathlib import Path

import jsonschema
import msgpack
from referencing import Registry, Resource

from .errors import BadRequest
from .handoff import checkpoint

def _schema_dir() -> Path:
    """The installed ``schemas`` package (package data of the wheel), else the source tree's folder."""
    try:
        from importlib.resources import files
        return Path(str(files("schemas")))
    except (ImportError, ModuleNotFoundError, TypeError):
        return Path(__file__).resolve().parent.parent / "schemas"


SCHEMA_DIR = _schema_dir()


def _bytes_ok(checker, instance):
    return isinstance(instance, (bytes, bytearray))


@lru_cache(maxsize=1)
def _load():
    docs = {p.stem: json.loads(p.read_text()) for p in sorted(SCHEMA_DIR.glob("*.json"))}
    if not docs:
        raise RuntimeError(f"no schemas found in {SCHEMA_DIR}")
    registry = Registry().with_resources((d["$id"], Resource.from_contents(d)) for d in docs.values())
    return docs, registry


def names() -> list[str]:
    return sorted(_load()[0])


def _is_integer(checker, instance) -> bool:
    """JSON Schema's "integer" accepts 1.0; msgpack tells integers from floats, so an integer is an int here."""
    return isinstance(instance, int) and not isinstance(instance, bool)


_ANNOTATIONS = frozenset({"description", "title", "examples", "default", "$comment"})


@lru_cache(maxsize=None)
def inline(name: str) -> dict:
    """Schema ``name`` with every ``$ref`` (also across files) replaced by what it points to: one
    self-contained schema. The validator runs on it (resolving a reference at every use cost the
    ``referencing`` library ~0.6 ms of a 601-point check's 1 ms validation) and the fuzz suite generates from
    it. A reference beside other constraints becomes ``allOf`` of both (what JSON Schema 2020-12 means);
    a reference that leads back into itself stays a ``$ref`` (the registry resolves it)."""
    docs, _ = _load()

    def walk(node, base: str, stack: frozenset):
        if isinstance(node, list):
            return [walk(v, base, stack) for v in node]
        if not isinstance(node, dict):
            return node
        ref = node.get("$ref")
        if isinstance(ref, str):
            doc, _, pointer = ref.partition("#")
            doc = doc.removesuffix(".json") if doc else base
            key = (doc, pointer)
            if doc not in docs:
                return dict(node)              # not one of ours: left to the registry (which refuses it)
            if key in stack:
                return {**node, "$ref": f"{doc}.json#{pointer}"}
            target = docs[doc]
            for part in [p for p in pointer.split("/") if p]:
                target = target[part]
            out = walk(target, doc, stack | {key})
            rest = {k: walk(v, base, stack) for k, v in node.items() if k != "$ref" and k not in _ANNOTATIONS}
            return {"allOf": [out, rest]} if rest else out
        return {k: walk(v, base, stack) for k, v in node.items() if k not in ("$defs", "$id")}

    out = walk(docs[name], name, frozenset())
    if "$schema" in docs[name]:
        out["$schema"] = docs[name]["$schema"]
    return out


class _Brief(reprlib.Repr):
    """The start of a value for an error text: a refused value is named, never written out whole."""

    def __init__(self):
        super().__init__()
        self.maxlevel, self.maxlist, self.maxdict, self.maxstring, self.maxother = 2, 4, 4, 40, 40

    def repr_bytes(self, x, level):
        return f"<{len(x)} bytes>"

    repr_bytearray = repr_memoryview = repr_bytes


_brief = _Brief().repr


def _type_keyword(validator, types, instance, schema):
    """jsonschema's ``type`` with the refused value's repr cut short: an ``anyOf`` branch refusing a 601 × 7
    nested list wrote all of it into an error text (3 ms) that nobody reads. It runs at every node of the walk, so
    it is also where the walk gives way to a real-time thread that is due (daemon/handoff.py): a 3,000-point
    check's walk took the GIL from a command point for tens of milliseconds."""
    checkpoint()
    types = [types] if isinstance(types, str) else types
    if not any(validator.is_type(instance, t) for t in types):
        yield jsonschema.exceptions.ValidationError(f"{_brief(instance)} is not of type "
                                                    f"{', '.join(repr(t) for t in types)}")


#: maps that passed an ``items`` subschema, by (the subschema's id, the map packed): a client sends the same
#: obstacles with every check and plan, and 200 of them took 80 ms to walk each time. Bounded: cleared when full.
_ITEMS_PASSED: dict = {}
MAX_ITEMS_PASSED = 4096
ITEM_BYTES = 2048           # maps packed longer than this are walked each time


def _item_key(item):
    """A map item packed (its verdict's key), or None: not a map, too long, or not packable exactly."""
    if not isinstance(item, dict):
        return None
    try:
        key = msgpack.packb(item, use_bin_type=True, strict_types=True)
    except (OverflowError, TypeError, ValueError):
        return None
    return key if len(key) <= ITEM_BYTES else None


_COMPARES: dict = {}


def _compares(schema) -> bool:
    """Whether ``schema`` compares values with each other anywhere (``uniqueItems``): the one keyword whose
    verdict on a value depends on more than that value."""
    return "uniqueItems" in json.dumps(schema)


def _compares_items(items: dict) -> bool:
    """Whether an ``items`` subschema compares values with each other (``uniqueItems``), by its id (the
    schemas are built once and kept)."""
    got = _COMPARES.get(id(items))
    if got is None:
        got = _COMPARES[id(items)] = _compares(items)
    return got


def _items_keyword(original):
    """jsonschema's ``items`` (``original``), with each map item that passed the same subschema before passing
    without its walk (:data:`_ITEMS_PASSED`). The verdict of an ``items`` subschema on an item depends on the
    item alone (the schemas are inlined: no reference changes its meaning by where it is), so the same map
    passes again. Errors come as lazily as the original's: the caller stops after the first few."""
    def items_keyword(validator, items, instance, schema):
        if (not validator.is_type(instance, "array") or not isinstance(items, dict) or schema.get("prefixItems")
                or _compares_items(items)):
            yield from original(validator, items, instance, schema)
            return
        for index, item in enumerate(instance):
            key = _item_key(item)
            if key is not None and (id(items), key) in _ITEMS_PASSED:
                continue
            failed = False
            for error in validator.descend(instance=item, schema=items, path=index):
                failed = True
                yield error
            if not failed and key is not None:
                if len(_ITEMS_PASSED) >= MAX_ITEMS_PASSED:
                    _ITEMS_PASSED.clear()
                _ITEMS_PASSED[(id(items), key)] = True
    return items_keyword


@lru_cache(maxsize=None)
def validator(name: str):
    docs, registry = _load()
    base = jsonschema.validators.validator_for(docs[name])
    cls = jsonschema.validators.extend(base, validators={"type": _type_keyword,
                                                        "items": _items_keyword(base.VALIDATORS["items"])},
                                       type_checker=base.TYPE_CHECKER.redefine("integer", _is_integer))
    return cls(inline(name), registry=registry)


def _where(err) -> str:
    path = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err.absolute_path).lstrip(".")
    return path or "payload"


@lru_cache(maxsize=None)
def required(name: str) -> tuple[str, ...]:
    """The required top-level fields of schema ``name``, in its order."""
    return tuple(_load()[0][name].get("required", ()))


@lru_cache(maxsize=None)
def known_fields(name: str) -> frozenset:
    """The top-level fields schema ``name`` defines (its ``properties``, and those of every schema it composes
    with ``allOf`` / ``$ref``); kept (every request asked it: 12 µs of a check's 26 µs validation)."""
    docs, _ = _load()
    by_id = {d.get("$id", f"{k}.json"): k for k, d in docs.items()}
    out: set = set()

    def visit(node, seen):
        if not isinstance(node, dict):
            return
        out.update(node.get("properties", {}))
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.split("#")[0] in by_id and ref not in seen:
            visit(docs[by_id[ref.split("#")[0]]], seen | {ref})
        for part in node.get("allOf", []):
            visit(part, seen)
    visit(docs[name], frozenset())
    return frozenset(out)


def unknown_field(field: str, known, where: str = "") -> BadRequest:
    """``unknown field 'activte' — did you mean 'activate'?``, naming the place and the nearest known field."""
    import difflib
    near = difflib.get_close_matches(field, sorted(known), n=1, cutoff=0.6)
    hint = f" — did you mean {near[0]!r}?" if near else f"; known: {sorted(known)}"
    return BadRequest(f"{where}{field}: unknown field{hint}")


#: skeletons of requests that passed (:func:`_skeleton`), per schema: a client sends the same structure again and
#: again (the same robot and joints, new arrays), and its jsonschema walk was a quarter of a 601-point check's
#: time outside the gate. Bounded: cleared when full.
_PASSED: dict = {}
MAX_PASSED = 256           # skeletons kept (each at most SKELETON_BYTES: 2 MB at the most)
SKELETON_NODES = 200        # requests with more values than this (nested lists of numbers) are walked each time
SKELETON_BYTES = 8192       # and skeletons longer than this


@lru_cache(maxsize=None)
def _bytes_blind(name: str) -> bool:
    """Whether schema ``name``'s verdict cannot depend on the content of a binary value: no JSON Schema literal
    is binary, so only ``uniqueItems`` (comparing items with each other) could tell two of them apart."""
    return not _compares(inline(name))


def _skeleton(msg, arrays: frozenset = frozenset()):
    """``msg`` with every binary value (typed arrays' ``data``) empty, and every list at one of the schema's
    array fields (``arrays``: :func:`array_paths`, where any list passes) empty, packed: what the schema's verdict
    depends on. None when it has more than SKELETON_NODES values."""
    budget = [SKELETON_NODES]

    def walk(x, path):
        budget[0] -= 1
        if budget[0] < 0:
            raise OverflowError
        if isinstance(x, dict):
            return {k: walk(v, path + (k,)) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [] if path in arrays else [walk(v, path + (None,)) for v in x]
        if isinstance(x, (bytes, bytearray, memoryview)):
            return b""
        return x
    try:
        key = msgpack.packb(walk(msg, ()), use_bin_type=True, strict_types=True)
    except (OverflowError, TypeError, ValueError):
        return None
    return key if len(key) <= SKELETON_BYTES else None


#: keywords that never apply to a list (JSON Schema 2020-12): an object's, a number's, a string's, and annotations
_NOT_FOR_LISTS = frozenset({
    "required", "properties", "additionalProperties", "patternProperties", "minProperties", "maxProperties",
    "propertyNames", "dependentRequired", "dependentSchemas", "unevaluatedProperties",
    "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "multipleOf",
    "minLength", "maxLength", "pattern", "format", "contentEncoding", "contentMediaType", "contentSchema",
    "deprecated", "readOnly", "writeOnly", "$schema", "$anchor"}) | _ANNOTATIONS
#: keywords whose verdict on a field's value may come from elsewhere than the field's own subschemas (another key's
#: pattern, a branch, a comparison of items): no field below a node that has one is taken as an array field
_UNSURE = frozenset({"patternProperties", "unevaluatedProperties", "dependentSchemas", "anyOf", "oneOf", "not",
                     "if", "then", "else", "prefixItems", "contains", "unevaluatedItems", "uniqueItems", "$ref",
                     "$dynamicRef"})
#: the typed arrays the decoder makes of nested lists of floats (codec.unpack): each array field must take them
_SAMPLES = ({"dtype": "float64", "shape": [2], "data": bytes(16)},
            {"dtype": "float64", "shape": [2, 3], "data": bytes(48)})


def _any_list_passes(node) -> bool:
    """Whether every list passes ``node``: the type allows arrays and nothing else of it looks at a list."""
    if node is True:
        return True
    if not isinstance(node, dict):
        return False
    for k, v in node.items():
        if k == "type":
            if "array" not in ([v] if isinstance(v, str) else v):
                return False
        elif k == "allOf":
            if not all(_any_list_passes(part) for part in v):
                return False
        elif k not in _NOT_FOR_LISTS:
            return False
    return True


def _names_array(node) -> bool:
    """Whether ``node`` (or a part of its ``allOf``) says its type may be an array (a typed array's ``data``,
    which says nothing, is no array field)."""
    t = node.get("type", ())
    return "array" in ([t] if isinstance(t, str) else t) or any(
        isinstance(part, dict) and _names_array(part) for part in node.get("allOf", ()))


@lru_cache(maxsize=None)
def array_paths(name: str) -> tuple[frozenset, frozenset]:
    """Where schema ``name`` takes any nested list and a float64 typed array alike (common.json's ``array``:
    a trajectory's ``t`` and ``positions``, a mesh's vertices), as paths of keys (None: any item of a list); and
    the maps on the way to those reached through maps only (every proper prefix). At such a field the verdict
    does not depend on a list's content, so the skeleton leaves its list out, and where maps lead to it the
    decoder may read a nested list of floats as a typed array (codec.unpack). (Not through a list: walking 200
    obstacles' maps in Python to reach a mesh's vertices cost 0.9 ms more than msgpack's decode.)"""
    found: dict = {}
    unsure: set = set()

    def collect(node, path, whole=True):        # whole: the field's own subschema (not a part of its allOf)
        if not isinstance(node, dict):
            return
        if whole:
            found.setdefault(path, []).append(node)
        if _UNSURE & node.keys() or isinstance(node.get("additionalProperties"), dict) or (
                "items" in node and not isinstance(node["items"], dict)):
            unsure.add(path)
        for k, sub in (node.get("properties") or {}).items():
            collect(sub, path + (k,))
        if isinstance(node.get("items"), dict):
            collect(node["items"], path + (None,))
        for part in node.get("allOf", ()):
            collect(part, path, whole=False)
    collect(inline(name), ())
    check = jsonschema.validators.validator_for({})

    def takes_both(sub):
        return _names_array(sub) and _any_list_passes(sub) and all(check(sub).is_valid(s) for s in _SAMPLES)
    paths = frozenset(p for p, subs in found.items()
                      if p and not any(p[:i] in unsure for i in range(len(p) + 1)) and all(map(takes_both, subs)))
    return paths, frozenset(p[:i] for p in paths if None not in p for i in range(len(p)))


def check(name: str, msg: dict) -> None:
    """Raise BadRequest naming the first bad field of ``msg`` against schema ``name``: a field the schema does
    not define (a misspelling is never ignored quietly), then the schema's own rules. A request whose skeleton
    (:func:`_skeleton`: the same fields and values, binary data aside) passed before passes without the walk."""
    if isinstance(msg, dict):
        known = known_fields(name)
        for field in msg:
            if field not in known:
                raise unknown_field(str(field), known)
    key = _skeleton(msg, array_paths(name)[0]) if _bytes_blind(name) else None
    if key is not None and (name, key) in _PASSED:
        return
    _validate(name, msg)
    if key is not None:
        if len(_PASSED) >= MAX_PASSED:
            _PASSED.clear()
        _PASSED[(name, key)] = True


def _validate(name: str, msg) -> None:
    """The schema's rules (:func:`check`): BadRequest naming the first bad field."""
    # the first few errors only: iter_errors is lazy, so a wrong item stops the walk at once instead of
    # validating a million more (schemas list maxItems before items, so an over-long list fails first)
    err = jsonschema.exceptions.best_match(itertools.islice(validator(name).iter_errors(msg), 8))
    if err is not None:
        if err.validator == "required":
            missing = err.message.split("'")[1] if "'" in err.message else err.message
            raise BadRequest(f"{_where(err)}: missing required field {missing!r}"
                             if _where(err) != "payload" else f"{missing}: missing required field")
        if err.validator == "additionalProperties":
            raise BadRequest(f"{_where(err)}: {err.message}")
        if err.validator == "maxItems" and isinstance(err.instance, list):
            raise BadRequest(f"{_where(err)}: {len(err.instance)} items, at most {err.validator_value}")
        raise BadRequest(f"{_where(err)}: {_short(err.message)}")


def errors(name: str, msg) -> list[str]:
    """Every violation of ``msg`` against schema ``name`` (for tests and reply checks)."""
    return [f"{_where(e)}: {_short(e.message)}" for e in validator(name).iter_errors(msg)]


def _short(text: str) -> str:
    return text if len(text) < 200 else text[:200] + "…"


def reply_fields(reply_schema: str, fields) -> list[tuple[str, ...]] | None:
    """A request's ``fields`` (the reply's top-level fields to send, ``check.ok``-style paths one level down)
    checked against the reply's schema; None when the request has none. ``id`` is always sent."""
    if fields is None:
        return None
    docs, _ = _load()
    top = docs[reply_schema].get("properties", {})
    out = [("id",)]
    for i, f in enumerate(fields):
        head, _, sub = f.partition(".")
        if head not in top:
            raise BadRequest(f"fields[{i}]: {head!r} is not a field of {reply_schema}; known: {sorted(top)}")
        if sub:
            inner = _properties(docs, top[head])
            if sub not in inner:
                raise BadRequest(f"fields[{i}]: {sub!r} is not a field of {head}; known: {sorted(inner)}")
        out.append((head, sub) if sub else (head,))
    return out


def _properties(docs: dict, field: dict) -> dict:
    """The properties of an object field, or of the items of a list of objects (``demos.id``), by ``$ref`` or
    inline."""
    if field.get("type") == "array" and isinstance(field.get("items"), dict):
        field = field["items"]
    ref = field.get("$ref", "")
    if ref.endswith(".json"):
        return docs[ref.removesuffix(".json")].get("properties", {})
    return field.get("properties", {})


def select(reply: dict, fields: list[tuple[str, ...]]) -> dict:
    """The reply with only ``fields`` (paths from :func:`reply_fields`): ``check.ok`` picks from an object,
    ``demos.id`` from each item of a list."""
    out: dict = {}
    subs: dict[str, list[str]] = {}
    for path in fields:
        if path[0] not in reply:
            continue
        if len(path) == 1:
            out[path[0]] = reply[path[0]]
        else:
            subs.setdefault(path[0], []).append(path[1])
    for head, names in subs.items():
        if head in out:                       # the whole field was asked for as well
            continue
        v = reply[head]
        if isinstance(v, dict):
            out[head] = {k: v[k] for k in names if k in v}
        elif isinstance(v, list):
            out[head] = [{k: item[k] for k in names if k in item} if isinstance(item, dict) else item
                         for item in v]
    return out
