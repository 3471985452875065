"""The security recipes of docs/recipes/, as they are written: users + an access-control policy (a viewer
may plan, check and read; an operator may also execute and delete), and TLS with a certificate made here."""

import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from daemon.client import Client, NoReply
from daemon.config import Config
from daemon.server import Daemon
from tests.conftest import endpoint, free_port, start_daemon
from tests.test_safe_execution import DEFAULT, PANDA, Progress, quintic, sphere

RECIPES = Path(__file__).resolve().parents[1] / "docs" / "recipes"


def recipe(name: str, out: Path, **values) -> Path:
    text = (RECIPES / name).read_text()
    for k, v in values.items():
        text = text.replace("${" + k + "}", str(v))
    assert "${" not in text, f"{name}: a placeholder is left"
    out.write_text(text)
    return out


PASSWORDS = {"viewer": "view-pass", "operator": "op-pass", "bridge": "bridge-pass", "stranger": "guess"}


@pytest.fixture(scope="module", params=["direct", "router"])
def guarded(request, tmp_path_factory):
    """The allow-list recipe as shipped: on the daemon itself (clients connect to it), or on a `motiond router`
    with the daemon behind it as the user `motiond` in client mode."""
    tmp = tmp_path_factory.mktemp("acl")
    ep = endpoint()
    (tmp / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items() if u != "stranger")
                                   + "motiond:daemon-pass\n")
    conf = recipe("acl-allow-list.json5", tmp / "acl.json5", LISTEN=ep, DAEMON_PASSWORD="daemon-pass",
                  USERS=tmp / "users.txt")
    users = {who: recipe("client-user.json5", tmp / f"{who}.json5", USER=who, PASSWORD=pw)
             for who, pw in PASSWORDS.items()}
    router = None
    if request.param == "direct":
        d, _ = start_daemon(tmp / "data", ep=ep, zenoh_config=str(conf), simulate=["panda"])
    else:
        from daemon.bus import open_router, router_config
        router = open_router(router_config([ep], path=conf))
        me = recipe("client-user.json5", tmp / "motiond.json5", USER="motiond", PASSWORD="daemon-pass")
        cfg = Config.load(None, listen=[], connect=[ep], mode="client", data_dir=str(tmp / "data"),
                          zenoh_config=str(me), simulate=["panda"], rerun={"mode": "off"}, check_replies=True)
        d = Daemon(cfg).start()
    try:
        yield d, ep, users
    finally:
        d.stop()
        if router is not None:
            router.close()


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
        assert v.call("robots/panda/describe")["name"] == "panda"
        plan = v.call("plan", {"model": model})
        assert plan["check"]["ok"]
        assert v.call("check", {"robot": "panda", "trajectory": {"joint_names": PANDA, "t": t, "positions": X}})["ok"]
        assert refused(v, "execute", {"plan": plan["id"], "target": "panda"})
        assert refused(v, "demos/delete", {"id": demo})
        assert refused(v, "record/start", {"robot": "panda", "input": "joint"})
        assert refused(v, "scene/set", {"obstacles": []})
        for key in ("motiond/**", "motiond/demos/*", "motiond/*/delete", "**"):      # wildcards reach nothing
            replies = v.bus.get(key, msgpack.packb({"id": demo, "plan": plan["id"], "target": "panda"}), timeout=2)
            assert all(not ok for ok, _ in replies)
    with Client([ep], zenoh_config=users["operator"], timeout=20) as op:
        assert op.call("demos/get", {"id": demo})["joint_names"] == PANDA            # nothing was deleted
        d.simulators["panda"].set_state(PANDA, list(DEFAULT))
        time.sleep(0.2)
        progress = Progress(op)
        op.call("execute", {"plan": plan["id"], "target": "panda"})                  # the operator may
        assert progress.final(30)["state"] == "done"
        assert op.call("demos/delete", {"id": demo})["id"] == demo


FAKE = msgpack.packb({"fake": True, "event": "execution_done", "state": "done", "names": ["panda_joint1"],
                      "positions": [0.3], "position": [0, 0, 0], "orientation": [1, 0, 0, 0]})


class Heard:
    """What a session's subscriptions receive from other sessions, by key; ``fakes()``: the forged ones."""
    def __init__(self, bus, keys):
        self.got = []
        for key in keys:
            bus.subscribe(key, lambda b, k: self.got.append((k, b)), remote_only=True)

    def fakes(self):
        return [k for k, b in self.got if b == FAKE]


