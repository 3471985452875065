"""Retargeting: a running DMP continues from its phase toward a new goal — the remainder planned from a switch
point ahead of the streamer, checked by the gate, certified and swapped in — and the goal topic that streams goals."""

from __future__ import annotations

import json
import logging
import queue
import threading
import time

import numpy as np

from .. import codec
from ..codec import as_array
from ..errors import BadRequest, Conflict, NotFound
from ..ik import joint_path
from ..learning import PlanRequest
from ..safety import TUBE_LEVELS
from .options import RETARGET_CHECK_S, RETARGET_SLACK_S, RETARGET_TUBE_S

GOAL_EVENT_S = 1.0    # [s] at most one execution_goal_malformed event this often per execution
from .state import Execution, splice

log = logging.getLogger("motiond.executor")


class Retargeter:
    """The goal changes of executor ``x``'s running executions (what each kind of retarget cost the last times)."""

    def __init__(self, x):
        self.x, self.d = x, x.d
        # what a retarget's work took the last times, per kind: a pose remainder's IK made it 5–8× a joint one's
        # (85 ms against 12 ms), and a joint retarget's estimate before a pose one put three switch points too near
        self.cost = {False: RETARGET_CHECK_S, True: RETARGET_CHECK_S}
        self._tubes: queue.SimpleQueue = queue.SimpleQueue()   # swapped-in remainders whose tube is to finish
        self._tube_thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def retarget(self, msg: dict, key: str) -> dict:
        """``executions/<id>/retarget {goal, stop_if_refused?}``: the running DMP continues from its phase toward
        ``goal``. The remainder from a switch point the daemon's expected work (plus a quarter) ahead is planned
        from the planned state there (position and velocity continuous), the whole new path is checked by the
        gate against the scene, the limits and between its points, its tube's first RETARGET_TUBE_S is built, and
        it is swapped in before the streamer reaches the switch point (the rest of the tube right after); a
        remainder the gate refuses leaves the old one running (or stops it, with ``stop_if_refused``)."""
        t_req = time.monotonic()
        ex, src, model, summary, pose, goal = self._parse(msg, key)
        robot = self.d.robots.get(ex.robot)
        # the switch point: the first command point after what planning, checking and certifying the remainder
        # took the last time (a fresh daemon assumes RETARGET_CHECK_S), with a quarter of it (≥ 4 ms) to spare
        cost = self.cost[pose]
        lead = cost + max(0.25 * cost, RETARGET_SLACK_S)
        ahead = self.d.executor.opts.get("lookahead", 0.0)   # the points the streamer sends that much earlier
        for _attempt in range(3):
            t_work = time.monotonic()
            now = time.monotonic() - ex.started
            with ex.lock:
                t_all, X_all, V_all, tube_all = ex.t, ex.X, ex.V, ex.tube
            # the streamer sends points execution.lookahead earlier still: the switch point is that much later
            k = max(int(np.searchsorted(t_all, now + lead + ahead)), src["first"], max(ex.index, 0) + 1)
            if k >= len(t_all) - 1:
                raise Conflict("goal: the movement ends before a new remainder could start; plan a new movement")
            planned = self._plan_remainder(ex, msg, src, model, summary, pose, goal, robot, k, t_all, X_all, V_all)
            if isinstance(planned, dict):
                return planned                    # refused: a pose of it out of reach
            t_new, X_new, V_new = planned
            j0 = max(ex.index, 0)
            obstacles = ex.obstacles
            # from the last point sent on: velocity and acceleration limits between the points come from the
            # interpolation the robot follows (Hermite with these velocities), as for any checked plan
            report = self.d.check_trajectory(ex.robot, ex.names, t_new[j0:] - t_new[j0], X_new[j0:], V_new[j0:],
                                             None, obstacles, start_velocity=V_new[j0])
            if not report["ok"] and _limits_only(report):
                # a goal too far for the remainder's time: the same DMP slowed from its phase at the switch point
                # (issue 43.5: slowed, not refused), by the least stretch that keeps the limits, checked again
                slowed = slowed_remainder(self, ex, msg, src, model, summary, pose, goal, robot, k, t_all, X_all,
                                          V_all, j0, t_new, X_new, V_new)
                if slowed is not None:
                    (t_new, X_new, V_new), report = slowed
            if not report["ok"]:
                ff = report["first_failure"]
                why = f"{ff['kind']} at t = {float(t_new[j0] + ff['time']):.3f} s of the execution"
                return self._refused(ex, msg, f"refused by the safety gate: {why}", why,
                                     f"retarget refused by the safety gate ({why})", report)
            tube, near, s0, s1 = self._remainder_tube(ex, k, j0, t_all, tube_all, t_new, X_new, V_new)
            work = time.monotonic() - t_work
            self.cost[pose] = 0.5 * self.cost[pose] + 0.5 * work
            with ex.lock:
                # a scene change after the check would have been judged against the old remainder, and another
                # retarget's swap meanwhile changed the path this one continues: plan and check again
                fresh = report["scene_version"] == self.d.scene.version and ex.X is X_all
                if fresh and near != s0:
                    fresh = (ex.tube is not None and ex.tube["t"][-1] >= t_all[k - 1]
                             and ex.tube["groups"].shape == tube["groups"].shape)
                    tube = splice(ex.tube, tube) if fresh else tube
                if ex.index < k and ex.state == "running" and not ex.cancel.is_set() and fresh:
                    ex.t, ex.X, ex.V, ex.tube = t_new, X_new, V_new, tube
                    ex.retargets += 1
                    swapped = True
                else:
                    swapped = False
            if swapped:
                if s1 < len(t_new):
                    self._later(ex, s0, report["scene_version"])
                latency = float(ex.started + t_new[k] - t_req)
                self.d.emit("execution_retargeted", execution=ex.id, robot=ex.robot, index=k, t=float(t_new[k]),
                            goal=goal if pose else goal.tolist())
                self.d.viz.retarget(ex.id, ex.robot, ex.names, t_all, X_all, t_new, X_new, k)
                return {"execution": ex.id, "switched": True, "index": int(k), "t": float(t_new[k]),
                        "latency": latency, "work": work, "points": int(len(t_new)), "duration": float(t_new[-1]),
                        "check": report, "state": "running"}
            if ex.state != "running" or ex.cancel.is_set():
                # a cancel (or a fault) while the remainder was checked: the robot is braking on the old path
                raise Conflict(f"execution {ex.id!r} " + ("ended" if ex.state != "running" else "began to stop")
                               + " while the new remainder was checked")
            if fresh:                 # the work took longer than the lead: switch later, past what it took
                lead = max(2 * lead, work + max(0.25 * work, RETARGET_SLACK_S))
                self.cost[pose] = max(self.cost[pose], work)
        raise Conflict("goal: the streamer passed the switch point three times while the remainder was checked; "
                       "send the goal again")

    def _plan_remainder(self, ex: Execution, msg: dict, src: dict, model, summary: dict, pose: bool, goal, robot,
                        k: int, t_all, X_all, V_all, stretch: float = 1.0):
        """The model planned from the switch point ``k`` (its planned position and velocity, the phase there) to
        the new goal, and spliced after the points before it: (t, X, V) of the whole new path — or the reply of
        a refusal (a pose of a pose-space remainder out of reach)."""
        cols = src["cols"]
        tau_k = src["t0"] + float(t_all[k] - t_all[src["first"]])
        if tau_k >= src["duration"] - src["dt"] / 2:
            raise Conflict("goal: the movement is past its duration (arriving); plan a new movement")
        v_k = V_all[k, cols] if V_all is not None else np.zeros(len(cols))
        if pose:
            # the pose DMP continues from the frame's planned pose and twist at the switch point
            p_k, o_k, lin_k, ang_k = robot.frame_state(src["names"], X_all[k, cols], v_k, src["frame"])
            start = {"position": p_k.tolist(), "orientation": o_k.tolist()}
            start_velocity = [*lin_k.tolist(), *ang_k.tolist()]
        else:
            start, start_velocity = X_all[k, cols].tolist(), v_k.tolist()
        req = PlanRequest.from_wire({"goal": goal if pose else goal.tolist(), "start": start, "dt": src["dt"],
                                     "start_velocity": start_velocity, "t0": tau_k * stretch,
                                     "duration": src["duration"] * stretch, "origin": src["origin"]})
        with self.d.services.blame(summary["learner"], "plan"):
            result = model.plan(req)
        self.d.services.check_result(result, model, summary["learner"])
        n = len(result.t)
        Xr = np.tile(X_all[k], (n, 1))
        Vr = np.zeros_like(Xr)
        if pose:
            Xi, Vi, unreachable = self._pose_joints(ex.robot, src, result, X_all[k, cols], v_k)
            if unreachable:
                why = (f"pose {unreachable[0]} of the new remainder (t = {float(t_all[k] + result.t[unreachable[0]] - result.t[0]):.3f} s "
                       f"of the execution) is out of reach of {src['frame']!r}")
                return self._refused(ex, msg, f"refused: {why}", why, f"retarget refused: {why}")
            Xr[:, cols], Vr[:, cols] = Xi, Vi
        else:
            Xr[:, cols] = result.positions
            Vr[:, cols] = result.velocities
        t_new = np.concatenate([t_all[:k], t_all[k] + (result.t - result.t[0])])
        X_new = np.vstack([X_all[:k], Xr])
        V_new = np.vstack([V_all[:k] if V_all is not None else np.zeros((k, Xr.shape[1])), Vr])
        X_new = robot.unwrap(ex.names, X_new, near=X_all[k])
        return t_new, X_new, V_new

    def _parse(self, msg: dict, key: str):
        """The running execution a retarget names, its stored plan's model and the new goal, validated."""
        eid = self.d.keys.chunk(key, 1)
        ex = self.x.executions.get(eid)
        if ex is None:
            raise NotFound(f"execution {eid!r} does not exist (or finished long ago)")
        if ex.state != "running" or ex.cancel.is_set():
            state = "stopping" if ex.state == "running" else ex.state
            raise Conflict(f"execution {eid!r} is {state}" + (f" ({ex.reason})" if ex.reason else "")
                           + "; only a running execution can be retargeted")
        src = ex.source
        if src is None:
            raise BadRequest("execution: its plan was sent inline; a retarget replans a stored plan of a model "
                             "(execute {plan: <plan id>})")
        model, summary = self.d.services.model(src["model"])
        if not getattr(model, "retargetable", False):
            raise BadRequest(f"execution: a {summary['learner']} model cannot continue from its phase toward a new "
                             "goal (dmp and cartesian_dmp models can)")
        pose = src.get("space") == "pose"
        if pose:
            goal = msg.get("goal")
            if not isinstance(goal, dict) or not goal or set(goal) - {"position", "orientation"}:
                raise BadRequest("goal: a cartesian_dmp execution takes a pose {position: [x, y, z], "
                                 "orientation: [x, y, z, w]} (either part may be left out)")
            goal = {k: as_array(v, f"goal.{k}", ndim=1, cols=3 if k == "position" else 4).tolist()
                    for k, v in goal.items()}
        else:
            goal = as_array(msg.get("goal"), "goal", ndim=1, cols=len(src["names"]))
            self.d.robots.get(ex.robot).in_range(src["names"], goal, "goal")
        return ex, src, model, summary, pose, goal

    def _remainder_tube(self, ex: Execution, k: int, j0: int, t_all, tube_all, t_new, X_new, V_new):
        """The new remainder's tube before the swap (from sample ``near`` to ``s1``) and ``s0``, where the watch may
        still look; returns (tube, near, s0, s1)."""
        # certified from where the watch may still look (the tracking lag back from the last point sent) on;
        # the executed past needs no tube. Before the swap, from the switch point's segment to RETARGET_TUBE_S
        # past it, the old tube's samples before it kept (the path is the same there); the rest right after
        # the swap (_finish_tube), long before the streamer gets there
        s0 = max(0, int(np.searchsorted(t_new, t_new[j0] - self.x.opts["tracking_lag"])) - 3)
        s1 = min(len(t_new), int(np.searchsorted(t_new, t_new[k] + RETARGET_TUBE_S)) + 2)
        near = k - 1 if tube_all is not None and tube_all["t"][-1] >= t_all[k - 1] else s0
        if near == s0:
            levels, spans = TUBE_LEVELS, True
        else:
            # a short stretch that starts where the old path was certified: each sample on its own, from the
            # widest level the old tube had around the switch point down (most pass at the first)
            i = int(np.searchsorted(tube_all["t"], t_all[k]))
            e_star = float(tube_all["extra"][max(i - 4, 0):i + 4].max(initial=0.0))
            levels, spans = tuple(e for e in TUBE_LEVELS if e <= e_star) or TUBE_LEVELS[:1], False
        tube = self.d.robots.gate(ex.robot).tube(ex.names, t_new[near:s1], X_new[near:s1], V_new[near:s1],
                                                 self.d.gate_obstacles(ex.robot, ex.obstacles)[1], levels,
                                                 moving_start=near > 0, spans=spans)
        return tube, near, s0, s1

    # ---- a new goal while it runs ----
    def _refused(self, ex, msg: dict, said: str, why: str, reason: str, report: dict | None = None) -> dict:
        """A retarget's remainder refused: the old motion goes on (or, with ``stop_if_refused``, stops with
        ``reason``); an event and the reply say why."""
        stop = bool(msg.get("stop_if_refused", False))
        if stop:
            ex.abort(f"{reason}; stop_if_refused")
        self.d.emit("execution_retarget_refused", execution=ex.id, robot=ex.robot, why=why)
        out = {"execution": ex.id, "switched": False, "why": said, "state": "aborting" if stop else "running"}
        if report is not None:
            out["check"] = report
        return out

    def _pose_joints(self, robot: str, src: dict, result, x_k: np.ndarray, v_k: np.ndarray):
        """The joints of a pose-space remainder: warm-started IK along its poses from the joints at the switch
        point (as a pose plan gets them), the first point exactly the switch point's position and velocity.
        Returns (positions, velocities, indices of the poses out of reach)."""
        poses = result.extra["poses"]
        solver = self.d.robots.ik(robot, src["frame"])
        seed = solver.robot.to_q(solver.joint_names, x_k[None, :])[0]
        Xi, Vi, ok = joint_path(solver, result.t, poses["positions"], poses["orientations"], seed)
        Xi[0], Vi[0] = x_k, v_k
        return Xi, Vi, np.nonzero(~ok)[0].tolist()

    def _later(self, ex: Execution, s0: int, version: int) -> None:
        """Finish a remainder's tube on the executor's tube thread (starting a thread on the reply path waits
        for it to run: ~3 ms under load)."""
        self._tubes.put((ex, s0, version))
        with self._lock:
            if self._tube_thread is None:
                def work() -> None:
                    while True:
                        job = self._tubes.get()
                        if job is None:
                            return
                        self._finish_tube(*job)
                self._tube_thread = threading.Thread(target=work, name="motiond-tubes", daemon=True)
                self._tube_thread.start()

    def _finish_tube(self, ex: Execution, s0: int, version: int) -> None:
        """The certified tube of a swapped-in remainder from sample ``s0`` to its end (the swap certified its
        first RETARGET_TUBE_S). It replaces the partial one unless another retarget swapped again; a scene change
        meanwhile certifies it again against the new scene. A failure stops the robot."""
        with ex.lock:
            t_mine, X_mine, V_mine = ex.t, ex.X, ex.V
        try:
            while ex.state == "running" and ex.X is X_mine:
                t, X, V = t_mine[s0:], X_mine[s0:], None if V_mine is None else V_mine[s0:]
                tube = self.d.robots.gate(ex.robot).tube(ex.names, t, X, V,
                                                         self.d.gate_obstacles(ex.robot, ex.obstacles)[1],
                                                         moving_start=s0 > 0)
                with ex.lock:
                    if ex.X is not X_mine:
                        return
                    if self.d.scene.version == version:
                        ex.tube = tube
                        return
                version = self.d.scene.version
        except Exception as e:  # noqa: BLE001 - when in doubt, stop
            log.exception("the tube of %s's new remainder", ex.id)
            ex.abort(f"the certified tube of the new remainder could not be built: {type(e).__name__}: {e}")

    def follow_goals(self, ex: Execution) -> None:
        """``<ns>/executions/<id>/goal`` (a topic, ``{goal}`` in msgpack or JSON, e.g. a tracked target at up to
        50 Hz): each new goal retargets the execution; goals that arrive while one is being switched to are
        coalesced (the latest wins). Only a put on exactly this key counts: one on a wildcard
        (``executions/*/goal``) retargets nothing. Malformed goals and refusals are counted and said in events
        (``execution_goal_malformed`` at most once a second with the counts, ``execution_retarget_refused``),
        never a stop; ``execution_goals`` sums them up when the execution ends."""
        key = self.d.keys.execution(ex.id) + "/goal"
        latest: dict = {}
        wake = threading.Event()
        counts = {"received": 0, "retargeted": 0, "refused": 0, "malformed": 0, "not_exact": 0}
        said = [0.0]

        def malformed(why: str) -> None:
            counts["malformed"] += 1
            now = time.monotonic()
            if now - said[0] >= GOAL_EVENT_S:
                said[0] = now
                self.d.emit("execution_goal_malformed", execution=ex.id, robot=ex.robot, why=why,
                            malformed=counts["malformed"], not_exact=counts["not_exact"])

        def on_goal(payload: bytes, k: str) -> None:
            if k != key:                      # a wildcard put reaches every execution's subscriber
                counts["not_exact"] += 1
                return
            counts["received"] += 1
            try:
                msg = json.loads(payload) if payload[:1] == b"{" else codec.unpack(payload, 1 << 16)
            except Exception as e:  # noqa: BLE001 - not a goal message
                malformed(f"not msgpack or JSON: {type(e).__name__}")
                return
            if not (isinstance(msg, dict) and isinstance(msg.get("goal"), (list, dict))):
                malformed("expected {goal: [...]} or {goal: {position?, orientation?}}")
                return
            latest["msg"] = msg
            wake.set()
        sub = self.d.bus.subscribe(key, on_goal, direct=True)

        def follow() -> None:
            try:
                while ex.state == "running" and not ex.cancel.is_set():
                    if not wake.wait(0.05):
                        continue
                    wake.clear()
                    msg = latest.pop("msg", None)
                    if msg is None:
                        continue
                    try:
                        reply = self.retarget({"goal": msg["goal"]}, self.d.keys.execution(ex.id) + "/retarget")
                        counts["retargeted" if reply.get("switched") else "refused"] += 1
                    except Exception as e:  # noqa: BLE001 - a bad goal on a topic: said, the motion goes on
                        counts["refused"] += 1
                        self.d.emit("execution_retarget_refused", execution=ex.id, robot=ex.robot,
                                    why=f"{type(e).__name__}: {getattr(e, 'message', e)}")
            finally:
                try:
                    self.d.bus.unsubscribe(sub)
                except Exception:  # noqa: BLE001 - the bus is closing
                    pass
                if counts["received"] or counts["not_exact"]:
                    self.d.emit("execution_goals", execution=ex.id, robot=ex.robot, **counts)
        threading.Thread(target=follow, name=f"goals-{ex.id}", daemon=True).start()

    def stop(self) -> None:
        """End the tube thread (the daemon is stopping)."""
        self._tubes.put(None)


