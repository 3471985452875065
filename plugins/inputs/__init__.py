"""Built-in demonstration sources.

An input turns messages of one topic into samples for the recorder and, at
``record/stop``, the stored samples into a demo:

* ``joint`` reads ``<ns>/robots/<robot>/joint_states`` ``{t, names, positions, velocities?}``.
* ``pose`` reads ``<ns>/inputs/<source>/pose`` ``{t, position, orientation [x,y,z,w], frame?}``
  from any 6-D device and turns each pose into joints of the robot with warm-started
  IK on ``frame`` (default: the robot's end effector). The pose path is kept with the
  demo; poses IK cannot reach are reported in ``meta.unreachable``, never dropped silently.
* ``ros2_pose`` reads a ROS 2 topic's ``geometry_msgs/msg/PoseStamped`` over rmw_zenoh and records it as
  ``pose`` does (``ros2_pose.py``).
"""

from __future__ import annotations

import numpy as np

from daemon import hookimpl
from daemon.codec import as_array
from daemon.errors import BadRequest
from daemon.input import Input


class JointInput(Input):
    name = "joint"

    def __init__(self, context, robot: str, request: dict):
        self.context, self.robot = context, robot
        r = context.robot(robot)
        self.order = list(r.joint_names)
        self.known = set(self.order)
        self.only = self._joints(r, request.get("joints"))   # a subset to record (a group), or None: all

    @staticmethod
    def _joints(r, joints):
        """``joints`` (a group name or a list of joint names) as joint names in the robot's order, or None."""
        if joints is None:
            return None
        groups = dict(getattr(r, "groups", {}) or {})
        if isinstance(joints, str):
            if joints not in groups:
                raise BadRequest(f"joints: {joints!r} is not a group of robot {r.name!r}; its groups: "
                                 f"{sorted(groups) or 'none'} (or give a list of joint names)")
            joints = groups[joints]
        unknown = [j for j in joints if j not in r.joint_names]
        if unknown:
            raise BadRequest(f"joints: {unknown} are not joints of robot {r.name!r} ({r.joint_names})")
        if len(set(joints)) != len(joints):
            raise BadRequest("joints: a joint is named twice")
        return [j for j in r.joint_names if j in set(joints)]

    def topic(self) -> str:
        return self.context.keys.joint_states(self.robot)

    def parse(self, msg: dict) -> dict:
        names = msg.get("names")
        if not isinstance(names, list) or not names:
            raise BadRequest("names: required")
        if not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
            raise BadRequest("names: expected distinct joint names")
        if not any(n in self.known for n in names):
            raise BadRequest(f"names: no joint of robot {self.robot!r}")
        p = as_array(msg.get("positions"), "positions", ndim=1, cols=len(names))
        t = msg.get("t")
        if not isinstance(t, (int, float)):
            raise BadRequest("t: expected a time stamp in seconds")
        return {"t": float(t), "names": names, "p": p.tolist()}

    def build(self, samples: list, meta: dict) -> dict:
        # the demo's joints: the robot's joints that most samples carry (in the robot's order), not the first
        # sample's — one stray sample naming a single joint cannot shrink the demo to that joint
        count: dict = {}
        for s in samples:
            for n in s["names"]:
                count[n] = count.get(n, 0) + 1
        names = [n for n in self.order if count.get(n, 0) > len(samples) / 2]
        if self.only is not None:
            missing = [n for n in self.only if n not in names]
            if missing:
                raise BadRequest(f"joints: {missing} are not in most of the recorded joint states")
            names = list(self.only)
        if not names:
            raise BadRequest(f"joint_states: no joint of robot {self.robot!r} in the recorded names")
        cols = {}
        t, rows = [], []
        for s in samples:
            if s["names"] is not cols.get("_names"):
                idx = {n: i for i, n in enumerate(s["names"])}
                if not all(n in idx for n in names):
                    continue
                cols = {"_names": s["names"], "ix": [idx[n] for n in names]}
            t.append(s["t"])
            rows.append([s["p"][i] for i in cols["ix"]])
        return {"t": np.array(t), "joint_names": names, "positions": np.array(rows)}


class PoseInput(Input):
    name = "pose"

    def __init__(self, context, robot: str, request: dict):
        self.context, self.robot = context, robot
        if request.get("joints") is not None:
            raise BadRequest("joints: the pose input records the joints its IK moves (the robot's); joints is for "
                             "the joint input")
        self.source = request.get("source") or "teleop"
        self.frame = request.get("frame")
        self.solver = context.ik(robot, self.frame)   # raises BadRequest for an unknown frame

    def topic(self) -> str:
        return self.context.keys.pose(self.source)

    def parse(self, msg: dict) -> dict:
        p = as_array(msg.get("position"), "position", ndim=1, cols=3)
        q = as_array(msg.get("orientation"), "orientation", ndim=1, cols=4)
        n = float(np.linalg.norm(q))
        if abs(n - 1) > 1e-3:
            raise BadRequest(f"orientation: norm {n:.6g}, expected a unit quaternion [x, y, z, w]")
        t = msg.get("t")
        if not isinstance(t, (int, float)):
            raise BadRequest("t: expected a time stamp in seconds")
        return {"t": float(t), "pos": p.tolist(), "quat": (q / n).tolist()}

    def build(self, samples: list, meta: dict) -> dict:
        t = np.array([s["t"] for s in samples])
        P = np.array([s["pos"] for s in samples])
        O = np.array([s["quat"] for s in samples])
        flip = np.sign(np.sum(O[1:] * O[:-1], axis=1))          # quaternion sign continuity
        O[1:] *= np.cumprod(np.where(flip == 0, 1, flip))[:, None]
        robot = self.context.robot(self.robot)
        seed = robot.q_default
        X, ok, pos_err, rot_err = self.solver.solve(P, O, seed)
        unreachable = [{"index": int(i), "t": float(t[i]), "position_error": float(pos_err[i]),
                        "orientation_error": float(rot_err[i])} for i in np.nonzero(~ok)[0]]
        return {"t": t[ok], "joint_names": self.solver.joint_names, "positions": X[ok],
                "pose_path": {"frame": self.solver.frame, "t": t, "positions": P, "orientations": O},
                "unreachable": unreachable}


@hookimpl
def register_inputs(register):
    from .ros2_pose import Ros2PoseInput
    register(JointInput, name="joint")
    register(PoseInput, name="pose")
    register(Ros2PoseInput, name="ros2_pose")
