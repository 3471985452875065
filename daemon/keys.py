"""Every Zenoh key expression motiond uses, built in one place (no leading slash).

The namespace (default ``motiond``) is a prefix from config, e.g. ``lab/cell1/motiond``.
"""

from __future__ import annotations

import re

_NS = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")
_NAME = re.compile(r"^[A-Za-z0-9_\-.]+$")

#: every daemon's fleet token is FLEET/<name>/<namespace>: one liveliness query lists them all, in any namespace
FLEET = "motiond-fleet"


def fleet_key(name: str, namespace: str) -> str:
    return f"{FLEET}/{name}/{namespace}"


def parse_fleet_key(key: str) -> tuple[str, str] | None:
    """(name, namespace) of a fleet token key, or None."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != FLEET:
        return None
    return parts[1], "/".join(parts[2:])


def valid_namespace(ns: str) -> bool:
    return bool(_NS.match(ns))


def valid_name(name: str) -> bool:
    """A robot, input or daemon name usable as one key-expression chunk."""
    return bool(_NAME.match(name))


class Keys:
    def __init__(self, namespace: str = "motiond"):
        if not valid_namespace(namespace):
            raise ValueError(f"namespace {namespace!r}: use chunks of letters, digits, '_' or '-' separated by '/'")
        self.ns = namespace

    def service(self, name: str) -> str:
        return f"{self.ns}/{name}"

    def joint_states(self, robot: str) -> str:
        return f"{self.ns}/robots/{robot}/joint_states"

    def command(self, robot: str) -> str:
        return f"{self.ns}/robots/{robot}/command"

    def pose(self, source: str) -> str:
        return f"{self.ns}/inputs/{source}/pose"

    def events(self) -> str:
        return f"{self.ns}/events"

    def alive(self, name: str = "*") -> str:
        return f"{self.ns}/alive/{name}"

    def json_mirror(self, topics):
        """``key -> <ns>/json/<rest of key>`` for the daemon's topics named in ``topics`` (events, executions,
        joint_states), else None: where the JSON copy of a msgpack topic goes."""
        ns = self.ns + "/"
        events, executions = "events" in topics, "executions" in topics
        states = "joint_states" in topics

        def mirror(key: str):
            if not key.startswith(ns):
                return None
            rest = key[len(ns):]
            if (events and rest == "events") or (executions and rest.startswith("executions/")) or \
                    (states and rest.startswith("robots/") and rest.endswith("/joint_states")):
                return ns + "json/" + rest
            return None
        return mirror

    def execution(self, eid: str) -> str:
        return f"{self.ns}/executions/{eid}"

    def chunk(self, key: str, index: int) -> str:
        """The ``index``-th chunk after the namespace of a concrete key."""
        rest = key[len(self.ns) + 1:] if key.startswith(self.ns + "/") else key
        return rest.split("/")[index]
