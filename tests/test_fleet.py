"""A fleet on one Zenoh network: a router (motiond router), three daemons in client mode in their own
namespaces and data directories (one with a simulated panda), discovery, kill -9, shared models."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from daemon import codec
from daemon.cli import fleet
from daemon.client import Client
from tests.conftest import endpoint, reach_demo

NAMESPACES = {"a": "lab/a/motiond", "b": "lab/b/motiond", "c": "lab/c/motiond"}


def start(args, tmp_path, name):
    log = open(tmp_path / f"{name}.log", "w")
    return subprocess.Popen([sys.executable, "-m", "daemon", *args], stdout=log, stderr=subprocess.STDOUT,
                            cwd=str(tmp_path))


def listening(ep: str) -> bool:
    """Whether something accepts TCP connections at a ``tcp/host:port`` endpoint."""
    import socket
    host, port = ep.removeprefix("tcp/").rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), 1).close()
        return True
    except OSError:
        return False


def wait_until(fn, timeout=30.0, step=0.2):
    deadline = time.time() + timeout
    while time.time() < deadline:
        v = fn()
        if v:
            return v
        time.sleep(step)
    return fn()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet")
    ep = endpoint()
    procs = {"router": start(["router", "--listen", ep], tmp, "router")}
    # the router listens once its interpreter is up (seconds on a loaded machine): wait for it, not a fixed time
    assert wait_until(lambda: listening(ep), 30), "the router did not come up"
    for name, ns in NAMESPACES.items():
        extra = ["--simulate", "panda"] if name == "c" else []
        procs[name] = start(["run", "--mode", "client", "--connect", ep, "--namespace", ns, "--name", name,
                             "--data-dir", str(tmp / name), "--rerun", "off", *extra], tmp, name)
    c = Client([ep], namespace=NAMESPACES["a"], timeout=60)
    try:
        assert wait_until(lambda: len(fleet(c, timeout=1.0)) == 3, 60), [p.poll() for p in procs.values()]
        yield c, procs, ep
    finally:
        c.close()
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_fleet_lists_every_daemon_and_what_it_offers(lab):
    c, procs, ep = lab
    daemons = {d["name"]: d for d in fleet(c)}
    assert {n: d["namespace"] for n, d in daemons.items()} == NAMESPACES
    assert "dmp" in daemons["a"]["learners"] and "panda" in daemons["c"]["robots"]
    out = subprocess.run([sys.executable, "-m", "daemon", "fleet", "--connect", ep, "--json"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and {d["name"] for d in __import__("json").loads(out.stdout)} == {"a", "b", "c"}
    # each namespace is its own daemon: a demo added in a is not in b
    c.call("demos/add", {**reach_demo(n=2), "label": "only-a"})
    assert all(d.get("label") != "only-a" for d in c.call("demos/list", namespace=NAMESPACES["b"])["demos"])


def test_a_model_learned_on_a_plans_identically_on_b(lab):
    c, procs, ep = lab
    a, b = NAMESPACES["a"], NAMESPACES["b"]
    did = c.call("demos/add", reach_demo(n=3), namespace=a)["id"]
    model = c.call("learn", {"learner": "dmp", "demos": [did]}, namespace=a)["model"]
    out = subprocess.run([sys.executable, "-m", "daemon", "models", "copy", model["id"], "--from", a, "--to", b,
                          "--connect", ep], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    copied = out.stdout.split(" as ")[1].split()[0]
    summary = c.call("models/get", {"id": copied}, namespace=b)["model"]
    assert summary["imported"] == {"id": model["id"], "namespace": a} and summary["demos"] == [did]
    req = {"goal": [0.5, 0.2, -0.3], "duration": 2.0}
    pa = codec.decode_arrays(c.call("plan", {**req, "model": model["id"]}, namespace=a))
    pb = codec.decode_arrays(c.call("plan", {**req, "model": copied}, namespace=b))
    assert np.array_equal(pa["positions"], pb["positions"]) and np.array_equal(pa["t"], pb["t"])


def test_a_library_updated_on_b_from_as_export_equals_a_batch_build(lab):
    c, procs, ep = lab
    a, b = NAMESPACES["a"], NAMESPACES["b"]
    rng = np.random.default_rng(3)
    demos = []
    for i in range(8):
        d = reach_demo(n=2)
        d["positions"] = d["positions"] * (1 + 0.2 * rng.standard_normal(2))
        demos.append({**d, "label": "reach" if i % 2 else "wide"})
    on_a = [c.call("demos/add", d, namespace=a)["id"] for d in demos[:5]]
    on_b = [c.call("demos/add", d, namespace=b)["id"] for d in demos[5:]]
    lib = c.call("learn", {"learner": "motion_library", "demos": on_a}, namespace=a)["model"]
    exported = c.call("models/get", {"id": lib["id"]}, namespace=a)
    put = c.call("models/put", {"model": exported["model"], "data": exported["data"]}, namespace=b)["model"]
    updated = c.call("models/update", {"id": put["id"], "demos": on_b}, namespace=b)["model"]
    all_on_a = on_a + [c.call("demos/add", d, namespace=a)["id"] for d in demos[5:]]
    # the recogniser's kernel length scale is fixed by the first fit (5 demos) and kept by every update: the batch
    # build it equals is the one at that scale (its own default, from 8 demos, is another feature map)
    scale = codec.decode_arrays(exported["data"])["kern"]["scale"]
    batch = c.call("learn", {"learner": "motion_library", "demos": all_on_a, "params": {"kernel_scale": scale}},
                   namespace=a)["model"]
    x = codec.decode_arrays(c.call("models/get", {"id": updated["id"]}, namespace=b)["data"])
    y = codec.decode_arrays(c.call("models/get", {"id": batch["id"]}, namespace=a)["data"])
    assert x["N"] == y["N"] == 8 and sorted(x["labels"]) == sorted(y["labels"])
    order = [x["labels"].index(label) for label in y["labels"]]          # labels in the order each first saw
    for key in ("mean", "scatter", "within", "norm_mean", "duration_mean", "pos_mean", "pos_within"):
        assert np.allclose(x[key], y[key], rtol=1e-9, atol=1e-12), key
    for key in ("label_count", "label_mean", "label_norm", "label_offset", "label_duration"):
        assert np.allclose(np.asarray(x[key])[order], y[key], rtol=1e-9, atol=1e-12), key
    for key in ("scale", "mean", "within"):                              # every statistic the recogniser uses
        assert np.allclose(np.asarray(x["kern"][key])[order] if key == "mean" else x["kern"][key], y["kern"][key],
                           rtol=1e-9, atol=1e-12), f"kern.{key}"
    for d in demos[:2]:          # and so the same answer and distances
        q = {"demo": {"t": d["t"], "joint_names": d["joint_names"], "positions": d["positions"]}}
        ra = c.call("recognize", {**q, "model": batch["id"]}, namespace=a)
        rb = c.call("recognize", {**q, "model": updated["id"]}, namespace=b)
        assert ra["label"] == rb["label"], (ra, rb)
        sa, sb = ({e["label"]: e["distance"] for e in r["scores"]} for r in (ra, rb))
        assert sa.keys() == sb.keys() and all(np.isclose(sa[k], sb[k], rtol=1e-6) for k in sa), (sa, sb)


def test_a_daemon_killed_with_sigkill_leaves_the_fleet_within_the_lease(lab):
    """Zenoh's lease (3 s in motiond's default config; Zenoh's own is 10 s) bounds how long a dead daemon is
    listed; the others announce it on their events as daemon_left."""
    c, procs, ep = lab
    left = []
    sub = c.bus.subscribe(f"{NAMESPACES['a']}/events", lambda p, k: left.append(codec.unpack(p, 1 << 20)))
    time.sleep(0.3)
    t0 = time.time()
    os.kill(procs["b"].pid, signal.SIGKILL)
    assert wait_until(lambda: {d["name"] for d in fleet(c, timeout=0.5)} == {"a", "c"}, 15.0, 0.1)
    gone = time.time() - t0
    print(f"kill -9: gone from the fleet after {gone:.2f} s")
    assert gone < 8.0, f"listed {gone:.1f} s after kill -9"
    assert wait_until(lambda: any(e.get("event") == "daemon_left" and e.get("daemon") == "b" for e in left), 5.0)
    c.bus.unsubscribe(sub)


def test_a_second_daemon_in_a_namespace_is_refused_and_names_the_first(lab, tmp_path):
    """Two daemons in one namespace both ran every execute and stored every demo; the second one now refuses to
    start, across the router, naming the daemon that holds the namespace (its liveliness token)."""
    c, procs, ep = lab
    out = subprocess.run([sys.executable, "-m", "daemon", "run", "--mode", "client", "--connect", ep, "--namespace",
                          NAMESPACES["a"], "--name", "intruder", "--data-dir", str(tmp_path / "intruder"), "--rerun", "off"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, (out.returncode, out.stderr[-800:])
    assert "already served by daemon a" in out.stderr and "Traceback" not in out.stderr
    assert {d["name"] for d in fleet(c)} >= {"a", "c"} and "intruder" not in {d["name"] for d in fleet(c)}


def test_the_router_is_not_an_open_door_by_default(tmp_path):
    """`motiond router --listen tcp/0.0.0.0:P` let any anonymous client call every daemon behind it; now it refuses
    without users or an ACL unless told --open (loopback stays fine: tests/the fixture above)."""
    ep = f"tcp/0.0.0.0:{endpoint().rsplit(':', 1)[1]}"
    out = subprocess.run([sys.executable, "-m", "daemon", "router", "--listen", ep], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "without users or an access-control list" in out.stderr, out.stderr[-500:]
    assert "--open" in out.stderr and "Traceback" not in out.stderr