def test_a_viewer_cannot_move_forge_or_answer_in_the_daemons_place(guarded):
    """Every kind of message a viewer might send where it must not: puts on command keys and their wildcards,
    queryables on the daemon's services, forged events / progress / teleop poses / joint states, liveliness
    tokens in the daemon's namespace and the fleet, wildcard subscriptions."""
    d, ep, users = guarded
    sim = d.simulators["panda"]
    sim.set_state(PANDA, list(DEFAULT))
    time.sleep(0.2)
    before = np.array(sim.state()["positions"])
    with Client([ep], zenoh_config=users["operator"], timeout=10) as op, \
            Client([ep], zenoh_config=users["viewer"], timeout=10) as v:
        heard = Heard(op.bus, ["motiond/events", "motiond/executions/*", "motiond/inputs/*/pose",
                               "motiond/robots/panda/joint_states", "motiond/robots/panda/command"])
        exact = Heard(v.bus, ["motiond/events"])
        asked = []
        fakes = [v.bus.session.declare_queryable(k, lambda q: asked.append(str(q.key_expr)))
                 for k in ("motiond/info", "motiond/execute", "motiond/models/get", "motiond/**")]
        tokens = [v.bus.session.liveliness().declare_token(k)
                  for k in ("motiond/alive/impostor", "motiond-fleet/impostor/motiond")]
        time.sleep(0.5)
        for key in ("motiond/robots/panda/command", "motiond/robots/*/command", "motiond/robots/**", "motiond/**",
                    "**", "motiond/robots/*/comm$*", "motiond/events", "motiond/executions/e-fake",
                    "motiond/inputs/spacemouse/pose", "motiond/robots/panda/joint_states"):
            for _ in range(5):
                v.bus.session.put(key, FAKE)
        time.sleep(1.0)
        infos = [op.call("info") for _ in range(10)]
        assert all(i["name"] == d.cfg.name and "fake" not in i for i in infos)
        assert asked == [], "the viewer's queryables received the operator's requests"
        assert heard.fakes() == [], f"forged messages reached the operator: {sorted(set(heard.fakes()))}"
        assert np.abs(np.array(sim.state()["positions"]) - before).max() < 1e-9, "the viewer moved the robot"
        assert sorted(op.bus.alive("motiond/alive/*")) == [f"motiond/alive/{d.cfg.name}"]
        assert all("impostor" not in k for k in op.bus.alive("motiond-fleet/**"))
        # the viewer follows what it may, exactly: an operator's change is an event on motiond/events
        op.call("scene/add", {"obstacles": [sphere("far", [5.0, 5.0, 5.0], 0.01)]})
        time.sleep(0.5)
        assert exact.got, "the viewer may follow the events"
        op.call("scene/remove", {"names": ["far"]})
        for f in fakes + tokens:
            f.undeclare()


def test_an_operator_executes_and_teleoperates_and_a_bridge_drives_but_only_the_daemon_commands(guarded):
    d, ep, users = guarded
    sim = d.simulators["panda"]
    sim.set_state(PANDA, list(DEFAULT))
    time.sleep(0.2)
    t, X, _ = quintic(DEFAULT, DEFAULT + np.array([0.2, 0.1, 0, 0.1, 0, 0, 0]), 0.5, 26)
    with Client([ep], zenoh_config=users["operator"], timeout=20) as op, \
            Client([ep], zenoh_config=users["viewer"], timeout=20) as v, \
            Client([ep], zenoh_config=users["bridge"], timeout=20) as br:
        commands = Heard(br.bus, ["motiond/robots/panda/command"])
        poses = Heard(v.bus, ["motiond/inputs/spacemouse/pose"])
        wild = Heard(v.bus, ["motiond/**", "**", "motiond/robots/*/command"])
        states = Heard(op.bus, ["motiond/robots/arm/joint_states"])
        time.sleep(0.5)
        op.bus.session.put("motiond/robots/panda/command", FAKE)          # an operator may not command either
        op.bus.session.put("motiond/inputs/spacemouse/pose", FAKE)        # but may teleoperate
        br.bus.session.put("motiond/robots/arm/joint_states", FAKE)       # and a bridge publishes its state
        br.bus.session.put("motiond/robots/panda/command", FAKE)          # not commands
        time.sleep(0.5)
        progress = Progress(op)
        op.call("execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X}, "target": "panda"})
        assert progress.final(30)["state"] == "done"
        time.sleep(0.3)
        assert commands.fakes() == [] and len(commands.got) >= 20     # the daemon's command points, nobody else's
        assert not [k for k, _ in wild.got if k.endswith("/command")], "a viewer overheard the robot's commands"
        assert poses.fakes() == ["motiond/inputs/spacemouse/pose"]
        assert states.fakes() == ["motiond/robots/arm/joint_states"]
        assert refused(br, "execute", {"plan": {"joint_names": PANDA, "t": t, "positions": X}, "target": "panda"})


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
