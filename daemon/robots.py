"""Robots the daemon knows: built lazily from the registry and config, with their safety gates."""

from __future__ import annotations

import logging
import threading

from .errors import BadRequest, ConfigError
from .safety import Gate, disable_pairs, enable_pairs, self_collision_matrix, verify_disabled_pairs

log = logging.getLogger("motiond.robots")
_VERIFIED: dict = {}          # fingerprint -> verified pairs, for daemons in one process (tests, the demo)


class RobotManager:
    def __init__(self, host, cfg, store, shipped: bool = True):
        self.host, self.cfg, self.store = host, cfg, store
        self.shipped = shipped        # take verdicts shipped or known in this process (False: compute, to ship them)
        self._robots: dict = {}
        self._gates: dict = {}
        self._ik: dict = {}
        self._lock = threading.Lock()

    def names(self) -> list[str]:
        presets = [n for n in self.host.names("robots") if n != "urdf"]
        return sorted(set(presets) | set(self.cfg.robots))

    def _factory(self, name: str):
        """(kind, the table the factory takes, the factory or None) of robot ``name``."""
        entry = dict(self.cfg.robots.get(name, {}))
        driver = entry.pop("driver", None)        # the robot's driver and its table: the server's (drivers)
        if isinstance(driver, str):
            entry.pop(driver, None)
        kind = entry.pop("preset", None) or ("urdf" if "urdf" in entry else name)
        return kind, entry, self.host.get("robots", kind)

    def validate_config(self) -> None:
        """Every ``[robots.*]`` table checked at start, before anything is built (a misspelled key, a URDF that
        is not one, an unknown preset): ConfigError naming the table and the key, never ``internal`` at first use."""
        for name in self.cfg.robots:
            kind, entry, factory = self._factory(name)
            presets = [n for n in self.host.names("robots") if n != "urdf"]
            if factory is None and "preset" not in self.cfg.robots[name]:
                urdf = self.host.get("robots", "urdf")         # neither urdf nor preset: a misspelling of one?
                check = getattr(urdf, "validate", None)
                try:
                    if check is not None:
                        check(name, {"urdf": "", **entry})
                except BadRequest as e:
                    if "unknown key" in e.message:
                        raise ConfigError(e.message) from None
                raise ConfigError(f"robots.{name}: needs urdf = \"FILE\" or preset = one of {presets}")
            if factory is None:
                raise ConfigError(f"robots.{name}: unknown preset {kind!r}; presets: {presets}")
            check = getattr(factory, "validate", None)
            if check is not None:
                try:
                    check(name, entry)
                except BadRequest as e:
                    raise ConfigError(e.message) from None

    def get(self, name: str, field: str = "robot"):
        if not isinstance(name, str):
            raise BadRequest(f"{field}: expected a robot name")
        with self._lock:
            if name in self._robots:
                return self._robots[name]
            kind, entry, factory = self._factory(name)
            if factory is None or (kind == "urdf" and name not in self.cfg.robots):
                raise BadRequest(f"{field}: unknown robot {name!r}; known: {self.names()}")
            robot = factory(name, entry)
            if self.store is not None:                          # store None: the viewer process, FK only
                if not robot.has_srdf:
                    self._self_collision(robot)
                self._verify_pairs(robot)
            self._robots[name] = robot
            return robot

    def _self_collision(self, robot) -> None:
        """A robot without an SRDF: compute its self-collision matrix once, cache it in the store."""
        key = f"selfcollision:{robot.fingerprint()}:{self.cfg.margin}"
        disabled = self.store.cache_get(key) or self._shipped(robot, key)
        if disabled is None:
            log.info("computing the self-collision matrix of %s (no SRDF; cached afterwards)", robot.name)
            disabled = self_collision_matrix(robot, margin=self.cfg.margin)
            self.store.cache_put(key, disabled)
        disable_pairs(robot, disabled)

    def _shipped(self, robot, key: str):
        """What the robot's plugin ships under cache ``key`` (``shipped_verdict``: the presets' verified pair
        matrices, plugins/robots/pair_verdicts.py), or None: a first call then costs no sampling."""
        look = getattr(robot, "shipped_verdict", None) if self.shipped else None
        return look(key) if look is not None else None

    def _verify_pairs(self, robot) -> None:
        """The disabled self-collision pairs checked by sampling (``safety.verify_disabled_pairs``): the ones
        that really collide are turned back on. Computed once per robot model and kept in the store (and in
        this process); the verdict per pair is ``robot.self_collision`` (``robots/<r>/describe``)."""
        key = f"verifiedpairs:v2:{robot.fingerprint()}:{self.cfg.margin}"
        verified = (_VERIFIED.get(key) if self.shipped else None) or self.store.cache_get(key) or self._shipped(robot, key)
        if verified is None:
            log.info("checking the disabled self-collision pairs of %s by sampling (cached afterwards)", robot.name)
            reasons = robot.srdf_reasons() if hasattr(robot, "srdf_reasons") else None
            verified = verify_disabled_pairs(robot, srdf_reasons=reasons, margin=self.cfg.margin)
            self.store.cache_put(key, verified)
        _VERIFIED[key] = verified
        enable_pairs(robot, verified)
        robot.self_collision = verified
        turned_on = [f"{a}–{b}" for a, b, why, _ in verified if why.startswith("enabled")]
        if turned_on:
            log.info("%s: self-collision pairs disabled by its SRDF but colliding in sampled configurations are "
                     "checked: %s", robot.name, ", ".join(turned_on))

    def config_obstacles(self, name: str) -> list[dict]:
        """The config's ``[[obstacles]]`` that apply to robot ``name``, in wire form (without ``robot``)."""
        return [{k: v for k, v in o.items() if k != "robot"} for o in self.cfg.obstacles
                if o.get("robot") in (None, name)]

    def gate(self, name: str) -> Gate:
        robot = self.get(name)
        with self._lock:
            if name not in self._gates:
                self._gates[name] = Gate(robot, obstacles=self.config_obstacles(name), margin=self.cfg.margin)
            return self._gates[name]

    def ik(self, name: str, frame: str | None):
        robot = self.get(name)
        key = (name, frame or robot.end_effector)
        with self._lock:
            if key not in self._ik:
                if not hasattr(robot, "ik_solver"):
                    raise BadRequest(f"robot {name!r} ({type(robot).__name__}) offers no IK (no ik_solver method)")
                self._ik[key] = robot.ik_solver(frame)
            return self._ik[key]
