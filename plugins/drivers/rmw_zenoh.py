"""ROS 2's wire format over Zenoh, as rmw_zenoh maps it (ros2/rmw_zenoh ``docs/design.md``), with no ROS install:
message types, CDR and their RIHS01 hashes from ``rosbags`` (its ROS 2 Jazzy store).

* data key: ``<domain>/<topic without its leading />/<pkg>::msg::dds_::<Type>_/<RIHS01 hash>`` (a subscriber
  matches the hash exactly: a wrong hash is silence, not an error);
* a publication's attachment: u64 sequence number, i64 source timestamp [ns] (little-endian), then 0x10 and the
  publisher's 16-byte gid (33 bytes);
* graph presence: liveliness tokens ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/%/<namespace or
  %>/<node>[/<topic, / as %>/<type>/<hash>/<qos>]``, so ``ros2 node list`` and ``ros2 topic list -v`` show the
  node, its subscription and its publisher.
"""

from __future__ import annotations

import os
import struct
from functools import lru_cache

DEFAULT_QOS = "::,7:,:,:,,"       # reliable, volatile, keep last 7: rmw_zenoh's default profile as a token writes it
SUBSCRIBER_QOS = "::,10:,:,:,,"   # keep last 10

JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"


@lru_cache(maxsize=1)
def typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def dds_type(msgtype: str) -> str:
    """``sensor_msgs/msg/JointState`` → ``sensor_msgs::msg::dds_::JointState_``."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@lru_cache(maxsize=None)
def type_hash(msgtype: str) -> str:
    return typestore().hash_rihs01(msgtype)


def topic_name(topic: str, namespace: str = "") -> str:
    """A fully qualified topic name: ``joint_states`` in namespace ``/arm`` is ``/arm/joint_states``."""
    if topic.startswith("/"):
        return topic
    return f"{namespace.rstrip('/')}/{topic}" if namespace else f"/{topic}"


def data_key(domain: int, topic: str, msgtype: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type(msgtype)}/{type_hash(msgtype)}"


def mangle(name: str) -> str:
    """A name inside a liveliness token: every ``/`` as ``%`` (``/panda_arm_controller/joint_trajectory`` →
    ``%panda_arm_controller%joint_trajectory``)."""
    return name.replace("/", "%")


def node_token(domain: int, zid: str, node_id: int, node: str, namespace: str = "") -> str:
    return f"@ros2_lv/{domain}/{zid}/{node_id}/{node_id}/NN/%/{mangle(namespace) or '%'}/{node}"


def entity_token(domain: int, zid: str, node_id: int, entity_id: int, kind: str, node: str, topic: str,
                 msgtype: str, qos: str = DEFAULT_QOS, namespace: str = "") -> str:
    """A publisher's (``MP``) or subscription's (``MS``) token."""
    return (f"@ros2_lv/{domain}/{zid}/{node_id}/{entity_id}/{kind}/%/{mangle(namespace) or '%'}/{node}/"
            f"{mangle(topic)}/{dds_type(msgtype)}/{type_hash(msgtype)}/{qos}")


def parse_entity(token: str) -> dict | None:
    """The kind, node, topic and type of an entity token (None for a node's token or a foreign key)."""
    parts = token.split("/")
    if len(parts) < 13 or parts[0] != "@ros2_lv" or parts[5] not in ("MP", "MS", "SS", "SC"):
        return None
    return {"domain": parts[1], "zid": parts[2], "kind": parts[5], "node": parts[8],
            "topic": parts[9].replace("%", "/"), "type": parts[10], "hash": parts[11]}


class Publication:
    """The attachment of each sample one publisher sends: sequence number, source time, gid."""

    def __init__(self):
        self.gid = os.urandom(16)
        self.seq = 0

    def attachment(self, stamp_ns: int) -> bytes:
        self.seq += 1
        return struct.pack("<Qq", self.seq, stamp_ns) + b"\x10" + self.gid


def parse_attachment(att: bytes | None) -> tuple[int, int, bytes] | None:
    """(sequence number, source time [ns], gid) of an rmw_zenoh attachment, or None."""
    if att is None or len(att) < 33 or att[16] != 0x10:
        return None
    seq, stamp = struct.unpack_from("<Qq", att, 0)
    return seq, stamp, bytes(att[17:33])


def encode(msgtype: str, msg) -> bytes:
    """A message as CDR (with its 4-byte encapsulation header)."""
    return bytes(typestore().serialize_cdr(msg, msgtype))


def decode(msgtype: str, payload: bytes):
    return typestore().deserialize_cdr(payload, msgtype)


def joint_state(t_ns: int, names, positions, velocities=()) -> object:
    """A sensor_msgs/JointState (what a test's stand-in robot publishes)."""
    import numpy as np
    ts = typestore()
    Time, Header, JS = (ts.types[n] for n in ("builtin_interfaces/msg/Time", "std_msgs/msg/Header", JOINT_STATE))
    return JS(header=Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=""), name=list(names),
              position=np.asarray(positions, dtype=float), velocity=np.asarray(velocities, dtype=float),
              effort=np.zeros(0))


def joint_trajectory(names, points) -> object:
    """A trajectory_msgs/JointTrajectory stamped 0 ("now"): ``points`` are (seconds from start, positions,
    velocities or None); no points is the empty trajectory a JointTrajectoryController holds position on."""
    import numpy as np
    ts = typestore()
    Time, Header, Duration = (ts.types[n] for n in ("builtin_interfaces/msg/Time", "std_msgs/msg/Header",
                                                    "builtin_interfaces/msg/Duration"))
    JT, P = ts.types[JOINT_TRAJECTORY], ts.types["trajectory_msgs/msg/JointTrajectoryPoint"]
    out = []
    for t, q, v in points:
        ns = max(0, int(round(t * 1e9)))
        out.append(P(positions=np.asarray(q, dtype=float),
                     velocities=np.zeros(0) if v is None else np.asarray(v, dtype=float),
                     accelerations=np.zeros(0), effort=np.zeros(0),
                     time_from_start=Duration(sec=ns // 10**9, nanosec=ns % 10**9)))
    return JT(header=Header(stamp=Time(sec=0, nanosec=0), frame_id=""), joint_names=list(names), points=out)
