import msgpack
import numpy as np
import pytest

from daemon import codec
from daemon.errors import BadRequest, TooLarge


def test_typed_array_round_trip():
    a = np.random.default_rng(0).normal(size=(1000, 7))
    msg = codec.unpack(codec.pack({"x": a}), 1 << 30)
    assert msg["x"]["dtype"] == "float64" and msg["x"]["shape"] == [1000, 7]
    assert np.array_equal(codec.as_array(msg["x"], "x"), a)


@pytest.mark.parametrize("arr", [np.arange(5, dtype=np.int32), np.ones(3, dtype=np.float32),
                                 np.array([True, False]), np.zeros((2, 0))])
def test_dtypes(arr):
    out = codec.as_array(codec.unpack(codec.pack({"a": arr}), 1 << 20)["a"], "a", finite=False, dtype=None)
    assert np.array_equal(out, arr.astype(out.dtype))


def test_nested_lists_accepted():
    assert codec.as_array([[1, 2], [3, 4]], "p", ndim=2, cols=2).shape == (2, 2)


@pytest.mark.parametrize("value, words", [
    ([[1, 2], [3]], "rectangular"),
    ([1, float("nan")], "NaN"),
    ([1, float("inf")], "NaN or inf"),
    ({"dtype": "complex", "shape": [1], "data": b"12345678"}, "unknown dtype"),
    ({"dtype": "float64", "shape": [2], "data": b"1234"}, "needs 16"),
    ("abc", "expected an array"),
])
def test_bad_arrays_name_the_field(value, words):
    with pytest.raises(BadRequest) as e:
        codec.as_array(value, "positions")
    assert "positions" in e.value.message and words in e.value.message


def test_unpack_errors():
    with pytest.raises(BadRequest, match="not decodable"):
        codec.unpack(b"\xc1\xc1", 100)
    with pytest.raises(BadRequest, match="expected a msgpack map"):
        codec.unpack(msgpack.packb([1, 2]), 100)
    with pytest.raises(TooLarge):
        codec.unpack(b"x" * 2000, 1024)
    assert codec.unpack(b"", 10) == {}


def test_a_request_structure_that_passed_is_not_walked_again_and_a_changed_value_is(monkeypatch):
    """schemas.check remembers the skeletons (binary data aside) of requests that passed: the same robot and joints
    with new typed-array data skip the jsonschema walk; any other value, or a wrong one, is validated in full."""
    from daemon import codec, schemas
    from daemon.errors import BadRequest
    walked = []
    real = schemas._validate
    monkeypatch.setattr(schemas, "_validate", lambda name, msg: (walked.append(name), real(name, msg)))
    monkeypatch.setattr(schemas, "_PASSED", {})

    def request(X, robot="panda", names=None):
        names = names or [f"panda_joint{i}" for i in range(1, 8)]
        return codec.unpack(codec.pack({"robot": robot, "trajectory": {
            "joint_names": names, "t": np.linspace(0, 1, len(X)), "positions": X}}), 1 << 24)
    X = np.zeros((50, 7))
    schemas.check("CheckRequest", request(X))
    schemas.check("CheckRequest", request(X + 0.1))             # new data, same structure: not walked
    assert walked == ["CheckRequest"]
    schemas.check("CheckRequest", request(X, robot="ur5"))       # another value: walked
    assert len(walked) == 2
    with pytest.raises(BadRequest, match="robot"):
        schemas.check("CheckRequest", request(X, robot="a/b"))   # refused (key-unsafe), each time
    with pytest.raises(BadRequest, match="robot"):
        schemas.check("CheckRequest", request(X, robot="a/b"))
    with pytest.raises(BadRequest, match="joint_names"):
        schemas.check("CheckRequest", request(X, names=[1] * 7))
    # the lists of an array field (any list passes there: schemas.array_paths) are left out of the skeleton
    big = {"robot": "panda", "trajectory": {"joint_names": ["a"], "t": list(range(300)), "positions": [[0]] * 300}}
    schemas.check("CheckRequest", big)
    schemas.check("CheckRequest", big)
    assert walked.count("CheckRequest") == 6
    many = {**big, "obstacles": [{"shape": "sphere", "size": [0.1]}] * 120}
    schemas.check("CheckRequest", many)
    schemas.check("CheckRequest", many)                          # more values than a skeleton keeps: walked
    assert walked.count("CheckRequest") == 8


