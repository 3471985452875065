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


FOLLOW_JOINT_TRAJECTORY = "control_msgs/action/FollowJointTrajectory"
CANCEL_GOAL = "action_msgs/srv/CancelGoal"

# control_msgs is not in rosbags' Jazzy store: its definitions as control_msgs 5.x (Jazzy, and Humble's 4.x) has
# them (comments dropped; constants do not enter a type's hash)
CONTROL_MSGS = {
    "control_msgs/msg/JointTolerance": "string name\nfloat64 position\nfloat64 velocity\nfloat64 acceleration\n",
    "control_msgs/msg/JointComponentTolerance":
        "uint16 X_AXIS=1\nuint16 Y_AXIS=2\nuint16 Z_AXIS=3\nuint16 TRANSLATION=4\nuint16 ROTATION=5\n"
        "string joint_name\nuint16 component\nfloat64 position\nfloat64 velocity\nfloat64 acceleration\n",
}
FJT_GOAL = ("trajectory_msgs/msg/JointTrajectory trajectory\n"
            "trajectory_msgs/msg/MultiDOFJointTrajectory multi_dof_trajectory\n"
            "control_msgs/msg/JointTolerance[] path_tolerance\n"
            "control_msgs/msg/JointComponentTolerance[] component_path_tolerance\n"
            "control_msgs/msg/JointTolerance[] goal_tolerance\n"
            "control_msgs/msg/JointComponentTolerance[] component_goal_tolerance\n"
            "builtin_interfaces/msg/Duration goal_time_tolerance\n")
FJT_RESULT = ("int32 SUCCESSFUL=0\nint32 INVALID_GOAL=-1\nint32 INVALID_JOINTS=-2\nint32 OLD_HEADER_TIMESTAMP=-3\n"
              "int32 PATH_TOLERANCE_VIOLATED=-4\nint32 GOAL_TOLERANCE_VIOLATED=-5\n"
              "int32 error_code\nstring error_string\n")
FJT_FEEDBACK = ("std_msgs/msg/Header header\nstring[] joint_names\n"
                "trajectory_msgs/msg/JointTrajectoryPoint desired\ntrajectory_msgs/msg/JointTrajectoryPoint actual\n"
                "trajectory_msgs/msg/JointTrajectoryPoint error\nstring[] multi_dof_joint_names\n"
                "trajectory_msgs/msg/MultiDOFJointTrajectoryPoint multi_dof_desired\n"
                "trajectory_msgs/msg/MultiDOFJointTrajectoryPoint multi_dof_actual\n"
                "trajectory_msgs/msg/MultiDOFJointTrajectoryPoint multi_dof_error\n")
# Jazzy's service_msgs/msg/ServiceEventInfo: rosbags 0.11.9 has client_gid as char[16], which gives every
# service type a hash no ROS 2 node uses; as uint8[16] the services' hashes are the published ones (checked
# against example_interfaces/action/Fibonacci's and action_msgs/srv/CancelGoal's keys in tests/test_ros2.py)
SERVICE_EVENT_INFO = ("uint8 REQUEST_SENT=0\nuint8 REQUEST_RECEIVED=1\nuint8 RESPONSE_SENT=2\n"
                      "uint8 RESPONSE_RECEIVED=3\nuint8 event_type\nbuiltin_interfaces/msg/Time stamp\n"
                      "uint8[16] client_gid\nint64 sequence_number\n")


def parse_types(text: str, name: str) -> dict:
    """rosbags' parse of one definition, its names as ROS 2 spells them (it files ``pkg/srv/X`` as
    ``pkg/srv/msg/X``)."""
    from rosbags.typesys import get_types_from_msg
    from rosbags.typesys.base import Nodetype

    def fix(n):
        return n.replace("/srv/msg/", "/srv/")

    def field(d):
        kind, rest = d
        if kind == Nodetype.NAME:
            return (kind, fix(rest))
        if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            return (kind, (field(rest[0]), rest[1]))
        return d
    return {fix(k): (consts, [(f, field(d)) for f, d in fields])
            for k, (consts, fields) in get_types_from_msg(text, name).items()}


def service_types(name: str, request: str, response: str) -> dict:
    """A service's types as rosidl derives them: ``<name>_Request``, ``_Response``, ``_Event`` (the service
    introspection message) and ``<name>`` itself (request_message, response_message, event_message)."""
    out = {}
    out.update(parse_types(request, f"{name}_Request"))
    out.update(parse_types(response, f"{name}_Response"))
    out.update(parse_types(f"service_msgs/msg/ServiceEventInfo info\n{name}_Request[<=1] request\n"
                           f"{name}_Response[<=1] response\n", f"{name}_Event"))
    out.update(parse_types(f"{name}_Request request_message\n{name}_Response response_message\n"
                           f"{name}_Event event_message\n", name))
    return out


def action_types(name: str, goal: str, result: str, feedback: str) -> dict:
    """An action's types as rosidl derives them (rosidl_parser's ``Action``): Goal, Result, Feedback, the
    SendGoal and GetResult services and the FeedbackMessage."""
    out = {}
    out.update(parse_types(goal, f"{name}_Goal"))
    out.update(parse_types(result, f"{name}_Result"))
    out.update(parse_types(feedback, f"{name}_Feedback"))
    out.update(service_types(f"{name}_SendGoal", f"unique_identifier_msgs/msg/UUID goal_id\n{name}_Goal goal\n",
                             "bool accepted\nbuiltin_interfaces/msg/Time stamp\n"))
    out.update(service_types(f"{name}_GetResult", "unique_identifier_msgs/msg/UUID goal_id\n",
                             f"int8 status\n{name}_Result result\n"))
    out.update(parse_types(f"unique_identifier_msgs/msg/UUID goal_id\n{name}_Feedback feedback\n",
                           f"{name}_FeedbackMessage"))
    return out


def register(ts, types: dict) -> None:
    """Add types to a store (what it has already is kept: ROS 2's definitions do not change within a distro)."""
    ts.register({k: v for k, v in types.items() if k not in ts.fielddefs})


@lru_cache(maxsize=1)
def typestore():
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.fielddefs.update(parse_types(SERVICE_EVENT_INFO, "service_msgs/msg/ServiceEventInfo"))
    for name, text in CONTROL_MSGS.items():
        register(ts, parse_types(text, name))
    register(ts, action_types(FOLLOW_JOINT_TRAJECTORY, FJT_GOAL, FJT_RESULT, FJT_FEEDBACK))
    register(ts, service_types(CANCEL_GOAL, "action_msgs/msg/GoalInfo goal_info\n",
                               "int8 ERROR_NONE=0\nint8 ERROR_REJECTED=1\nint8 ERROR_UNKNOWN_GOAL_ID=2\n"
                               "int8 ERROR_GOAL_TERMINATED=3\nint8 return_code\n"
                               "action_msgs/msg/GoalInfo[] goals_canceling\n"))
    return ts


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


def action_keys(domain: int, action: str, action_type: str = FOLLOW_JOINT_TRAJECTORY) -> dict:
    """An action's services as rmw_zenoh maps them (``<action>/_action/send_goal`` etc.): role → (name, type)."""
    name = action.rstrip("/")
    return {"send_goal": (f"{name}/_action/send_goal", f"{action_type}_SendGoal"),
            "get_result": (f"{name}/_action/get_result", f"{action_type}_GetResult"),
            "cancel_goal": (f"{name}/_action/cancel_goal", CANCEL_GOAL)}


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
