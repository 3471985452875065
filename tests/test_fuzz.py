"""Fuzzing every service from its schema (hypothesis + hypothesis-jsonschema) against a running daemon.

Valid instances first, then field-wise mutations: wrong types, NaN and infinity, huge, negative and
65-dimensional typed-array shapes, long and key-breaking strings. Every reply must come (no timeout),
none may be ``internal``, and afterwards the daemon answers and the data it held is intact.
"""

import copy
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis_jsonschema import from_schema

from daemon import schemas
from daemon.client import Client
from daemon.services import Services
from tests.conftest import client_when_up, endpoint, seed

EXAMPLES = int(os.environ.get("MOTIOND_FUZZ_EXAMPLES", "10"))   # make test; 300 is the long run


def _memoise_merged_strategies() -> None:
    """hypothesis-jsonschema builds the strategy for each key of an object while drawing it (canonicalise, merge,
    from_schema: ``merged_as_strategies``), again on every draw: a third of generating a ``check`` request
    (3.6 -> 2.2 s for 10 examples). A strategy is an immutable description, so the same schemas get the same
    one. Left as it is where the function is not there with the keyword-only signature of 0.23."""
    import inspect
    import json

    import hypothesis_jsonschema._from_schema as impl
    merged = getattr(impl, "merged_as_strategies", None)
    if merged is None or getattr(merged, "memo", None) is not None or \
            list(inspect.signature(merged).parameters) != ["schemas", "alphabet", "custom_formats"]:
        return
    memo: dict = {}

    def memoised(schemas, *, alphabet, custom_formats):
        key = (json.dumps(schemas, sort_keys=True, default=repr), id(alphabet), id(custom_formats))
        if key not in memo:
            memo[key] = (merged(schemas, alphabet=alphabet, custom_formats=custom_formats), alphabet, custom_formats)
        return memo[key][0]          # alphabet and custom_formats are kept alive with it: their ids stay theirs
    memoised.memo = memo
    impl.merged_as_strategies = memoised


_memoise_merged_strategies()
PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = [0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398]


SERVICES = {**Services.TABLE, "robots/panda/describe": Services.PATTERNS["robots/*/describe"],
            "executions/e-00000000/cancel": Services.PATTERNS["executions/*/cancel"],
            "executions/e-00000000/retarget": Services.PATTERNS["executions/*/retarget"]}

BAD_STRINGS = ["", "#", "a?b", "a//b", "**", "*", "$x", "a" * 70_000, "\x00", "é" * 300]
BAD_NUMBERS = [math.nan, math.inf, -math.inf, 1e300, -1e300, 5e-324, 2**63, -(2**63), 1.5, -1]
BAD_ARRAYS = [
    {"dtype": "float64", "shape": [2**31, 2**31], "data": b""},
    {"dtype": "float64", "shape": [-1, 7], "data": b""},
    {"dtype": "float64", "shape": [1] * 65, "data": b"\0" * 8},
    {"dtype": "float64", "shape": [3], "data": b"\0" * 7},
    {"dtype": "complex128", "shape": [1], "data": b"\0" * 16},
    {"dtype": "float64", "shape": 3, "data": b"\0" * 24},
    {"dtype": "float64", "shape": [2, 7], "data": np.full(14, np.nan).tobytes()},
    [[1, 2], [3]], [[[[[[1]]]]]], [], [None], "1,2,3",
]
BAD_VALUES = BAD_STRINGS + BAD_NUMBERS + BAD_ARRAYS + [None, True, {}, {"a": {"b": {}}}, [[]] * 5]


