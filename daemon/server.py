"""The daemon's lifecycle, top to bottom: startup → serve → shutdown.

Signal handlers only set a flag; every wait has a timeout; shutdown runs in the
reverse order of startup and closes the Zenoh session last so final messages
(the ``stopped`` event) get out.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time

from . import codec, handoff, heap, schemas
from .bus import Bus
from .config import Config
from .context import PluginContext
from .errors import BadRequest, ConfigError, Internal, StartError
from .keys import FLEET, Keys, fleet_key, parse_fleet_key
from .plugins import PluginHost
from .execution import Executor
from .recorder import Recorder
from .roles import for_daemon, role_of
from .robots import RobotManager
from .scene import Scene
from .services import Services
from .store import Store, StoreDamaged
from .viz import Viewer

log = logging.getLogger("motiond")


def pin_blas_threads() -> None:
    """One BLAS thread: on 2-core machines BLAS threading made timings swing 10×."""
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except Exception:  # noqa: BLE001 - threadpoolctl missing or no BLAS found
        pass


SWITCH_INTERVAL_S = 0.001  # [s] CPython's default 5 ms let a request's pure-Python loop hold the GIL that long


def realtime_friendly() -> None:
    """The interpreter tuned for the real-time threads (daemon/handoff.py has the GIL's other half, and freezes
    the collector's old objects while an execution streams): a shorter switch interval (a command point waited
    up to 37 ms behind four refines and an ik; 15 ms with this)."""
    if sys.getswitchinterval() > SWITCH_INTERVAL_S:
        sys.setswitchinterval(SWITCH_INTERVAL_S)


class Daemon:
    def __init__(self, cfg: Config, host: PluginHost | None = None):
        self.cfg = cfg
        self.keys = Keys(cfg.namespace)
        self.host = host
        self.store: Store | None = None
        self.bus: Bus | None = None
        self.services: Services | None = None
        self._stop = threading.Event()
        self.started = False
        self._lock_file = None
        self._contexts: dict = {}

    # ---- startup ----
    def start(self) -> "Daemon":
        """Start everything, or — when a step fails — undo the steps that ran and raise (StartError for the
        failures a user can act on: port in use, data directory locked, store damaged)."""
        try:
            return self._start()
        except BaseException:
            self._undo_start()
            raise

    def _undo_start(self) -> None:
        """Close what a failed start opened, in reverse order (each part that exists)."""
        for name in ("executor", "recorder", "bus", "viz", "store"):
            part = getattr(self, name, None)
            if part is None:
                continue
            try:
                part.stop_all() if name == "executor" else part.close()
            except Exception:  # noqa: BLE001 - best effort: the start already failed
                log.debug("undoing %s after a failed start", name, exc_info=True)
        for sim in getattr(self, "simulators", {}).values():
            sim.stop()
        if getattr(self, "_lock_file", None) is not None:
            self._lock_file.release()
            self._lock_file = None

    def _lock_data_dir(self) -> None:
        """One daemon per data directory: a second one refuses while the first holds ``motiond.lock``."""
        from filelock import FileLock, Timeout
        self.cfg.data_dir.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(self.cfg.data_dir / "motiond.lock"), timeout=0)
        pid_file = self.cfg.data_dir / "motiond.pid"
        try:
            lock.acquire()
        except Timeout:
            who = pid_file.read_text().strip() if pid_file.exists() else "?"
            raise StartError(f"data directory {self.cfg.data_dir} is in use by another motiond (pid {who}); "
                             "stop it, or give this one another --data-dir") from None
        pid_file.write_text(f"{os.getpid()}\n")
        self._lock_file = lock

    def _start(self) -> "Daemon":
        pin_blas_threads()
        heap.limit_arenas()
        if self.host is None:
            self.host = PluginHost()
            self.host.load_entry_points()
        self._lock_data_dir()
        try:
            self.store = Store(self.cfg.data_dir)
        except StoreDamaged as e:
            raise StartError(str(e)) from None
        self.robots = RobotManager(self.host, self.cfg, self.store)
        try:
            self.robots.validate_config()
        except ConfigError as e:
            raise StartError(str(e)) from None
        self.scene = Scene(self.store, self.robots)
        self.services = Services(self)
        self.viz = Viewer(self.cfg, self.robots)
        self.bus = Bus.for_daemon(self.cfg)
        self.roles = for_daemon(self.cfg, [*self.services.TABLE, *self.services.PATTERNS], self.bus)
        if self.cfg.json_topics:
            self.bus.mirror = self.keys.json_mirror(self.cfg.json_topics)
        self._one_per_namespace()
        self.recorder = Recorder(self)
        self.recorder.start()          # recovers recordings a crash left open
        self.local_commands: dict = {}       # robot -> in-process command listeners (its simulator)
        self.executor = Executor(self)
        self.scene.listeners += [self._scene_changed, self.executor.on_scene_change]
        self.viz.scene(self.scene.get(), self.robots.names())
        self.simulators = {}
        for spec in self.cfg.simulate:           # "panda" or "panda:kinematic"
            robot, _, kind = spec.partition(":")
            try:
                self.start_simulator(robot, kind or "kinematic")
            except BadRequest as e:
                raise StartError(f"simulate {spec!r}: {e.message}") from None
        self.drivers = {}
        self._start_drivers()
        # the services last: a request that arrives as soon as one is declared finds every part in place
        light, small = self.services.LIGHT, self.services.SMALL
        for name, (req_schema, reply_schema, method) in self.services.TABLE.items():
            self.bus.serve(self.keys.service(name), self._handler(name, req_schema, reply_schema,
                                                                  getattr(self.services, method)), light=name in light,
                           long="teach" if name in self.services.TEACH else name in self.services.LONG,
                           max_payload=self.services.SMALL_PAYLOAD if name in small else None,
                           role=role_of(name, self.roles))
        for pattern, (req_schema, reply_schema, method) in self.services.PATTERNS.items():
            self.bus.serve(self.keys.service(pattern), self._handler(pattern, req_schema, reply_schema,
                                                                     getattr(self.services, method), with_key=True),
                           light=pattern in light,
                           max_payload=self.services.SMALL_PAYLOAD if pattern in small else None,
                           role=role_of(pattern, self.roles))
        self.bus.token(self.keys.alive(self.cfg.name))
        # the fleet: one token per daemon under one prefix (motiond fleet lists them); others coming and going
        self.bus.token(fleet_key(self.cfg.name, self.cfg.namespace))
        self.bus.watch_alive(f"{FLEET}/**", self._fleet_changed)
        self.started = True
        self.host.call("daemon_started", self.context)
        self.emit("started", name=self.cfg.name)
        realtime_friendly()
        log.info("motiond %r serving on %s (namespace %r, data %s)", self.cfg.name,
                 ", ".join(self.bus.locators()) or "(no endpoint)", self.cfg.namespace, self.cfg.data_dir)
        return self

    def _one_per_namespace(self) -> None:
        """Refuse to serve a namespace another daemon already serves (its liveliness token ``<ns>/alive/<name>``,
        seen across every connected machine): two daemons in one namespace would both run every execute."""
        # a daemon that connects somewhere (or has its own Zenoh config) waits for the tokens of what it reached;
        # one that only listens has nobody connected yet at this point: one look is enough
        wait = 1.0 if (self.cfg.connect or self.cfg.zenoh_config) else 0.0
        deadline = time.monotonic() + wait
        while True:
            held = self.bus.alive(self.keys.alive("*"), timeout=1.0)
            if held or time.monotonic() >= deadline:
                break
            time.sleep(0.1)
        if held:
            who = ", ".join(sorted(k.rsplit("/", 1)[-1] for k in held))
            raise StartError(f"namespace {self.cfg.namespace!r} is already served by daemon {who} ({held[0]}); stop it, "
                             "or start this one with another --namespace")

    def _handler(self, name, req_schema, reply_schema, method, with_key=False):
        return request_handler(name, req_schema, reply_schema, method, with_key, self.cfg.max_payload,
                               self.cfg.check_replies)

    # ---- serve ----
    def serve_forever(self, poll: float = 0.05) -> None:
        while not self._stop.wait(poll):
            pass

    def request_stop(self) -> None:
        self._stop.set()

    def stopping(self) -> bool:
        """Whether a stop was asked for (long work checks it and ends early)."""
        return self._stop.is_set()

    # ---- shutdown ----
    def stop(self) -> None:
        if not self.started:
            return
        self.started = False
        self._stop.set()
        self.host.call("daemon_stopping", self.context)
        self.executor.stop_all()       # the robots stop first
        self.recorder.close()
        for sim in self.simulators.values():
            sim.stop()
        for drv in getattr(self, "drivers", {}).values():
            try:
                drv.stop()
            except Exception:  # noqa: BLE001 - a driver's failure never holds up the stop
                log.exception("driver of %s did not stop cleanly", drv)
        for sim in list(self.services._rollout_sims.values()):      # rollout-only simulators: their workers
            if hasattr(sim, "close_workers"):
                sim.close_workers()
        self.emit("stopped", name=self.cfg.name)
        # the rerun child finishes its recording while the bus drains the answers in flight: a stop takes the
        # longer of the two (well under a second), not their sum
        viz = threading.Thread(target=self.viz.close, name="motiond-viz-close")
        viz.start()
        self.bus.close()
        viz.join()
        self.store.close()
        if self._lock_file is not None:
            self._lock_file.release()
            self._lock_file = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _start_drivers(self) -> None:
        """A driver per robot table with ``driver = "<name>"`` (hookspecs.register_drivers), its options the
        table ``[robots.<robot>.<name>]``; a robot is driven or simulated, not both."""
        simulated = {spec.partition(":")[0] for spec in self.cfg.simulate}
        for robot, table in self.cfg.robots.items():
            kind = table.get("driver")
            if kind is None:
                continue
            if not isinstance(kind, str):
                raise StartError(f"robots.{robot}.driver: expected a driver's name; registered: "
                                 f"{self.host.names('drivers')}")
            cls = self.host.get("drivers", kind)
            if cls is None:
                raise StartError(f"robots.{robot}.driver: unknown driver {kind!r}; registered: "
                                 f"{self.host.names('drivers')}")
            if robot in simulated and not getattr(cls, "mirror", False):    # a mirror (ros2_publish) commands nothing
                raise StartError(f"robots.{robot}: driven by {kind!r} and simulated too; a robot is one or the other")
            options = table.get(kind, {})
            if not isinstance(options, dict):
                raise StartError(f"robots.{robot}.{kind}: expected a table of the driver's options")
            try:
                drv = cls(self.context(self.host.plugin_of("drivers", kind)), robot, dict(options))
            except (ConfigError, BadRequest) as e:
                raise StartError(f"robots.{robot}.{kind}: {getattr(e, 'message', e)}") from None
            drv.start()
            self.drivers[robot] = drv

    def start_simulator(self, robot: str, kind: str = "kinematic"):
        cls = self.host.get("simulators", kind)
        if cls is None:
            raise BadRequest(f"simulate: unknown simulator {kind!r}; registered: {self.host.names('simulators')}")
        sim = cls(self.context(self.host.plugin_of("simulators", kind)), robot, rate=self.cfg.sim_rate)
        old = self.simulators.get(robot)
        if old is not None:          # one simulator per robot: the one replaced stops publishing first
            old.stop()
        sim.start()
        self.simulators[robot] = sim
        return sim

    # ---- used by services and plugins ----
    def context(self, plugin: str) -> PluginContext:
        """The narrow view of this daemon a plugin gets (one per plugin)."""
        if plugin not in self._contexts:
            self._contexts[plugin] = PluginContext(self, plugin)
        return self._contexts[plugin]

    def emit(self, event: str, **fields) -> None:
        """Publish ``{event, time, ...}`` on ``<ns>/events``."""
        if self.bus is not None:
            self.bus.publish(self.keys.events(), codec.pack({"event": event, "time": time.time(), **fields}))

    def validate_demo(self, demo) -> None:
        """Checks that need the daemon's robots (joint names of a known robot)."""
        if demo.robot is None:
            return
        if demo.robot not in self.robots.names():
            raise BadRequest(f"robot: unknown robot {demo.robot!r}; known: {self.robots.names()} "
                             "(omit robot for abstract degrees of freedom)")
        if demo.space == "joint":
            self.robots.get(demo.robot).columns(demo.joint_names)

    def gate(self, plan: dict, request: dict):
        """The safety gate's report for a plan (scene + request obstacles); None when there is no robot."""
        robot = request.get("robot") or plan.get("robot")
        if robot is None:
            return None
        self.robots.get(robot).columns(plan["joint_names"], "joint_names")
        return self.check_trajectory(robot, plan["joint_names"], plan["t"], plan["positions"], plan["velocities"],
                                     plan["accelerations"], request.get("obstacles"))

    def static_obstacles(self, robot: str) -> tuple[int, list[dict]]:
        """The scene version and every static obstacle ``robot`` is checked against: the config's and the scene's."""
        version, scene = self.scene.for_robot(robot)
        return version, self.robots.config_obstacles(robot) + scene

    def gate_obstacles(self, robot: str, obstacles=None) -> tuple[int, list]:
        """The scene version and what the gate checks ``robot`` against besides the config's obstacles:
        the current scene and ``obstacles`` (an obstacle given twice counts once; a different one under a
        scene obstacle's name is refused)."""
        version, scene = self.scene.for_robot(robot)
        extra, seen = [], {o.get("name") for o in scene}
        for ob in obstacles or []:
            if isinstance(ob, dict) and ob.get("name") is not None and ob.get("name") in seen:
                if ob in scene or ob in extra:
                    continue            # the same obstacle twice (e.g. the plan's and the request's)
                raise BadRequest(f"obstacles: {ob.get('name')!r} is already the name of a scene obstacle")
            seen.add(ob.get("name") if isinstance(ob, dict) else None)
            extra.append(ob)
        return version, scene + extra

    def check_trajectory(self, robot: str, names, t, X, V=None, A=None, obstacles=None, start_velocity=None,
                         measured_start=None) -> dict:
        """The gate's report against the config's obstacles, the current scene and ``obstacles``;
        it names the scene version and every obstacle used (``measured_start``: :meth:`Gate.check`)."""
        version, used = self.gate_obstacles(robot, obstacles)
        report = self.robots.gate(robot).check(names, t, X, V, A, obstacles=used, start_velocity=start_velocity,
                                               measured_start=measured_start)
        report["scene_version"] = version
        return report

    def _fleet_changed(self, key: str, alive: bool) -> None:
        who = parse_fleet_key(key)
        if who is None or who == (self.cfg.name, self.cfg.namespace):
            return
        self.emit("daemon_joined" if alive else "daemon_left", daemon=who[0], daemon_namespace=who[1])

    def _scene_changed(self, version: int, changed: list[str]) -> None:
        self.emit("scene_changed", version=version, changed=changed)
        self.viz.scene(self.scene.get(), self.robots.names())


