"""Refinement by reinforcement learning: refine (whole, on a simulator) and ask/tell sessions."""

from __future__ import annotations

import math
import time

import numpy as np

from ..errors import BadRequest, Conflict, NotFound
from ..store import public
from .base import ACTIVE, ServiceBase

class RefineServices(ServiceBase):
    # ---- refinement (daemon/refine.py) ----
    def rollout_simulator(self, kind: str, robot: str):
        """A simulator instance for rollouts only (never started: no topics), cached per (kind, robot)."""
        key = (kind, robot)
        with self._lock:
            sim = self._rollout_sims.get(key)
        if sim is None:
            cls = self.host.get("simulators", kind)
            if cls is None:
                raise BadRequest(f"simulator: unknown simulator {kind!r}; registered: {self.host.names('simulators')}")
            sim = cls(self.d.context(self.host.plugin_of("simulators", kind)), robot, rate=self.d.cfg.sim_rate)
            if not hasattr(sim, "rollout"):
                raise BadRequest(f"simulator: {kind!r} offers no rollout (a faster-than-real-time run for learning)")
            with self._lock:
                sim = self._rollout_sims.setdefault(key, sim)
        return sim

    def refine(self, msg):
        from ..refine import Session
        session = Session(self, msg)
        episodes = int(msg.get("episodes", 100))
        deadline = time.monotonic() + float(msg.get("max_seconds", 300.0))
        initial, _, initial_log = session.evaluate(session.first)
        stopped = "episodes"
        while session.episodes < episodes:
            if time.monotonic() > deadline:
                stopped = "max_seconds"
                break
            if self.d.stopping():          # SIGTERM: answer with what was learned, never hold the stop up
                stopped = "daemon_stopping"
                break
            cands = session.ask()
            session.run(cands)
            self.d.emit("refine_progress", model=session.parent["id"], episodes=session.episodes,
                        best_return=session.power.best()[1], iteration_returns=session.power.returns[-len(cands):])
        return self._refined(session, msg, (initial, initial_log), stopped)

    def _expire_sessions(self) -> None:
        """Close the ask/tell sessions nobody used for ``refine.SESSION_IDLE_S`` (caller holds the lock)."""
        from .. import refine
        now = time.monotonic()
        for sid in [k for k, v in self._refining.items() if now - v.used > refine.SESSION_IDLE_S]:
            del self._refining[sid]

    def refine_start(self, msg):
        from ..refine import Session
        from ..store import new_secret
        with self._lock:
            self._expire_sessions()
            self._room_for_a_session()
        session = Session(self, msg)            # built outside the lock (it plans); the room checked again
        session.id = new_secret("r")          # the opener's capability: events carry only public(id)
        with self._lock:
            self._room_for_a_session()
            self._refining[session.id] = session
        return self._candidates(session)

    def _room_for_a_session(self) -> None:
        """Refuse a new refinement session when the table is full: never evict another client's (caller holds
        the lock)."""
        from ..refine import MAX_SESSIONS, SESSION_IDLE_S
        if len(self._refining) >= MAX_SESSIONS:
            idle = time.monotonic() - min(v.used for v in self._refining.values())
            raise Conflict(f"session: {len(self._refining)} refinement sessions are open, the most this daemon "
                           f"keeps; refine/stop one, or wait (the longest idle, {idle:.0f} s, closes at "
                           f"{SESSION_IDLE_S:.0f} s)")

    def _session(self, sid: str):
        from .. import refine
        with self._lock:
            self._expire_sessions()
            session = self._refining.get(sid)
            if session is not None:
                session.used = time.monotonic()
        if session is None:
            raise NotFound(f"session: no refinement session {public(sid)!r}… (finished, or idle for more than "
                           f"{refine.SESSION_IDLE_S:.0f} s)")
        return session

    def refine_tell(self, msg):
        session = self._session(msg["session"])
        with session.lock:
            session.tell(msg["returns"])
            self.d.emit("refine_progress", session=public(session.id), episodes=session.episodes,
                        best_return=session.power.best()[1])
            return self._candidates(session)

    def refine_stop(self, msg):
        session = self._session(msg["session"])
        with session.lock:
            with self._lock:
                self._refining.pop(session.id, None)
            return self._refined(session, msg, (None, None), "stop")

    def _candidates(self, session) -> dict:
        candidates = session.ask()
        best = session.power.best()[1]
        reply = {"session": session.id, "iteration": session.episodes // session.power.rollouts,
                 "episodes": session.episodes, "best_return": None if best != best else best,
                 "candidates": [{"index": i, "safe": c["safe"], "why": c["why"], "plan": c["plan"],
                                 "check": c["check"]} for i, c in enumerate(candidates)]}
        session.compact()          # the reply holds the plans now; the session keeps θ until the client tells
        return reply

    def _refined(self, session, msg, initial: tuple, stopped: str) -> dict:
        """The refined model from the best episode; ``initial`` = (return, log return) of the movement refined
        (None, None in ask/tell, where the client evaluated)."""
        initial, initial_log = initial
        theta, best = session.power.best()
        if best != best:
            raise BadRequest("session: no episode was evaluated; tell returns first")
        best_log = max(session.power.log_returns)
        if initial is not None and initial_log >= best_log:      # nothing explored did better: the movement stays
            theta, best, best_log = session.theta0, initial, initial_log
        final = session.candidate(theta)
        model = final.get("model") or session.model.with_parameters(theta)
        parent = session.parent
        _, parts, _ = session.evaluate(final) if initial is not None else (None, {}, None)
        T = session.temperature
        costs = {"initial_cost": None if initial_log is None else -T * initial_log,
                 "best_cost": -T * best_log if initial is not None and math.isfinite(best_log) else None}
        summary = {"learner": parent["learner"], "version": model.version, "robot": model.robot,
                   "space": model.space, "joint_names": list(model.joint_names), "demos": list(parent.get("demos", [])),
                   "params": getattr(model, "params", {}), "duration": float(model.duration),
                   "parent": parent["id"], "fit": {"refined": {"episodes": session.episodes, "best_return": best,
                                                                "rewards": session.terms}}}
        model_id = self.store.add_model(parent["learner"], model.robot, summary, model.to_data())
        if msg.get("activate", False):
            self.store.set_setting(ACTIVE, model_id)
        self.d.emit("model_refined", id=model_id, parent=parent["id"], best_return=best)
        targets = [(f"{t['term']} {i}", t["point"]) for i, t in enumerate(session.terms)
                   if t["term"] in ("via", "goal") and isinstance(t.get("point"), list) and len(t["point"]) == 3]
        self.d.viz.refine(public(session.id) if session.id else model_id, np.array(session.power.returns), targets)
        if final["plan"] is not None:        # the refined movement, drawn beside the plans (and the demo)
            self.d.viz.plan(f"{model_id}-refined", {**final["plan"], "robot": model.robot})
        full, _ = self.store.get_model(model_id)
        return {"model": self._summary(full), "parent": parent["id"], "returns": list(session.power.returns),
                "best_return": float(best), "initial_return": initial, "episodes": session.episodes,
                "unsafe": session.unsafe, "backed_off": session.backed_off, "costs": parts, "stopped": stopped,
                **costs}