# the daemon runs in a process of its own, so its memory is measured alone (hypothesis keeps what it generated)
# it ends as `motiond run` does (daemon/cli/serve.py): once the daemon has stopped, os._exit. The interpreter's own exit
# joins every worker-pool thread, so a request still computing holds the process (the likely reason this child
# outlived the test's 30 s once in a CI run); a stop that does not return still fails the test
CHILD = """
import faulthandler, os, signal, sys, threading
faulthandler.register(signal.SIGUSR1, all_threads=True)     # the test asks for every thread's stack if it hangs
from daemon.config import Config
from daemon.server import Daemon
cfg = Config.load(None, listen=[sys.argv[1]], data_dir=sys.argv[2], check_replies=True, rerun={"mode": "off"},
                  simulate=["panda"], sim_rate=50.0)
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
d = Daemon(cfg).start()
while not stop.wait(0.2):    # as motiond run's serve_forever: a SIGTERM delivered to another thread (zenoh's) does not
    pass                     # interrupt a wait without a timeout, and the handler only runs when the main thread does
d.stop()
sys.stdout.flush()
sys.stderr.flush()
os._exit(0)
"""


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    data = tmp_path_factory.mktemp("fuzz") / "data"
    ep = endpoint()
    err = tmp_path_factory.mktemp("fuzz-log") / "daemon.stderr"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, ep, str(data)], cwd=Path(__file__).resolve().parents[1],
                            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}, stderr=open(err, "w"))
    try:
        c = client_when_up(ep)
        ids = seed(c, library_demos=2, label="keep")
        plan = c.call("plan", {})["id"]
        SENT["pid"], SENT["data"] = proc.pid, data
        SENT["rss0"] = rss_mb()
        try:
            yield proc, c, {"demo": ids["demo"], "model": ids["model"], "plan": plan, "library": ids["library"],
                            "stroke": ids["strokes"][2]}
        finally:
            c.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            import signal
            proc.send_signal(signal.SIGUSR1)           # its threads' stacks into its stderr, then it goes
            time.sleep(1.0)
            proc.kill()
            proc.wait()
            raise AssertionError("the fuzzed daemon did not stop within 30 s of SIGTERM; its threads:\n"
                                 + err.read_text()[-6000:]) from None


SENT = {"requests": 0, "rss0": 0.0}


@pytest.fixture(autouse=True)
def _rss_trace(request):
    """``MOTIOND_FUZZ_RSS=1``: the daemon's RSS after each case (where memory grows)."""
    yield
    if os.environ.get("MOTIOND_FUZZ_RSS") and "pid" in SENT:
        print(f"\nrss {rss_mb():.0f} MB after {request.node.name} ({SENT['requests']} requests)")


