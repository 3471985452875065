"""Nested lists of floats read from a request's msgpack bytes as typed arrays (daemon/float_rows.py): the same
fields, values and refusals as msgpack's decode followed by numpy's, for every layout a client may send."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon import codec, float_rows, schemas
from daemon.errors import BadRequest, TooLarge

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
CHECK = schemas.array_paths("CheckRequest")


def check_request(t, positions, **more) -> bytes:
    return msgpack.packb({"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": positions},
                          **more})


def both(data: bytes):
    """(the decode with array fields, the decode without), or the BadRequest/TooLarge texts of each."""
    out = []
    for arrays in (CHECK, None):
        try:
            out.append(codec.unpack(data, 1 << 26, arrays=arrays))
        except (BadRequest, TooLarge) as e:
            out.append((type(e).__name__, e.message))
    return out


def same_fields(fast, slow) -> None:
    """The two decodes mean the same: equal values, an array field as the same numbers (and dimensions)."""
    if isinstance(slow, tuple) or isinstance(fast, tuple):
        assert fast == slow
        return
    assert fast.keys() == slow.keys()
    for k in slow:
        if k == "trajectory":
            for f in slow[k]:
                a, b = fast[k][f], slow[k][f]
                if f in ("t", "positions") and codec.is_typed_array(a):
                    want = codec.as_array(b, f)
                    got = codec.as_array(a, f)
                    assert got.shape == want.shape and np.array_equal(got, want), f
                else:
                    assert a == b, f
        else:
            assert fast[k] == slow[k], k


def test_a_trajectorys_nested_lists_arrive_as_the_typed_arrays_the_client_could_have_sent():
    t = np.linspace(0, 6, 601)
    X = np.random.default_rng(0).uniform(-2, 2, (601, 7))
    fast = codec.unpack(check_request(t.tolist(), X.tolist()), 1 << 26, arrays=CHECK)
    traj = fast["trajectory"]
    assert traj["t"]["shape"] == [601] and traj["positions"]["shape"] == [601, 7]
    assert np.array_equal(codec.as_array(traj["t"], "t"), t)
    assert np.array_equal(codec.as_array(traj["positions"], "positions"), X)
    assert traj["joint_names"] == PANDA and fast["robot"] == "panda"
    # what does not pass through an array field stays as msgpack decodes it: a goal, joint names, obstacles
    plan = msgpack.packb({"model": "m-1", "goal": X[0].tolist(), "obstacles": [
        {"shape": "mesh", "vertices": X[:40, :3].tolist()}, {"shape": "box", "size": [0.1] * 3}]})
    got = codec.unpack(plan, 1 << 26, arrays=schemas.array_paths("PlanRequest"))
    assert got["goal"] == X[0].tolist() and got["obstacles"][1] == {"shape": "box", "size": [0.1] * 3}
    assert np.array_equal(codec.as_array(got["obstacles"][0]["vertices"], "v"), X[:40, :3])


def test_a_check_with_nested_lists_answers_as_the_same_check_with_typed_arrays(client):
    t = np.linspace(0, 3, 301)
    home = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])
    s = t / 3.0
    X = home + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [0.3, 0.2, 0, 0.2, 0, 0.1, 0])    # from rest, to rest
    typed = client.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X}})
    lists = client.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t.tolist(),
                                                                    "positions": X.tolist()}})
    typed.pop("seconds"), lists.pop("seconds")
    assert lists == typed and typed["ok"], typed


def test_only_the_schemas_array_fields_are_read_as_arrays():
    assert {("trajectory", "t"), ("trajectory", "positions"), ("obstacles", None, "vertices")} <= CHECK[0]
    assert not any(p[-1] in ("joint_names", "data", "size", "robot") for p in CHECK[0])
    assert ("trajectory",) in CHECK[1] and ("obstacles", None) not in CHECK[1]      # maps only lead there


#: what a row's or a time's value may be on the wire: a float64 (the fast layout), or what breaks it
_NUMBER = st.one_of(st.integers(-200, 200), st.integers(-2**40, 2**40), st.just(float("nan")),
                    st.just(float("inf")), st.just("1.5"), st.none(), st.just([1.0]))


@settings(max_examples=150, deadline=None)
@given(rows=st.integers(0, 70), cols=st.sampled_from([1, 3, 7, 15, 16]), data=st.data())
def test_every_layout_decodes_to_what_msgpack_and_numpy_make_of_it(rows, cols, data):
    """Floats only, an integer or a float32 among them, NaN, a string, ragged rows, rows of 16 (an array16
    header), fewer than MIN_ROWS rows: the fast decode and the plain one agree on the fields or on the refusal."""
    X = [[data.draw(st.floats(-1e3, 1e3)) for _ in range(cols)] for _ in range(rows)]
    t = [data.draw(st.floats(-1e3, 1e3)) for _ in range(rows)]
    where = data.draw(st.sampled_from(["", "t", "positions"])) if rows else ""    # one value that breaks the layout
    if where == "t":
        t[data.draw(st.integers(0, rows - 1))] = data.draw(_NUMBER)
    elif where == "positions":
        X[data.draw(st.integers(0, rows - 1))][data.draw(st.integers(0, cols - 1))] = data.draw(_NUMBER)
    ragged = rows and data.draw(st.integers(0, 5)) == 0
    if ragged:
        X[data.draw(st.integers(0, rows - 1))].append(0.5)                 # a ragged row
    use_single = data.draw(st.integers(0, 5)) == 0                         # a client packing float32s
    payload = msgpack.packb({"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X}},
                            use_single_float=use_single)
    fast, slow = both(payload)
    same_fields(fast, slow)
    regular = rows >= float_rows.MIN_ROWS and not use_single
    if not isinstance(slow, tuple):
        schemas.check("CheckRequest", fast)
        assert codec.is_typed_array(fast["trajectory"]["t"]) == (regular and where != "t")
        assert codec.is_typed_array(fast["trajectory"]["positions"]) == (
            regular and where != "positions" and not ragged and cols <= 15)


def test_broken_bytes_are_refused_as_msgpack_refuses_them():
    X = np.random.default_rng(1).uniform(-1, 1, (40, 7))
    whole = check_request(np.linspace(0, 1, 40).tolist(), X.tolist())
    for cut in list(range(1, 60)) + list(range(60, len(whole), 97)) + [len(whole) - 1]:
        fast, slow = both(whole[:cut])
        assert isinstance(fast, tuple) and isinstance(slow, tuple), cut
        assert "not decodable" in fast[1], (cut, fast)
    fast, slow = both(whole + b"\x00")                                    # a byte after the map
    assert "not decodable" in fast[1] and "not decodable" in slow[1]
    fast, slow = both(msgpack.packb({1: 2, "trajectory": {}}))            # a key that is no string
    assert "not decodable" in fast[1] and "not decodable" in slow[1]
    lying = b"\x81\xaatrajectory\x81\xa9positions\xdd\xff\xff\xff\xff\x97"   # 4 G rows announced, none there
    fast, slow = both(lying + b"\x00" * 600)
    assert "not decodable" in fast[1] and "not decodable" in slow[1]


def test_the_decode_budget_still_counts_the_maps_and_lists_it_walks(monkeypatch):
    monkeypatch.setattr(codec, "MIN_CONTAINERS", 100)
    monkeypatch.setattr(codec, "BYTES_PER_CONTAINER", 1 << 30)
    few = check_request(list(np.linspace(0, 1, 40)), np.zeros((40, 3)).tolist(), obstacles=[{"shape": "box"}] * 90)
    assert len(codec.unpack(few, 1 << 26, arrays=CHECK)["obstacles"]) == 90
    many = check_request(list(np.linspace(0, 1, 40)), np.zeros((40, 3)).tolist(), obstacles=[{"shape": "box"}] * 200)
    for arrays in (CHECK, None):
        with pytest.raises(TooLarge, match="maps and arrays"):
            codec.unpack(many, 1 << 26, arrays=arrays)


def test_a_list_or_a_long_map_on_the_way_is_left_to_msgpack_whole(monkeypatch):
    """Only maps of at most MAX_WALKED keys are walked here on the way to an array field: a list of obstacles is
    one msgpack call (walking 200 obstacles' maps to reach a mesh's vertices cost 0.9 ms more), and so is a map
    of more keys than any request has."""
    walked = []
    real = float_rows._value
    monkeypatch.setattr(float_rows, "_value", lambda up, data, path, *a: (walked.append(path), real(up, data,
                                                                                                   path, *a))[1])
    mesh = {"shape": "mesh", "vertices": np.random.default_rng(2).uniform(-1, 1, (40, 3)).tolist()}
    payload = check_request(np.linspace(0, 1, 40).tolist(), np.zeros((40, 7)).tolist(), obstacles=[mesh] * 3)
    got = codec.unpack(payload, 1 << 26, arrays=CHECK)
    assert got["obstacles"] == [mesh] * 3 and codec.is_typed_array(got["trajectory"]["positions"])
    assert ("obstacles",) in walked and ("obstacles", None) not in walked
    walked.clear()
    wide = {f"k{i}": i for i in range(float_rows.MAX_WALKED)}
    wide["positions"] = np.zeros((40, 7)).tolist()
    got = codec.unpack(msgpack.packb({"trajectory": wide}), 1 << 26, arrays=CHECK)
    assert got["trajectory"]["positions"] == wide["positions"] and walked == [(), ("trajectory",)]


def test_a_request_without_long_lists_is_decoded_by_msgpack_alone(monkeypatch):
    """Typed arrays (or lists shorter than MIN_ROWS): msgpack's one call, as before, not the walk (3× its time)."""
    walked = []
    monkeypatch.setattr(float_rows, "_value", lambda *a: walked.append(a[2]))
    X = np.zeros((601, 7))
    got = codec.unpack(codec.pack({"robot": "panda", "trajectory": {"joint_names": PANDA, "t": np.arange(601.0),
                                                                     "positions": X}}), 1 << 26, arrays=CHECK)
    assert walked == [] and codec.is_typed_array(got["trajectory"]["positions"])