def request_handler(name, req_schema, reply_schema, method, with_key: bool, max_size: int, check_replies: bool):
    """A service's door: the request's bytes decoded, validated, answered by ``method`` and packed (the reply
    fields a client asked for only); a message of BIG_PAYLOAD bytes or more freed in pieces at the end
    (codec.release)."""

    arrays = schemas.array_paths(req_schema)

    def handle(payload: bytes, key: str) -> bytes:
        msg = codec.unpack(payload, max_size, arrays=arrays)
        try:
            return answer(msg, key)
        finally:
            if len(payload) >= handoff.BIG_PAYLOAD:     # a smaller one frees in ~2 ms; the walk would cost more
                codec.release(msg)      # its long lists freed in pieces, where nothing else holds them

    def answer(msg: dict, key: str) -> bytes:
        schemas.check(req_schema, msg)
        # every service sends only the reply fields asked for (a constrained client's 4 KB), checked first
        fields = schemas.reply_fields(reply_schema, msg.get("fields"))
        if fields is not None:
            msg = {k: v for k, v in msg.items() if k != "fields"}
        reply = method(msg, key) if with_key else method(msg)
        fit = getattr(method, "fit", None)      # a default reply cut to a budget (describe's 4 KB)
        if fit is not None and fields is None:
            reply = fit(reply, msg)
        out = codec.pack(reply)
        if check_replies:
            problems = schemas.errors(reply_schema, codec.unpack(out, 1 << 40))
            if problems:
                raise Internal(f"reply of {name} does not conform to {reply_schema}: {problems[:3]}")
        if fields is not None:          # a constrained client asked for part of the reply (docs/constrained-clients.md)
            out = codec.pack(schemas.select(reply, fields))
        return out
    return handle
