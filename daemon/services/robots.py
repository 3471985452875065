"""The daemon and its robots: info, robots/<name>/describe, ik."""

from __future__ import annotations

import numpy as np

from .. import PROTOCOL, __version__, schemas
from ..codec import as_array, pack
from ..errors import BadRequest
from .base import ServiceBase

MAX_IK_POSES = 2000         # poses of one ik request
IK_RESTART_BUDGET = 300     # random restarts of one ik request (a restart is one cold descent, ~5 ms)
SUMMARY_PAIRS = 20          # self-collision pairs a describe lists without detail
REPLY_BUDGET = 4096         # [bytes] a describe without detail: what a default zenoh-pico client reassembles
# the optional fields of a describe, in the order they are kept when not all fit the budget
OPTIONAL = ("joint_kinds", "acceleration_limits", "collision_pairs", "self_collision_counts", "description", "srdf",
            "urdf", "groups", "self_collision")
BUDGET_RESERVE = 200        # [bytes] for frames_count and omitted


def within_budget(out: dict, budget: int = REPLY_BUDGET) -> dict:
    """A describe that fits ``budget`` bytes of msgpack: as it is when it fits; else the schema's required fields, the
    optional ones in OPTIONAL's order while they fit (the rest named in ``omitted``), and as many frames as fit
    (the end effector always; ``frames_count`` says how many there are)."""
    if len(pack(out)) <= budget:
        return out
    fit = {k: out[k] for k in schemas.required("RobotDescription") if k in out}
    fit["frames"] = [out["end_effector"]]
    omitted = []
    for k in OPTIONAL:
        if k in out:
            trial = {**fit, k: out[k]}
            if len(pack(trial)) + BUDGET_RESERVE <= budget:
                fit = trial
            else:
                omitted.append(k)
    room = budget - BUDGET_RESERVE - len(pack(fit))
    keep = {out["end_effector"]}
    for f in out["frames"]:
        cost = len(pack(f))
        if f in keep or cost > room:
            continue
        keep.add(f)
        room -= cost
    fit["frames"] = [f for f in out["frames"] if f in keep]
    if len(fit["frames"]) < len(out["frames"]):
        fit["frames_count"] = len(out["frames"])
    if omitted:
        fit["omitted"] = omitted
    return fit


class RobotServices(ServiceBase):
    # ---- services ----
    def info(self, msg):
        return {"name": self.d.cfg.name, "version": __version__, "protocol": PROTOCOL,
                "namespace": self.d.cfg.namespace,
                "robots": self.d.robots.names(),
                **{k: self.host.names(k) for k in ("inputs", "learners", "simulators", "rewards")},
                "failed": [f"{f['name']}: {f['error']}" for f in self.host.failed]
                + [f"simulator {getattr(sim, 'name', '?')} of {robot}: {sim.failed}"
                   for robot, sim in self.d.simulators.items() if getattr(sim, "failed", None)],
                "joint_state_sources": self.d.executor.states.sources()}

    def robots_with_joints(self, names) -> list[str]:
        """The robots this daemon is set up with (``[robots.*]`` in its config, or simulated) that have every one
        of these joints. (Presets nobody configured are not loaded for this: loading one costs seconds.)"""
        mine = sorted(set(self.d.cfg.robots) | {s.split(":", 1)[0] for s in self.d.cfg.simulate}
                      | set(self.d.simulators))
        return [r for r in mine if set(names) <= set(self.d.robots.get(r).joint_names)]

    def describe(self, msg, key):
        """The robot; its self-collision pairs in full with ``detail``, else the ones worth a look (at most
        SUMMARY_PAIRS, not adjacent or never colliding) and the count of each reason: 7.2 KB → 1.5 KB for the
        panda, under a default zenoh-pico client's 4 KB. Without ``detail`` a robot of many joints and frames
        (tiago 7.3 KB, talos 7.0 KB) is cut to fit that budget (:func:`within_budget`)."""
        out = self.d.robots.get(self.d.keys.chunk(key, 1)).describe()
        pairs = out.get("self_collision") or []
        counts: dict = {}
        for p in pairs:
            why = p["reason"].split(" ", 1)[0]
            counts[why] = counts.get(why, 0) + 1
        out["self_collision_counts"] = counts
        if not msg.get("detail", False):
            out["self_collision"] = [p for p in pairs if p["reason"].split(" ", 1)[0] not in
                                     ("adjacent", "never")][:SUMMARY_PAIRS]
        return out

    # the server cuts a describe without detail to REPLY_BUDGET unless the client chose its fields
    describe.fit = lambda reply, msg: reply if msg.get("detail", False) else within_budget(reply)

    def ik(self, msg):
        poses = msg["poses"]
        if isinstance(poses, list):
            if not poses:
                raise BadRequest("poses: no poses given")
            for i, p in enumerate(poses):
                if not isinstance(p, dict) or "position" not in p or "orientation" not in p:
                    raise BadRequest(f"poses[{i}]: expected {{position: [x,y,z], orientation: [x,y,z,w]}}")
            P = as_array([p["position"] for p in poses], "poses[].position", ndim=2, cols=3)
            O = as_array([p["orientation"] for p in poses], "poses[].orientation", ndim=2, cols=4)
        else:
            P = as_array(poses.get("positions"), "poses.positions", ndim=2, cols=3)
            O = as_array(poses.get("orientations"), "poses.orientations", ndim=2, rows=P.shape[0], cols=4)
        if P.shape[0] > MAX_IK_POSES:
            raise BadRequest(f"poses: {P.shape[0]} poses; one ik request solves at most {MAX_IK_POSES} (send them in parts)")
        with np.errstate(over="ignore"):      # 1e308 components: an inf norm, refused below (no warning)
            n = np.linalg.norm(O, axis=1)
        if (np.abs(n - 1) > 1e-3).any():
            i = int(np.argmax(np.abs(n - 1) > 1e-3))
            raise BadRequest(f"poses: orientation {i} has norm {n[i]:.6g}; expected unit quaternions [x, y, z, w]")
        solver = self.d.robots.ik(msg["robot"], msg.get("frame"))
        seed = None
        if msg.get("seed") is not None:
            seed_x = as_array(msg["seed"], "seed", ndim=1, cols=len(solver.joint_names))
            seed = solver.robot.to_q(solver.joint_names, seed_x[None, :])[0]
        # the random restarts of one request are bounded: unreachable poses cannot buy hours of a worker
        X, ok, pos_err, rot_err = solver.solve(P, O, seed, restart_budget=IK_RESTART_BUDGET, stop=self.d.stopping)
        return {"robot": msg["robot"], "frame": solver.frame, "joint_names": solver.joint_names, "positions": X,
                "success": ok.tolist(), "position_error": pos_err, "orientation_error": rot_err,
                "solved": int(ok.sum())}
