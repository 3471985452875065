"""The services' shared parts: learners, demos and models looked up (cached), a plugin's errors blamed on it."""

from __future__ import annotations

import logging
import math
import threading
from collections import OrderedDict
from contextlib import contextmanager

import numpy as np

from ..errors import BadRequest, Internal, MotiondError
from ..learning import Demo

ACTIVE = "active_model"


def _non_finite(value, path: str) -> str | None:
    """The path of the first NaN or infinite number inside ``value`` (dicts, lists, arrays), or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "fc" and not np.all(np.isfinite(value)):
            return path
        if value.dtype == object:
            for i, v in enumerate(value.ravel()):
                found = _non_finite(v, f"{path}[{i}]")
                if found:
                    return found
        return None
    if isinstance(value, dict):
        for k, v in value.items():
            found = _non_finite(v, f"{path}.{k}")
            if found:
                return found
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            found = _non_finite(v, f"{path}[{i}]")
            if found:
                return found
    return None


class ServiceBase:
    """The services' shared state (the table is in :mod:`.table`)."""

    def __init__(self, daemon):
        self.d = daemon
        self.store = daemon.store
        self.host = daemon.host
        self._learners: dict[str, object] = {}
        self._models: OrderedDict[str, object] = OrderedDict()
        self._lock = threading.Lock()
        self._update_lock = threading.Lock()
        self._refining: OrderedDict[str, object] = OrderedDict()     # ask/tell sessions
        self._rollout_sims: dict = {}

    # ---- helpers ----
    @contextmanager
    def blame(self, learner: str, what: str):
        """An unexpected exception inside a learner plugin is an ``internal`` error naming the learner, its
        plugin and the method (our own errors — bad_request and the like — pass through unchanged)."""
        try:
            yield
        except MotiondError:
            raise
        except Exception as e:  # noqa: BLE001 - anything else is the plugin's bug
            plugin = self.plugin_of(learner)
            logging.getLogger("motiond.services").exception("learner %r (plugin %r) failed in %s", learner, plugin, what)
            raise Internal(f"learner {learner!r} (plugin {plugin!r}) failed in {what}: {type(e).__name__}: {e}") from e

    def learner(self, name: str):
        with self._lock:
            if name not in self._learners:
                cls = self.host.get("learners", name)
                if cls is None:
                    raise BadRequest(f"learner: unknown learner {name!r}; registered: {self.host.names('learners')}")
                self._learners[name] = cls()
            return self._learners[name]

    def demo(self, demo_id: str) -> Demo:
        return Demo.from_wire(self.store.get_demo(demo_id), demo_id=demo_id)

    def model(self, model_id: str | None):
        """The loaded model ``model_id`` (or the active one), cached; with its summary."""
        if model_id is None:
            model_id = self.store.get_setting(ACTIVE)
            if model_id is None:
                raise BadRequest("model: no model given and no model is active (learn one, or models/activate)")
        summary = self.store.get_model_summary(model_id)       # it exists (and was not deleted meanwhile)
        with self._lock:
            model = self._models.get(model_id)
            if model is not None:
                self._models.move_to_end(model_id)
        if model is None:
            summary, data = self.store.get_model(model_id)
            with self.blame(summary["learner"], "load"):
                model = self.learner(summary["learner"]).load(data)
            with self._lock:
                self._models[model_id] = model
                while len(self._models) > 32:
                    self._models.popitem(last=False)
        return model, summary

    def _summary(self, summary: dict) -> dict:
        return {**summary, "active": summary["id"] == self.store.get_setting(ACTIVE)}

    def plugin_of(self, learner: str) -> str:
        entry = self.host.registry["learners"].get(learner)
        return entry.plugin if entry is not None else "?"

    def _store_model(self, learner: str, model, summary: dict, data: dict) -> str:
        """Store a learner's model; what msgpack cannot encode (its fit report or ``to_data``) is the plugin's
        fault and is named so."""
        try:
            return self.store.add_model(learner, model.robot, summary, data)
        except (TypeError, ValueError, OverflowError) as e:
            logging.getLogger("motiond.services").exception("learner %r (plugin %r): its model cannot be stored",
                                                            learner, self.plugin_of(learner))
            raise Internal(f"learner {learner!r} (plugin {self.plugin_of(learner)!r}): its fit report or to_data() "
                           f"holds what msgpack cannot encode: {type(e).__name__}: {e}") from e