def test_nested_lists_are_validated_without_a_refused_typed_array_match(monkeypatch):
    """A trajectory sent as nested lists (a C or JSON client) passes validation without any error being built on
    the way: a refused anyOf branch had jsonschema write the whole list into an error text (3 ms for 601 × 7).
    Where a branch is refused (execute's plan: an id or a trajectory), its text names the value briefly."""
    import jsonschema

    from daemon import schemas
    built = []
    real = jsonschema.exceptions.ValidationError.__init__

    def counting(self, message, *a, **k):
        built.append(len(message))
        real(self, message, *a, **k)
    monkeypatch.setattr(jsonschema.exceptions.ValidationError, "__init__", counting)
    names = [f"panda_joint{i}" for i in range(1, 8)]
    traj = {"joint_names": names, "t": np.linspace(0, 6, 601).tolist(), "positions": np.zeros((601, 7)).tolist()}
    schemas.check("CheckRequest", {"robot": "panda", "trajectory": traj})
    assert built == []
    schemas.check("ExecuteRequest", {"target": "panda", "plan": traj})       # the id branch refuses it
    assert built and max(built) < 200
    with pytest.raises(BadRequest, match=r"trajectory.positions: 'x' is not of type"):
        schemas.check("CheckRequest", {"robot": "panda", "trajectory": {**traj, "positions": "x"}})
    with pytest.raises(BadRequest, match=r"^robot: \[0, 0, 0, 0, ...\] is not of type 'string'$"):
        schemas.check("CheckRequest", {"robot": [0] * 100_000, "trajectory": traj})


