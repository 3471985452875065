"""The ``ros2_pose`` input: a 6-D pose device on a ROS 2 graph (rmw_zenoh), recorded as a pose demo.

``record/start {robot, input: "ros2_pose", topic: "/spacemouse/pose", domain_id?: 0, frame?}`` subscribes to
the topic's ``geometry_msgs/msg/PoseStamped`` messages on rmw_zenoh's data key (``<domain>/<topic>/<type>/<RIHS01
hash>``, ``plugins/drivers/rmw_zenoh.py``: no ROS install, no bridge) and records them as the ``pose`` input does:
each pose becomes the robot's joints by warm-started IK on ``frame`` at ``record/stop``, the pose path kept, the
poses IK cannot reach listed in ``meta.unreachable``. A sample's time is its header stamp (the receive time when
the device leaves it 0). The poses are taken in the robot's base frame: the header's ``frame_id`` is kept (the
first one, in ``meta.ros2_frame_id``) but not transformed (no TF here) — publish in the base frame.
"""

from __future__ import annotations

import time

from daemon.errors import BadRequest
from plugins.drivers import rmw_zenoh as rz

from . import PoseInput

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


class Ros2PoseInput(PoseInput):
    name = "ros2_pose"

    def __init__(self, context, robot: str, request: dict):
        topic = request.get("topic")
        if not isinstance(topic, str) or not topic:
            raise BadRequest("topic: the ROS 2 topic of the device's geometry_msgs/msg/PoseStamped, e.g. "
                             "/spacemouse/pose")
        from plugins.drivers.ros2 import ros_name
        from daemon.errors import ConfigError
        try:
            self.ros_topic = rz.topic_name(ros_name(topic, "topic"))
        except ConfigError as e:
            raise BadRequest(e.message) from None
        domain = request.get("domain_id", 0)
        if not isinstance(domain, int) or isinstance(domain, bool) or not 0 <= domain <= 232:
            raise BadRequest(f"domain_id: {domain!r} is not a ROS domain id (an integer 0 … 232)")
        self.domain = domain
        self.frame_id: str | None = None
        super().__init__(context, robot, {k: v for k, v in request.items() if k not in ("topic", "domain_id")})
        self.source = self.ros_topic

    def topic(self) -> str:
        return rz.data_key(self.domain, self.ros_topic, POSE_STAMPED)

    def decode(self, payload: bytes) -> dict:
        """A PoseStamped's CDR as the ``pose`` input's message ``{t, position, orientation}``."""
        try:
            m = rz.decode(POSE_STAMPED, payload)
        except Exception as e:  # noqa: BLE001 - rosbags raises several types for bad CDR
            raise BadRequest(f"payload: not a {POSE_STAMPED} in CDR ({type(e).__name__})") from None
        stamp = m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
        if self.frame_id is None:
            self.frame_id = m.header.frame_id
        p, q = m.pose.position, m.pose.orientation
        return {"t": stamp if stamp > 0 else time.time(), "position": [p.x, p.y, p.z],
                "orientation": [q.x, q.y, q.z, q.w]}

    def build(self, samples: list, meta: dict) -> dict:
        out = super().build(samples, meta)
        if self.frame_id:
            out["ros2_frame_id"] = self.frame_id
        return out
