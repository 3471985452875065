"""What a plugin may use of the running daemon: the narrow door instead of the whole ``Daemon``.

Inputs, simulators and the lifecycle hooks receive a :class:`PluginContext`; with it
a plugin publishes and subscribes (msgpack dicts in and out, payloads size-checked),
builds its keys, logs under its own name, and looks up robots — nothing else.

    ctx.publish(ctx.keys.joint_states("panda"), {"t": time.time(), "names": [...], "positions": [...]})
    sub = ctx.subscribe(ctx.keys.command("panda"), lambda msg, key: ...)
    ctx.unsubscribe(sub)

Two keys are special, so that a robot simulated inside the daemon can neither be moved nor
misreported by another client on the bus: joint states a plugin publishes for a robot are
handed to the executor in-process (and published for everyone else to see), and the
executor then takes that robot's state *only* from there — joint states other sessions
publish on its key are counted as ``foreign`` (``info.joint_state_sources``) and ignored;
a subscription to exactly a robot's ``command`` key receives the executor's command points
in-process, never what other sessions put on that key.
"""

from __future__ import annotations

import logging
from typing import Callable

from . import codec
from .keys import Keys


class PluginContext:
    """The daemon as a plugin sees it.

    keys: the daemon's :class:`daemon.keys.Keys` (its namespace); log: a logger named
    ``motiond.plugin.<plugin>``; max_payload: the largest message [bytes] the daemon accepts;
    config: this plugin's table of the TOML (``[plugins.<plugin>]``, empty when absent).
    """

    def __init__(self, daemon, plugin: str):
        self._d = daemon
        self.plugin = plugin
        self.keys: Keys = daemon.keys
        self.log = logging.getLogger(f"motiond.plugin.{plugin}")
        self.max_payload: int = daemon.cfg.max_payload
        self.config: dict = dict(daemon.cfg.plugins.get(plugin, {}))
        self._robots: frozenset | None = None     # robot names, for the in-process keys (looked up once)

    # ---- robots ----
    def robot(self, name: str, field: str = "robot"):
        """The :class:`daemon.robot.Robot` called ``name`` (``BadRequest`` naming ``field`` if unknown)."""
        return self._d.robots.get(name, field)

    def robot_config(self, name: str) -> dict:
        """The daemon config's ``[robots.<name>]`` table (empty for a preset used as it is): what builds the
        same robot in another process (a simulator's rollout workers)."""
        return dict(self._d.cfg.robots.get(name, {}))

    def robot_names(self) -> list[str]:
        return self._d.robots.names()

    def ik(self, robot: str, frame: str | None = None):
        """The daemon's cached IK solver of ``frame`` (default: the end effector): ``solve(P, O, seed)``."""
        return self._d.robots.ik(robot, frame)

    # ---- the world ----
    def obstacles(self, robot: str) -> tuple[int, list[dict]]:
        """The scene version and the static obstacles the gate checks ``robot`` against (the config's
        ``[[obstacles]]`` and the scene), in wire form: ``{name, shape, size, pose, frame?, vertices?}``."""
        return self._d.static_obstacles(robot)

    def on_scene_change(self, callback: Callable[[int, list], None]) -> None:
        """Call ``callback(version, changed_names)`` after every scene change (in the changing thread)."""
        self._d.scene.listeners.append(callback)

    # ---- bus ----
    def publish(self, key: str, msg: dict) -> None:
        """Publish a dict (numpy arrays become typed arrays) on ``key`` (a robot's joint states: also to the
        executor, in-process — the module docstring)."""
        robot = self._robot_of(key, "joint_states")
        if robot is not None:
            self._d.executor.states.feed(robot, msg)
        self._d.bus.publish(key, codec.pack(msg))

    def _robot_of(self, key: str, kind: str) -> str | None:
        """The robot whose exact ``<ns>/robots/<robot>/<kind>`` key this is, or None."""
        prefix = f"{self.keys.ns}/robots/"
        if key.startswith(prefix) and key.endswith("/" + kind):
            robot = key[len(prefix):-len(kind) - 1]
            if self._robots is None:          # the configured and registered robots: fixed once the daemon runs
                self._robots = frozenset(self._d.robots.names())
            if robot in self._robots:
                return robot
        return None

    def subscribe(self, key: str, callback: Callable[[dict, str], None]):
        """Call ``callback(msg, key)`` for every message on ``key`` (wildcards allowed). A payload that is
        too large or not msgpack is logged and dropped; an exception in ``callback`` is logged."""
        robot = self._robot_of(key, "command")
        if robot is not None:             # the executor's points, in-process: nobody else can command it
            def local(msg: dict, k: str) -> None:
                try:
                    callback(msg, k)
                except Exception as e:      # the executor aborts the execution, once, naming the plugin
                    raise RuntimeError(f"plugin {self.plugin!r} failed on a command point: "
                                       f"{type(e).__name__}: {e}") from e
            self._d.local_commands.setdefault(robot, []).append(local)
            return ("local", robot, local)

        def on_sample(payload: bytes, k: str) -> None:
            try:
                msg = codec.unpack(payload, self.max_payload)
            except Exception as e:  # noqa: BLE001 - a bad message is dropped, never fatal
                self.log.debug("dropped a message on %s: %s", k, e)
                return
            try:
                callback(msg, k)
            except Exception:  # noqa: BLE001
                self.log.exception("plugin %r: subscriber of %s failed", self.plugin, k)
        return self._d.bus.subscribe(key, on_sample)

    def unsubscribe(self, sub) -> None:
        if isinstance(sub, tuple) and sub[:1] == ("local",):
            listeners = self._d.local_commands.get(sub[1], [])
            if sub[2] in listeners:
                listeners.remove(sub[2])
            return
        self._d.bus.unsubscribe(sub)

    # ---- another protocol on the same bus (a driver's: ROS 2 over rmw_zenoh) ----
    def publish_bytes(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish bytes in another protocol's format on ``key`` (nothing is checked or converted)."""
        self._d.bus.publish_raw(key, payload, attachment)

    def subscribe_bytes(self, key: str, callback: Callable[[bytes, str, bytes | None], None]):
        """``callback(payload, key, attachment)`` for every sample on ``key``, raw, in Zenoh's thread (keep it
        short; an exception is logged). ``unsubscribe`` ends it."""
        return self._d.bus.subscribe_raw(key, callback)

    def query_bytes(self, key: str, payload: bytes, attachment: bytes | None,
                    callback: Callable[[bool, bytes, bytes | None], None], timeout: float = 2.0) -> None:
        """Call a service in another protocol's format (a ROS 2 service over rmw_zenoh) without waiting:
        ``callback(ok, payload, attachment)`` per reply, in Zenoh's thread (keep it short)."""
        self._d.bus.query_raw(key, payload, attachment, callback, timeout)

    def token(self, key: str):
        """Declare a liveliness token (a ROS 2 node's graph presence): it lasts while the daemon runs, or until
        ``undeclare()`` on what this returns."""
        return self._d.bus.token(key)

    def watch_alive(self, key: str, callback: Callable[[str, bool], None]) -> None:
        """``callback(token_key, alive)`` as liveliness tokens matching ``key`` appear and go."""
        self._d.bus.watch_alive(key, callback)

    def alive(self, key: str, timeout: float = 1.0) -> list[str]:
        """The liveliness tokens matching ``key`` now."""
        return self._d.bus.alive(key, timeout=timeout)

    def session_id(self) -> str:
        """The daemon's Zenoh session id (hex): what other protocols' graph tokens carry."""
        return self._d.bus.zid()

    def forget(self, key: str) -> None:
        """Release the publisher kept for ``key`` (after a plugin's last message on it)."""
        self._d.bus.forget(key)

    def emit(self, event: str, **fields) -> None:
        """Publish ``{event, time, plugin, ...}`` on ``<ns>/events``."""
        self._d.emit(event, plugin=self.plugin, **fields)
