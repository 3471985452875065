"""The security recipes of docs/recipes/, as they are written: users + an access-control policy (a viewer
may plan, check and read; an operator may also execute and delete), and TLS with a certificate made here."""

import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from daemon.client import Client, NoReply
from tests.conftest import endpoint, free_port, start_daemon
from tests.test_safe_execution import DEFAULT, PANDA, Progress, quintic

RECIPES = Path(__file__).resolve().parents[1] / "docs" / "recipes"


def recipe(name: str, out: Path, **values) -> Path:
    text = (RECIPES / name).read_text()
    for k, v in values.items():
        text = text.replace("${" + k + "}", str(v))
    assert "${" not in text, f"{name}: a placeholder is left"
    out.write_text(text)
    return out


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("acl")
    ep = endpoint()
    (tmp / "users.txt").write_text("viewer:view-pass\noperator:op-pass\n")
    conf = recipe("acl-viewer-operator.json5", tmp / "daemon.json5", LISTEN=ep, DAEMON_PASSWORD="daemon-pass",
                  USERS=tmp / "users.txt")
    users = {who: recipe("client-user.json5", tmp / f"{who}.json5", USER=who, PASSWORD=pw)
             for who, pw in (("viewer", "view-pass"), ("operator", "op-pass"), ("stranger", "guess"))}
    d, _ = start_daemon(tmp / "data", ep=ep, zenoh_config=str(conf), simulate=["panda"])
    try:
        yield d, ep, users
    finally:
        d.stop()


def refused(c, service, msg):
    """True when the ACL dropped the query (nobody answers it)."""
    try:
        c.call(service, msg, timeout=3)
    except NoReply:
        return True
    return False


def test_a_viewer_plans_checks_and_reads_but_may_not_execute_or_delete(guarded):
    d, ep, users = guarded
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 1.0, 51)
    with Client([ep], zenoh_config=users["operator"], timeout=20) as op:
        demo = op.call("demos/add", {"robot": "panda", "joint_names": PANDA, "t": t, "positions": X})["id"]
        model = op.call("learn", {"learner": "dmp", "demos": [demo]})["model"]["id"]
    with Client([ep], zenoh_config=users["viewer"], timeout=20) as v:
        assert v.call("info")["protocol"] == 1
        assert v.call("demos/get", {"id": demo})["joint_names"] == PANDA
        plan = v.call("plan", {"model": model})
        assert plan["check"]["ok"]
        assert v.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X}})["ok"]
        assert refused(v, "execute", {"plan": plan["id"], "target": "panda"})
        assert refused(v, "demos/delete", {"id": demo})
        assert refused(v, "record/start", {"robot": "panda", "input": "joint"})
        for key in ("motiond/**", "motiond/demos/*", "motiond/*/delete"):      # wildcards walk past nothing
            replies = v.bus.get(key, msgpack.packb({"id": demo, "plan": plan["id"], "target": "panda"}), timeout=3)
            assert all(not ok and msgpack.unpackb(b)["code"] == "bad_request" for ok, b in replies)
    with Client([ep], zenoh_config=users["operator"], timeout=20) as op:
        assert op.call("demos/get", {"id": demo})["joint_names"] == PANDA            # nothing was deleted
        d.simulators["panda"].set_state(PANDA, list(DEFAULT))
        time.sleep(0.2)
        progress = Progress(op)
        op.call("execute", {"plan": plan["id"], "target": "panda"})                  # the operator may
        assert progress.final(30)["state"] == "done"
        assert op.call("demos/delete", {"id": demo})["id"] == demo


def test_nobody_without_a_password_connects(guarded):
    d, ep, users = guarded
    with pytest.raises(NoReply):
        Client([ep], zenoh_config=users["stranger"], timeout=3)
    with pytest.raises(NoReply):
        Client([ep], timeout=3)                                  # the plain default client


def make_certificates(tmp: Path) -> dict:
    """A CA and a certificate for localhost/127.0.0.1 signed by it (openssl)."""
    def ssl(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=str(tmp), timeout=60)
    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=motiond test CA")
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "daemon.key", "-out", "daemon.csr", "-subj", "/CN=localhost")
    (tmp / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ssl("x509", "-req", "-in", "daemon.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
        "daemon.pem", "-days", "2", "-extfile", "san.ext")
    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "other.key", "-out", "other.pem", "-days", "2",
        "-subj", "/CN=some other CA")
    return {k: tmp / v for k, v in (("ca", "ca.pem"), ("cert", "daemon.pem"), ("key", "daemon.key"),
                                    ("other", "other.pem"))}


def test_tls_between_machines_and_a_client_without_the_certificate(tmp_path):
    import shutil
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: the test makes its certificates with it")
    certs = make_certificates(tmp_path)
    ep = f"tls/localhost:{free_port()}"
    conf = recipe("tls-daemon.json5", tmp_path / "daemon.json5", LISTEN=ep, CERT=certs["cert"], KEY=certs["key"])
    trusted = recipe("tls-client.json5", tmp_path / "client.json5", CA=certs["ca"])
    stranger = recipe("tls-client.json5", tmp_path / "stranger.json5", CA=certs["other"])
    d, _ = start_daemon(tmp_path / "data", ep=ep, zenoh_config=str(conf))
    try:
        with Client([ep], zenoh_config=trusted, timeout=10) as c:
            assert c.call("info")["protocol"] == 1
            assert c.call("demos/add", {"joint_names": ["a"], "t": [0.0, 1.0, 2.0], "positions": [[0.0], [1.0], [2.0]]})
        with pytest.raises(NoReply):          # a certificate from another CA: the TLS handshake fails
            Client([ep], zenoh_config=stranger, timeout=3)
        with pytest.raises(NoReply):          # plain TCP to a TLS endpoint does not connect either
            Client([ep.replace("tls/", "tcp/")], timeout=3)
    finally:
        d.stop()