def test_the_tall_array_reductions_are_numpys():
    """daemon.tall reduces tall, narrow arrays on their transposed copy (numpy's own loops there were 4× slower):
    the same values as numpy's reductions, columns and rows, whatever the array's layout."""
    from daemon import tall
    rng = np.random.default_rng(2)
    for A in (rng.normal(size=(601, 7)), rng.normal(size=(7, 601)).T, rng.normal(size=(3, 1)), rng.normal(size=(1000, 9))[::2]):
        for reduce in (np.max, np.min):
            np.testing.assert_array_equal(tall.columns(reduce, A), reduce(A, axis=0))
            np.testing.assert_array_equal(tall.rows(reduce, A), reduce(A, axis=1))
        np.testing.assert_allclose(tall.columns(np.mean, A), A.mean(axis=0), rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(tall.rows(np.any, A > 1.5), (A > 1.5).any(axis=1))


def test_the_fast_value_check_agrees_with_the_walk_that_names_the_bad_value():
    """check_values's first pass (level by level, numeric lists at once by numpy, no paths) refuses exactly what
    the walk that names each value refuses: NaN/inf anywhere, strings over MAX_STRING, nesting past MAX_DEPTH,
    extension types, typed-array maps that are not ones — on random nested payloads."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    scalars = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**70, 2**70), st.booleans(),
                        st.none(), st.text(max_size=3), st.just("n" * (codec.MAX_STRING + 1)), st.just("nan"),
                        st.binary(max_size=4), st.just(msgpack.ExtType(1, b"")),
                        st.just({"dtype": "f8", "shape": [2], "data": b"\0" * 16}),
                        st.just({"dtype": "f8", "shape": [3], "data": b"\0" * 16}))
    values = st.recursive(scalars, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                          st.dictionaries(st.text(max_size=2), kids, max_size=3),
                                                          st.lists(st.lists(st.floats(), min_size=2, max_size=2),
                                                                   max_size=3)), max_leaves=30)

    def deep(v, n):
        for _ in range(n):
            v = [v]
        return v

    @settings(max_examples=400, deadline=None)
    @given(values, st.integers(0, 34))
    def agree(v, nest):
        payload = {"x": deep(v, nest)}
        try:
            codec._name_the_bad_value(payload, "payload")
            want = None
        except BadRequest as e:
            want = e.message
        try:
            codec.check_values(payload)
            got = None
        except BadRequest as e:
            got = e.message
        assert (got is None) == (want is None), (payload, got, want)
        if want is not None:
            assert got == want
    agree()


def test_a_payload_of_millions_of_tiny_containers_is_refused_while_decoding():
    """Issue 40: {"x": [{}] * N} took 0.64–4.97 s to decode and check for N = 0.25–2 M on every service, a 32 MB
    scene/set got no reply in 10 s. Decoding now counts maps and arrays as they are made (msgpack's hooks) and
    stops at one per 16 bytes (+ 10 000); JSON counts its brackets before parsing. A trajectory of nested rows
    stays far inside the budget."""
    import json
    for n in (250_000, 2_000_000):
        with pytest.raises(TooLarge, match="maps and arrays"):
            codec.unpack(msgpack.packb({"x": [{}] * n}), 64 << 20)
        with pytest.raises(TooLarge, match="objects and arrays"):
            codec.json_to_msgpack(json.dumps({"x": [[]] * n}).encode())
    rows = np.random.default_rng(0).random((100_000, 7)).tolist()
    assert len(codec.unpack(msgpack.packb({"positions": rows}), 64 << 20)["positions"]) == 100_000
    vertices = np.random.default_rng(0).random((50_000, 3)).tolist()
    assert len(codec.unpack(codec.json_to_msgpack(json.dumps({"v": vertices}).encode()), 64 << 20)["v"]) == 50_000


def test_an_obstacle_that_passed_is_not_walked_again_and_a_bad_one_is_named_among_known_ones(monkeypatch):
    """A client sends the same obstacles with every check and plan: 200 took 80 ms of jsonschema walk each time.
    A map item that passed an ``items`` subschema passes again without its walk; a changed or wrong one is
    walked and refused by its index, even among items that passed; another subschema (scene/set's) walks it."""
    from daemon import schemas
    from daemon.errors import BadRequest
    monkeypatch.setattr(schemas, "_ITEMS_PASSED", {})
    monkeypatch.setattr(schemas, "_PASSED", {})
    boxes = [{"name": f"b{i}", "shape": "box", "size": [0.02, 0.02, 0.02],
              "pose": {"position": [3.0, 0.05 * i, 0.1], "orientation": [0, 0, 0, 1]}} for i in range(300)]
    traj = {"joint_names": ["a"], "t": list(range(300)), "positions": [[0]] * 300}    # walked each time
    cls = type(schemas.validator("CheckRequest"))
    real, descents = cls.descend, [0]

    def counted(self, *a, **kw):
        descents[0] += 1
        return real(self, *a, **kw)
    monkeypatch.setattr(cls, "descend", counted)
    schemas.check("CheckRequest", {"robot": "panda", "trajectory": traj, "obstacles": boxes})
    first, walked = len(schemas._ITEMS_PASSED), descents[0]
    assert first >= 300 and walked > 3000
    schemas.check("CheckRequest", {"robot": "panda", "trajectory": traj, "obstacles": boxes})
    assert len(schemas._ITEMS_PASSED) == first                    # nothing new: every box passed before
    assert descents[0] - walked < walked / 3, (walked, descents[0] - walked)    # the trajectory's walk only
    wrong = [*boxes[:150], {**boxes[150], "shape": "blob"}, *boxes[151:]]
    with pytest.raises(BadRequest, match=r"obstacles\[150\]"):
        schemas.check("CheckRequest", {"robot": "panda", "trajectory": traj, "obstacles": wrong})
    with pytest.raises(BadRequest, match=r"obstacles\[150\]"):    # and again: a refusal is never remembered
        schemas.check("CheckRequest", {"robot": "panda", "trajectory": traj, "obstacles": wrong})
    schemas.check("SceneSet", {"obstacles": boxes[:5]})
    assert len(schemas._ITEMS_PASSED) > first                     # scene/set's own subschema walked them


def test_short_lists_are_checked_item_by_item_not_by_a_numpy_call_each(monkeypatch):
    """An obstacle's size, position and orientation are lists of 1–4 numbers. check_values read each as a numpy
    array (~3 µs a call), and the list of obstacles too (an object array of 200 maps): 601 calls and 1.6 ms of
    a check's decoding, 0.5 ms without. A long list of numbers or rows (a trajectory's) still goes to numpy at
    once; a NaN in a short one is still named."""
    calls = []
    real = codec._numeric_block
    monkeypatch.setattr(codec, "_numeric_block", lambda v, depth: calls.append(len(v)) or real(v, depth))
    obstacles = [{"name": f"b{i}", "shape": "box", "size": [0.02, 0.02, 0.02],
                  "pose": {"position": [0.6, 0.05 * i, 0.1], "orientation": [0, 0, 0, 1]}} for i in range(200)]
    rows = np.random.default_rng(0).normal(size=(601, 7)).tolist()
    codec.check_values({"robot": "panda", "obstacles": obstacles, "trajectory": {"positions": rows}})
    assert calls == [601], calls                 # the trajectory at once; no call for a short list
    obstacles[123]["pose"]["position"][1] = float("nan")
    with pytest.raises(BadRequest, match=r"obstacles\[123\]\.pose\.position\[1\]: nan is not a finite number"):
        codec.check_values({"obstacles": obstacles}, "payload")


def test_a_list_checked_at_decoding_is_converted_once_and_numbers_sent_as_strings_or_booleans_are_refused():
    """The value check reads a trajectory's nested lists as one numpy array; as_array takes that array instead
    of converting the lists again (601 × 7 rows: 0.12 ms a conversion; the check handler 1.15 → 0.84 ms), once
    (a second call converts anew, so two callers never share one array), and nothing is kept past the request.
    numpy also reads "1.5" and true as numbers: before, a trajectory of strings was planned and checked."""
    rows = np.random.default_rng(1).normal(size=(601, 7))
    msg = codec.unpack(codec.pack({"t": rows[:, 0].tolist(), "positions": rows.tolist()}), 1 << 30)
    assert len(codec._kept.arrays) == 2                  # t and positions, as the check built them
    first = codec.as_array(msg["positions"], "positions", ndim=2)
    np.testing.assert_array_equal(first, rows)
    assert len(codec._kept.arrays) == 1
    again = codec.as_array(msg["positions"], "positions", ndim=2)
    assert again is not first and np.array_equal(again, first)
    codec.forget()
    assert codec._kept.arrays is None
    np.testing.assert_array_equal(codec.as_array(msg["t"], "t", ndim=1), rows[:, 0])   # converted anew
    for bad, what in (([["0.1", "0.2"]], "strings"), ([[True, False]], "booleans"), ([[None, 1.0]], "strings or")):
        with pytest.raises(BadRequest, match=f"positions: expected an array of numbers, got {what}"):
            codec.as_array(bad, "positions")


def test_a_messages_long_lists_are_freed_in_pieces_unless_something_else_holds_them(monkeypatch):
    """Freeing a decoded message frees every row and number of its lists at once, the GIL held: 29 MB of
    nested lists took 82 ms beside a real-time thread (2.8 ms at worst in pieces). release() empties in
    pieces only the long lists nothing else holds; a list something still holds (the scene, a reply) stays."""
    calls = []
    monkeypatch.setattr(codec, "checkpoint", lambda: calls.append(1))
    n = 3 * codec.ROWS_AT_ONCE + 5
    msg = codec.unpack(codec.pack({"a": {"rows": [[0.5] * 7] * n}, "held": [[1.0, 2.0]] * n,
                                   "flat": [0.25] * (9 * 8 * codec.ROWS_AT_ONCE), "short": [[1.0]] * 40}), 1 << 30)
    held = msg["held"]
    codec.release(msg)
    assert len(msg["a"]["rows"]) <= codec.ROWS_AT_ONCE and len(msg["flat"]) <= 8 * codec.ROWS_AT_ONCE
    assert len(calls) >= 3 + 8
    assert len(held) == n and held[-1] == [1.0, 2.0]          # another holder: left whole
    assert len(msg["short"]) == 40


def test_the_meshes_the_scene_keeps_are_whole_after_the_big_request_that_added_them(client):
    """The scene keeps the obstacles a request sent; freeing a big request (1 MB and more) in pieces must not
    empty them."""
    from daemon import handoff
    rng = np.random.default_rng(3)
    clouds = [(0.05 * rng.normal(size=(10_000, 3)) + [0.5, 0.5 + 0.2 * k, 0.9]).tolist() for k in range(4)]
    request = {"obstacles": [{"name": f"cloud{k}", "shape": "mesh", "vertices": v,
                              "pose": {"position": [0, 0, 0], "orientation": [0, 0, 0, 1]}}
                             for k, v in enumerate(clouds)]}
    assert len(codec.pack(request)) >= handoff.BIG_PAYLOAD
    client.call("scene/add", request)
    got = {o["name"]: o for o in client.call("scene/get")["obstacles"]}
    for k, v in enumerate(clouds):
        np.testing.assert_allclose(codec.as_array(got[f"cloud{k}"]["vertices"], "vertices"), v)
