"""Demonstrations from ROS bags (issue 42.3): rosbag2 with sqlite3 and mcap storage, a lone .mcap, ROS 1 .bag.

The bags are written here with rosbags: one from a real 1 kHz Franka recording (../shared/data, its own times
and noise) carried on three panda joints beside a gripper published apart at 20 Hz and a joint of another
robot; one synthetic, three movements with rests between them, for ``--split``."""

import numpy as np
import pytest
import scipy.io

from daemon.codec import decode_arrays
from tests.conftest import need_shared
from tests.test_cli import cli

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
DEFAULT = np.array([0, -0.785398, 0, -2.35619, 0, 1.5707, 0.785398])


def write_bag(path, samples, kind="mcap", stamp_zero=False):
    """``samples``: (t [s], names, positions) → a bag of sensor_msgs/JointState on /joint_states (and a
    std_msgs/String on /chatter, to be ignored). kind: mcap | sqlite3 | ros1."""
    from rosbags.typesys import Stores, get_typestore
    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    JS, H, Time = (ts.types[n] for n in ("sensor_msgs/msg/JointState", "std_msgs/msg/Header",
                                          "builtin_interfaces/msg/Time"))
    String = ts.types["std_msgs/msg/String"]
    if ros1:
        from rosbags.rosbag1 import Writer
        writer, ser = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer, ser = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    with writer as w:
        kw = {"typestore": ts}
        conn = w.add_connection("/joint_states", JS.__msgtype__, **kw)
        chat = w.add_connection("/chatter", String.__msgtype__, **kw)
        for k, (t, names, q) in enumerate(samples):
            ns = 1_700_000_000 * 10**9 + int(round(t * 1e9))
            stamp = Time(sec=0, nanosec=0) if stamp_zero else Time(sec=ns // 10**9, nanosec=ns % 10**9)
            header = H(seq=k, stamp=stamp, frame_id="") if ros1 else H(stamp=stamp, frame_id="")
            msg = JS(header=header, name=list(names), position=np.asarray(q, float),
                     velocity=np.zeros(0), effort=np.zeros(0))
            w.write(conn, ns + 2_000_000, ser(msg, JS.__msgtype__))      # received 2 ms after its stamp
            if k % 100 == 0:
                w.write(chat, ns, ser(String(data="hello"), String.__msgtype__))
    return path


def franka_samples():
    """Recording 2 of the Panda co-manipulation set (1 kHz, 8,647 samples) as panda joints 1, 2 and 4 around
    DEFAULT, with the gripper and a stranger's joint published apart at 20 Hz."""
    m = scipy.io.loadmat(need_shared("panda_comanipulation/Panda_CoManipulation_Data/17/symbol_data.mat"))
    pos = m["symbol_data"][0, 2]["pos"]                       # (3, T), metres
    T = pos.shape[1]
    t = np.arange(T) * 0.001
    arm = np.tile(DEFAULT, (T, 1))
    arm[:, 0] += 2.0 * (pos[0] - pos[0, 0])
    arm[:, 1] += 2.0 * (pos[1] - pos[1, 0])
    arm[:, 3] += 20.0 * (pos[2] - pos[2, 0])
    samples = [(t[k], PANDA, arm[k]) for k in range(T)]
    samples += [(t[k] + 0.0005, ["panda_finger_joint1", "panda_finger_joint2", "ur5_elbow"], [0.02, 0.02, 1.0])
                for k in range(0, T, 50)]
    samples.sort(key=lambda s: s[0])
    return t, arm, samples


@pytest.fixture
def ep(daemon):
    return ["--connect", daemon.cfg.listen[0]]


@pytest.mark.parametrize("kind", ["mcap", "sqlite3", "ros1"])
def test_a_real_recording_in_a_bag_becomes_a_demo_of_the_robots_joints(tmp_path, daemon, client, ep, kind):
    t, arm, samples = franka_samples()
    path = write_bag(tmp_path / ("run.bag" if kind == "ros1" else "run"), samples, kind)
    out = cli("demos", "add", str(path), "--robot", "panda", "--label", "symbol", *ep)
    assert out.returncode == 0, out.stderr
    assert "ur5_elbow" in out.stderr and "dropped" in out.stderr          # a stranger's joint, said once
    assert "panda_finger_joint2" in out.stderr                           # (a mimic joint: not an interface joint)
    demo_id = out.stdout.split()[1].rstrip(":")
    demo = decode_arrays(client.call("demos/get", {"id": demo_id}))
    names = demo["joint_names"]
    assert names == PANDA + ["panda_finger_joint1"]
    X = np.asarray(demo["positions"])
    # the stamps' times, not the bag's receive times, from the first moment every joint is known (t = 0.0005 s)
    first = 1
    assert len(demo["t"]) == len(t) - first
    assert np.allclose(demo["t"], t[first:] - t[first], atol=2e-6)
    assert np.allclose(X[:, :7], arm[first:], atol=1e-12) and np.allclose(X[:, 7:], 0.02)
    assert demo["label"] == "symbol" and demo["robot"] == "panda"


def test_a_lone_mcap_file_and_bag_times_where_stamps_are_zero(tmp_path, daemon, client, ep):
    samples = [(k * 0.01, ["panda_joint1"], [0.1 * k]) for k in range(100)]
    folder = write_bag(tmp_path / "zero", samples, "mcap", stamp_zero=True)
    lone = next(folder.glob("*.mcap"))
    out = cli("demos", "add", str(lone), "-q", *ep)
    assert out.returncode == 0, out.stderr
    demo = decode_arrays(client.call("demos/get", {"id": out.stdout.strip()}))
    assert np.allclose(demo["t"], np.arange(100) * 0.01, atol=1e-9)     # the receive times, from the first
    assert demo["joint_names"] == ["panda_joint1"]


def movements():
    """Three 1-s reaches of joints 1 and 2 at 200 Hz with 0.8 s rests between them (a little sensor noise)."""
    rng = np.random.default_rng(7)
    t = np.arange(0, 5.4, 0.005)
    X = np.tile(DEFAULT, (len(t), 1))
    starts = [0.4, 2.2, 4.0]
    for k, s0 in enumerate(starts):
        s = np.clip((t - s0) / 1.0, 0, 1)
        X[:, 0] += 0.4 * (10 * s**3 - 15 * s**4 + 6 * s**5) * (-1) ** k
        X[:, 1] += 0.2 * (10 * s**3 - 15 * s**4 + 6 * s**5)
    X += rng.normal(0, 2e-5, X.shape)
    return t, X, starts


def test_split_cuts_one_recording_into_one_demo_per_movement(tmp_path, daemon, client, ep):
    t, X, starts = movements()
    path = write_bag(tmp_path / "three", [(t[k], PANDA, X[k]) for k in range(len(t))], "sqlite3")
    out = cli("demos", "add", str(path), "--robot", "panda", "--split", "--label", "reach", "-q", *ep)
    assert out.returncode == 0, out.stderr
    ids = out.stdout.split()
    assert len(ids) == 3 and all(i.startswith("d-") for i in ids)
    for demo_id, s0 in zip(ids, starts):
        demo = decode_arrays(client.call("demos/get", {"id": demo_id}))
        src = demo["meta"]["source"]
        assert s0 - 0.2 < src["from"] < s0 and s0 + 1.0 < src["to"] < s0 + 1.25, src   # the movement and a little rest
        assert demo["label"] == "reach"
    out = cli("demos", "add", str(path), "--robot", "panda", "--start", "2.0", "--end", "3.5", "-q", *ep)
    demo = decode_arrays(client.call("demos/get", {"id": out.stdout.strip()}))
    assert abs(demo["t"][-1] - 1.5) < 0.01                                # --start / --end cut the bag


def test_a_bag_that_cannot_be_used_is_one_line_naming_it(tmp_path, daemon, ep):
    t, X, _ = movements()
    path = write_bag(tmp_path / "b", [(t[k], PANDA, X[k]) for k in range(50)], "mcap")
    out = cli("demos", "add", str(path), "--topic", "/nothere", *ep)
    assert out.returncode != 0 and "no topic '/nothere'" in out.stderr and "/joint_states" in out.stderr
    out = cli("demos", "add", str(path), "--topic", "/chatter", *ep)
    assert out.returncode != 0 and "std_msgs/msg/String, not sensor_msgs/msg/JointState" in out.stderr
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"not a bag at all")
    out = cli("demos", "add", str(broken), *ep)
    assert out.returncode != 0 and "broken.mcap: not a readable bag" in out.stderr
    out = cli("demos", "add", str(path), "--robot", "ur5", *ep)
    assert out.returncode != 0 and "none of its joints" in out.stderr
