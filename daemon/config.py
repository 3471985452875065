"""Configuration: a motiond TOML file plus CLI flags (flags win).

    # motiond.toml
    name = "motiond"              # daemon name (liveliness token motiond/alive/<name>)
    namespace = "motiond"         # key-expression prefix
    data_dir = "~/.local/share/motiond"
    mode = "peer"                 # zenoh mode: peer | client | router
    listen = ["tcp/127.0.0.1:7447"]
    connect = []
    zenoh_config = "zenoh.json5"  # optional: a full Zenoh config (routers, TLS, ACL…)
    max_payload = 67108864        # bytes; bigger requests get `too_large`
    workers = 4                   # threads serving requests
    simulate = ["panda"]          # simulated robots to start ("panda:kinematic": the simulator kind)
    margin = 0.01                 # safety gate security margin [m]

    [plans]                       # retention: named (plan {name}) and executed plans are kept for good
    keep = 1000                   # the newest other plans kept
    max_age_days = 7
    named_max = 1000              # named plans kept at most; a plan {name} beyond is refused (too_large)
    named_max_mb = 512            # and their stored size at most

    [execution]                   # see daemon/execution/options.py
    max_state_age = 0.5           # [s] refuse to start on an older joint state
    stale_after = 0.1             # [s] stop the robot when joint states stop coming
    start_tolerance = 0.01        # measured state vs the plan's first point (else approach: true)
    tracking_tolerance = 0.1      # measured vs commanded while executing
    tracking_lag = 0.2            # [s]
    approach_speed = 0.25         # share of the limits for an approach segment

    [limits.viewer]               # a restricted role's fair shares, see daemon/roles.py
    workers = 2                   # its threads for plan, check, retime (default: half of workers)
    long = 5                      # the long slots its ik and recognize hold together (default: half)

    [robots.myarm]                # a URDF robot (see plugins/robots)
    urdf = "/path/to/arm.urdf"

    [[obstacles]]                 # persistent obstacles, in the robot's base frame
    name = "table"
    shape = "box"
    size = [1.0, 1.0, 0.05]
    pose = {position = [0.5, 0, -0.03], orientation = [0, 0, 0, 1]}
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from .errors import ConfigError
from .keys import valid_name, valid_namespace

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
RERUN_MODES = ("save", "serve", "connect", "off")   # [rerun] mode (motiond run --rerun)


def default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "motiond"


@dataclass
class Config:
    name: str = "motiond"
    namespace: str = "motiond"
    data_dir: Path = field(default_factory=default_data_dir)
    mode: str = "peer"
    listen: list[str] | None = None  # None: DEFAULT_ENDPOINT, or what zenoh_config says
    connect: list[str] = field(default_factory=list)
    zenoh_config: Path | None = None
    max_payload: int = 64 * 1024 * 1024
    workers: int = 4
    simulate: list[str] = field(default_factory=list)
    sim_rate: float = 50.0
    robots: dict = field(default_factory=dict)
    obstacles: list = field(default_factory=list)
    rerun: dict = field(default_factory=dict)
    execution: dict = field(default_factory=dict)
    plans: dict = field(default_factory=dict)     # retention: keep (newest unnamed plans), max_age_days
    limits: dict = field(default_factory=dict)    # [limits.<role>]: a restricted role's shares (daemon/roles.py)
    plugins: dict = field(default_factory=dict)   # [plugins.<plugin name>]: each plugin's own table (context.config)
    margin: float = 0.01          # safety gate security margin [m]
    check_replies: bool = False  # validate every reply against schemas/ (tests turn it on)
    json_topics: list = field(default_factory=list)  # topics also published in JSON under <ns>/json/...

    @classmethod
    def load(cls, path: str | os.PathLike | None = None, **overrides) -> "Config":
        data: dict = {}
        base = Path.cwd()
        if path is not None:
            p = Path(path)
            try:
                data = tomllib.loads(p.read_text())
            except FileNotFoundError:
                raise ConfigError(f"config file {p} does not exist") from None
            except tomllib.TOMLDecodeError as e:
                raise ConfigError(f"config file {p}: {e}") from None
            base = p.resolve().parent
        data.update({k: v for k, v in overrides.items() if v is not None})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown config key(s) {unknown}; known: {sorted(known)}")
        cfg = cls(**data)
        cfg.data_dir = (base / Path(os.path.expanduser(str(cfg.data_dir)))).resolve()
        if cfg.zenoh_config is not None:
            cfg.zenoh_config = (base / Path(os.path.expanduser(str(cfg.zenoh_config)))).resolve()
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if not valid_namespace(self.namespace):
            raise ConfigError(f"namespace {self.namespace!r}: use chunks of [A-Za-z0-9_-] separated by '/'")
        if not valid_name(self.name):
            raise ConfigError(f"name {self.name!r}: use letters, digits, '_', '-' or '.'")
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"mode {self.mode!r}: one of peer, client, router")
        for key in ("listen", "connect", "simulate"):
            v = getattr(self, key)
            if v is None:
                continue
            if isinstance(v, str):
                setattr(self, key, [v])
            elif not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise ConfigError(f"{key}: expected a list of strings")
        topics = ("events", "executions", "joint_states")
        if not isinstance(self.json_topics, list) or not all(t in topics for t in self.json_topics):
            raise ConfigError(f"json_topics: expected a list of {list(topics)}, got {self.json_topics!r}")
        if not isinstance(self.max_payload, int) or self.max_payload < 1024:
            raise ConfigError("max_payload: expected an integer number of bytes ≥ 1024")
        if not isinstance(self.workers, int) or not 1 <= self.workers <= 64:
            raise ConfigError("workers: expected an integer in 1..64")
        if not (isinstance(self.margin, (int, float)) and 0 < self.margin <= 0.5):
            raise ConfigError("margin: expected a security margin in metres, 0 < margin ≤ 0.5")
        if not isinstance(self.robots, dict) or not all(isinstance(v, dict) for v in self.robots.values()):
            raise ConfigError("robots: expected tables [robots.<name>] with urdf = ... or preset = ...")
        if not isinstance(self.plugins, dict) or not all(isinstance(v, dict) for v in self.plugins.values()):
            raise ConfigError("plugins: expected tables [plugins.<plugin name>] of that plugin's options")
        rerun_keys = {"mode", "port", "url", "keep", "allow_remote"}
        if not isinstance(self.rerun, dict) or set(self.rerun) - rerun_keys:
            raise ConfigError(f"rerun: expected a table [rerun] of {sorted(rerun_keys)}")
        if self.rerun.get("mode", "save") not in RERUN_MODES:
            raise ConfigError(f"rerun.mode: {self.rerun['mode']!r} is not one of {', '.join(RERUN_MODES)}")
        for key, ok, what in (("keep", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                               "a count of recordings ≥ 1"),
                              ("port", lambda v: isinstance(v, int) and not isinstance(v, bool) and 0 < v < 65536,
                               "a TCP port"),
                              ("url", lambda v: isinstance(v, str), "a rerun URL string"),
                              ("allow_remote", lambda v: isinstance(v, bool), "true or false")):
            if key in self.rerun and not ok(self.rerun[key]):
                raise ConfigError(f"rerun.{key}: expected {what}, got {self.rerun[key]!r}")
        if not isinstance(self.obstacles, list) or not all(isinstance(v, dict) for v in self.obstacles):
            raise ConfigError("obstacles: expected an array of tables [[obstacles]]")
        if not isinstance(self.plans, dict) or set(self.plans) - {"keep", "max_age_days", "named_max", "named_max_mb"} or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in self.plans.values()):
            raise ConfigError("plans: expected {keep = <count>, max_age_days = <days>, named_max = <count>, "
                              "named_max_mb = <MB>} with positive numbers")
        from .roles import check_limits
        try:
            check_limits(self.limits)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        from .execution import execution_options
        try:
            execution_options(self.execution if isinstance(self.execution, dict) else {"?": self.execution})
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if not (isinstance(self.sim_rate, (int, float)) and 1 <= self.sim_rate <= 1000):
            raise ConfigError("sim_rate: expected a rate in Hz between 1 and 1000")

    def zenoh_json(self) -> str:
        """The default Zenoh config as json5 text: loopback, explicit endpoints, no scouting."""
        from .bus import LEASE_MS
        listen = self.listen if self.listen is not None else ([] if self.mode == "client" else [DEFAULT_ENDPOINT])
        return json.dumps({
            "mode": self.mode,
            "listen": {"endpoints": list(listen)},
            "connect": {"endpoints": list(self.connect)},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            # zenoh maps a 16 MiB shared-memory pool per peer that ever sent ≥ 8 KB and keeps it after the peer's
            # session closes (+16 MB RSS per CLI call with a big demo); loopback TCP is fast enough
            "transport": {"shared_memory": {"enabled": False},
                          # zenoh reassembles a message up to this size before motiond sees it: a payload far
                          # beyond max_payload is dropped by the transport instead of filling memory
                          "link": {"rx": {"max_message_size": 2 * self.max_payload + (1 << 20)},
                                   # a daemon killed with -9 leaves the fleet after this lease, not Zenoh's 10 s
                                   "tx": {"lease": LEASE_MS}}},
        })