def rss_mb() -> float:
    """The daemon process's resident memory [MB]."""
    with open(f"/proc/{SENT['pid']}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def send(c, service, msg):
    """One request; returns the error code or None. A missing reply or an ``internal`` one fails."""
    SENT["requests"] += 1
    try:
        payload = msgpack.packb(msg, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return "unsendable"
    replies = c.raw(service, payload, timeout=30)
    assert replies, f"no reply from {service} to {str(msg)[:300]}"
    ok, body = replies[0]
    if ok:
        return None
    try:
        err = msgpack.unpackb(body)
    except Exception:  # noqa: BLE001 - zenoh's own timeout text
        raise AssertionError(f"{service}: not a motiond error reply ({body[:200]!r}) to {str(msg)[:300]}") from None
    assert err["code"] != "internal", f"{service}: internal reply {err['message']!r} to {str(msg)[:500]}"
    assert isinstance(err.get("message"), str) and err["message"]
    return err["code"]


def paths(obj, prefix=()):
    """Every (path) to a value in a nested request."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:3]):
            yield from paths(v, prefix + (i,))


def mutate(obj, path, value):
    obj = copy.deepcopy(obj)
    if not path:
        return value
    cur = obj
    for p in path[:-1]:
        cur = cur[p]
    cur[path[-1]] = value
    return obj


VALID = {
    "demos/add": lambda ids: {"robot": "panda", "joint_names": PANDA, "t": np.linspace(0, 1, 20).tolist(),
                              "positions": [DEFAULT] * 20, "label": "x"},
    "learn": lambda ids: {"learner": "dmp", "demos": [ids["demo"]], "params": {"n_bases": 10}},
    "plan": lambda ids: {"model": ids["model"], "goal": DEFAULT, "duration": 1.0, "dt": 0.02,
                         "coupling": {"gamma": 100.0, "substep": 0.01},
                         "obstacles": [{"name": "b", "shape": "sphere", "size": [0.05],
                                        "pose": {"position": [0.5, 0, 0.5], "orientation": [0, 0, 0, 1]}}]},
    "check": lambda ids: {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": [0.0, 0.1],
                                                           "positions": [DEFAULT, DEFAULT]}},
    "ik": lambda ids: {"robot": "panda", "poses": [{"position": [0.4, 0, 0.4], "orientation": [1, 0, 0, 0]}]},
    "record/start": lambda ids: {"robot": "panda", "input": "pose", "source": "teleop", "label": "x"},
    "recognize": lambda ids: {"model": ids["library"], "demo": ids["stroke"], "fraction": 0.5, "d": 2,
                              "architecture": "groups", "groups": {"g": ["x", "y"]}},
    "execute": lambda ids: {"plan": {"joint_names": PANDA, "t": [0.0, 0.1], "positions": [DEFAULT, DEFAULT]},
                            "target": "panda"},
    "models/update": lambda ids: {"id": ids["library"], "demos": [ids["stroke"]]},
    "scene/add": lambda ids: {"obstacles": [{"name": "far", "shape": "box", "size": [0.1, 0.1, 0.1],
                                             "pose": {"position": [3, 3, 3], "orientation": [0, 0, 0, 1]}}]},
    "demos/get": lambda ids: {"id": ids["demo"]},
    "models/get": lambda ids: {"id": ids["model"]},
    "refine": lambda ids: {"model": ids["model"], "episodes": 5, "rollouts": 5, "seed": 1, "exploration": 0.05,
                           "request": {"duration": 1.0, "dt": 0.05},
                           "rewards": [{"term": "via", "t": 0.5, "point": DEFAULT, "tolerance": 0.05},
                                       {"term": "demo", "weight": 0.5}, {"term": "jerk", "scale": 10.0}]},
    "refine/start": lambda ids: {"model": ids["model"], "rollouts": 2, "request": {"dt": 0.05},
                                 "rewards": [{"term": "goal", "point": DEFAULT, "frame": "panda_hand_tcp"}]},
}
DESTRUCTIVE = {"demos/delete", "models/delete", "models/activate", "scene/set", "scene/remove"}


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_schema_instances_get_no_internal_reply(fuzzed, service):
    _, c, ids = fuzzed
    schema = {k: v for k, v in schemas.inline(SERVICES[service][0]).items() if k != "$schema"}

    @settings(max_examples=EXAMPLES, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(from_schema(schema))
    def run(msg):
        if service in DESTRUCTIVE and isinstance(msg, dict) and msg.get("id") in ids.values():
            return
        send(c, service, msg)
    run()


@pytest.mark.parametrize("service", sorted(VALID))
def test_field_mutations_get_bad_request_not_internal(fuzzed, service):
    _, c, ids = fuzzed
    base = VALID[service](ids)
    assert send(c, service, base) in (None, "conflict"), service        # the valid request works
    targets = [p for p in paths(base) if p]

    @settings(max_examples=EXAMPLES * 2, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(st.sampled_from(targets), st.sampled_from(BAD_VALUES))
    def run(path, value):
        send(c, service, mutate(base, path, value))
    run()


def test_after_fuzzing_the_daemon_answers_and_kept_its_data(fuzzed):
    """… and its memory stayed flat: at most 100 MB more after the run (issue 24: 526 → 782 MB over 21,000
    requests). ``MOTIOND_FUZZ_EXAMPLES=300`` is the long run."""
    proc, c, ids = fuzzed
    grown = rss_mb() - SENT["rss0"]
    store = sum(f.stat().st_size for f in SENT["data"].glob("motiond.db*")) / 1e6
    print(f"fuzz: {SENT['requests']} requests, RSS grew {grown:.0f} MB, the store is {store:.0f} MB")
    assert grown <= 100, (SENT, grown)
    assert c.call("info")["protocol"] == 1
    assert c.call("demos/get", {"id": ids["demo"]})["label"] == "keep"
    assert c.call("models/get", {"id": ids["model"]})["model"]["id"] == ids["model"]
