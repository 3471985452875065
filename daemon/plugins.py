"""The plugin manager: one door (entry-point group ``motiond``) for built-ins and third parties.

``MOTIOND_PLUGINS=dmp,robots`` restricts loading to the named entry points (the
names in ``[project.entry-points.motiond]``: the built-ins are ``dmp``, ``cartesian_dmp``,
``promp``, ``motion_library``, ``robots``, ``inputs``, ``simulators``, ``drivers``; unset or empty:
load all). ``motiond plugins`` lists what loaded and from where, and what failed to.

A plugin that fails to import, or whose ``register_*`` hook raises, is reported
(``failed``: in ``motiond plugins`` and in ``info``) and the others load. A plugin
that registers nothing, or defines a function that looks like a misspelled hook,
is a warning in the log.
"""

from __future__ import annotations

import importlib.metadata
import logging
import os
from dataclasses import dataclass, field

import pluggy

from . import hookspecs
from .errors import PluginError

log = logging.getLogger("motiond.plugins")
GROUP = "motiond"
ENV_FILTER = "MOTIOND_PLUGINS"
KINDS = ("robots", "inputs", "learners", "simulators", "drivers", "rewards")


@dataclass
class PluginInfo:
    name: str
    module: str
    distribution: str | None
    registered: dict[str, list[str]] = field(default_factory=dict)


@dataclass
class Entry:
    obj: object
    plugin: str


class PluginHost:
    """Loads plugins and holds the registry ``kind -> name -> Entry``."""

    def __init__(self):
        self.pm = pluggy.PluginManager(GROUP)
        self.pm.add_hookspecs(hookspecs)
        self.registry: dict[str, dict[str, Entry]] = {k: {} for k in KINDS}
        self.plugins: dict[str, PluginInfo] = {}
        self.failed: list[dict] = []          # {name, entry, error}: plugins that did not load

    # ---- loading ----
    def load_entry_points(self, only: list[str] | None = None) -> None:
        if only is None:
            env = os.environ.get(ENV_FILTER, "").strip()
            only = [s.strip() for s in env.split(",") if s.strip()] or None
        eps = importlib.metadata.entry_points(group=GROUP)
        known = {ep.name for ep in eps}
        if only:
            missing = sorted(set(only) - known)
            if missing:
                raise PluginError(f"{ENV_FILTER} names unknown plugin(s) {missing}; installed: {sorted(known)}")
        # motiond's own plugins first: a third party that registers a built-in name (kinematic, dmp, panda)
        # is then the one refused, naming both, and nothing of the built-in plugin is lost
        builtin = lambda e: e.dist is not None and e.dist.name == "motiond"  # noqa: E731
        for ep in sorted(eps, key=lambda e: (not builtin(e), e.name)):
            if only and ep.name not in only:
                continue
            try:
                mod = ep.load()
                dist = ep.dist.name if ep.dist is not None else None
                self.register_plugin(mod, ep.name, distribution=dist)
            except Exception as e:  # noqa: BLE001 - one broken plugin must not stop the others
                error = f"{type(e).__name__}: {e}"
                log.error("plugin %r (%s) did not load: %s", ep.name, ep.value, error)
                self.failed.append({"name": ep.name, "entry": ep.value, "error": error})

    def register_plugin(self, plugin: object, name: str, distribution: str | None = None) -> PluginInfo:
        """Register one plugin object and run its ``register_*`` hooks."""
        if name in self.plugins:
            raise PluginError(f"plugin name {name!r} is already loaded (from {self.plugins[name].module})")
        module = getattr(plugin, "__name__", type(plugin).__name__)
        info = PluginInfo(name, module, distribution)
        self.pm.register(plugin, name=name)
        self.plugins[name] = info
        try:
            for kind in KINDS:
                for impl in getattr(self.pm.hook, f"register_{kind}").get_hookimpls():
                    if impl.plugin is plugin:
                        impl.function(register=self._registrar(kind, info))
        except Exception:
            self.unregister_plugin(name)
            raise
        hooks = {h for h in dir(hookspecs) if h.startswith(("register_", "daemon_"))}
        near = [f for f in dir(plugin) if f.startswith(("register", "daemon")) and f not in hooks
                and callable(getattr(plugin, f, None))]
        if near:
            log.warning("plugin %r: %s look like hooks but are not (hooks: %s)", name, near, sorted(hooks))
        elif not info.registered and not any(
                impl.plugin is plugin for h in hooks for impl in getattr(self.pm.hook, h).get_hookimpls()):
            log.warning("plugin %r (%s) registers nothing: no @hookimpl function found", name, module)
        return info

    def unregister_plugin(self, name: str) -> None:
        self.pm.unregister(name=name)
        self.plugins.pop(name, None)
        for entries in self.registry.values():
            for key in [k for k, e in entries.items() if e.plugin == name]:
                del entries[key]

    def _registrar(self, kind: str, info: PluginInfo):
        def register(obj, name: str | None = None):
            name = name or getattr(obj, "name", None)
            if not name or not isinstance(name, str):
                raise PluginError(f"plugin {info.name!r}: {kind} entry {obj!r} needs a name")
            if name in self.registry[kind]:
                other = self.registry[kind][name].plugin
                raise PluginError(f"duplicate {kind[:-1]} name {name!r}: registered by plugin {other!r} "
                                  f"and again by plugin {info.name!r}")
            self.registry[kind][name] = Entry(obj, info.name)
            info.registered.setdefault(kind, []).append(name)
        return register

    # ---- lookup ----
    def names(self, kind: str) -> list[str]:
        return sorted(self.registry[kind])

    def get(self, kind: str, name: str):
        entry = self.registry[kind].get(name)
        return None if entry is None else entry.obj

    def plugin_of(self, kind: str, name: str) -> str:
        """The name of the plugin that registered ``name`` of ``kind``."""
        return self.registry[kind][name].plugin

    def call(self, hook: str, context) -> None:
        """Call a lifecycle hook of every plugin, each with its own context: ``context(plugin_name)``.
        A hook that raises is logged with its plugin's name; the others still run."""
        for impl in getattr(self.pm.hook, hook).get_hookimpls():
            try:
                impl.function(context=context(impl.plugin_name))
            except Exception:  # noqa: BLE001 - one plugin's hook must not stop the daemon or the others
                log.exception("plugin %r: %s failed", impl.plugin_name, hook)