def _limits_only(report: dict) -> bool:
    """Whether a failed check failed on velocity or acceleration limits only (no collision, no position limit)."""
    kinds = {v.get("kind") for v in report.get("limit_violations") or []}
    return (not report.get("collision_count") and bool(kinds)
            and kinds <= {"velocity", "acceleration", "acceleration_mismatch", "velocity_mismatch"})


def slowed_remainder(rt, ex, msg, src, model, summary, pose, goal, robot, k, t_all, X_all, V_all, j0, t_new, X_new,
                     V_new):
    """Retargeter ``rt``'s remainder planned ``stretch`` times slower (the DMP's duration and its time at the
    switch point both stretched: the same phase there, the same position and velocity; a pose DMP's joints by
    IK along its slowed poses) and its check, or None when no stretch up to timing.MAX_STRETCH passes the
    limits (or a slowed pose is out of reach: the first refusal stands)."""
    from .. import timing
    joints = robot.columns(ex.names)
    s, _ = timing.least_stretch(ex.names, joints, t_new[j0:], X_new[j0:], V_new[j0:])
    for stretch in (s, 1.5 * s, 2.5 * s):
        if not 1.0 < stretch <= timing.MAX_STRETCH:
            return None
        planned = rt._plan_remainder(ex, msg, src, model, summary, pose, goal, robot, k, t_all, X_all, V_all,
                                     stretch=stretch)
        if isinstance(planned, dict):
            return None
        t2, X2, V2 = planned
        report = rt.d.check_trajectory(ex.robot, ex.names, t2[j0:] - t2[j0], X2[j0:], V2[j0:], None,
                                       ex.obstacles, start_velocity=V2[j0])
        if report["ok"]:
            report["stretch"] = float(stretch)
            return planned, report
        if not _limits_only(report):
            return None
    return None
