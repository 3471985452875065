"""Fair shares per role: the services a restricted role (a viewer) may call, and how much of the daemon's
request capacity they may hold together, so that what only an operator may call always finds room.

Zenoh hands a queryable no identity it can trust (a query's ``source_info`` is whatever the sender wrote), so
motiond cannot tell which client sent a request. It can tell which roles could have sent it: a ``plan`` may come
from a viewer, an ``execute`` only from an operator. Each role that may call some services but not all of them
has its own request threads (``workers``) for those services and at most ``long`` of the long pool's slots, and
a service belongs to the narrowest role that may call it. A viewer's plans and checks queue on the viewer's
threads, never ahead of an operator's ``execute`` or ``scene/set``, and ten viewers' ``ik`` and ``recognize``
cannot keep an operator's ``refine`` out.

Where the roles come from, first that applies:

1. the daemon's Zenoh configuration (``zenoh_config``) when it enables ``access_control``: one role per policy,
   with the services its rules allow it to query;
2. else the roles of the allow-list recipe (docs/recipes/acl-allow-list.json5): ``viewer``, with
   :data:`VIEWER_SERVICES`, whether the ACL sits on a router in front of the daemon or nowhere.

``[limits.<role>]`` in the motiond config sets a role's numbers (and its services, for a role of one's own)::

    [limits.viewer]
    workers = 2        # threads for the role's services that are neither light nor long (plan, check)
    long = 5           # long-pool slots (running + queued) its long services (ik, recognize) hold together
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from .errors import StartError

log = logging.getLogger("motiond")

#: the services a viewer may call under the allow-list recipe (its ``read-services`` rule)
VIEWER_SERVICES = frozenset({
    "info", "demos/list", "demos/get", "models/list", "models/get", "recognize", "plan", "check", "retime", "ik",
    "plans/list", "plans/get", "executions/list", "scene/get", "robots/*/describe"})

LIMIT_KEYS = ("services", "workers", "long")


@dataclass(frozen=True)
class Role:
    """A restricted role: its name(s), the services it may call, and its shares."""
    name: str
    services: frozenset[str]
    workers: int
    long: int
    key: str = "viewer"       # the name of its [limits.<key>] table (one of its names)

    def pool_name(self) -> str:
        return "motiond-" + "-".join(self.name.replace(",", " ").split())


def default_workers(workers: int) -> int:
    return max(1, workers // 2)


def default_long(long_slots: int) -> int:
    return max(1, long_slots // 2)


def acl_services(acl: dict, services: list[str], namespace: str) -> dict[str, frozenset[str]]:
    """The services each policy of an enabled access-control section may query: policy id -> service names.

    A service is allowed when one of the policy's ``allow`` rules for ``query`` messages has a key expression
    that intersects its key and no ``deny`` rule of the policy for queries does, or with ``default_permission:
    "allow"`` when no deny rule does."""
    import zenoh
    # per query rule: its permission and its key expressions (parsed once)
    rules = {r.get("id"): (r.get("permission"), [zenoh.KeyExpr(k) for k in r.get("key_exprs") or []])
             for r in acl.get("rules") or [] if isinstance(r, dict) and "query" in (r.get("messages") or [])}
    keys = {name: zenoh.KeyExpr(f"{namespace}/{name}") for name in services}
    default_allow = acl.get("default_permission") == "allow"
    out: dict[str, frozenset[str]] = {}
    for policy in acl.get("policies") or []:
        queries = [rules[r] for r in policy.get("rules") or [] if r in rules]

        def hit(permission, key):
            return any(p == permission and any(k.intersects(key) for k in exprs) for p, exprs in queries)
        out[str(policy.get("id"))] = frozenset(
            name for name, key in keys.items() if not hit("deny", key) and (default_allow or hit("allow", key)))
    return out


def check_limits(limits) -> None:
    """``[limits]``: tables of ``services`` (names), ``workers`` (1..64) and ``long`` (1..1000); raises
    ValueError naming the key."""
    if not isinstance(limits, dict):
        raise ValueError("limits: expected tables [limits.<role>] of services, workers and long")
    for role, table in limits.items():
        if not isinstance(table, dict):
            raise ValueError(f"limits.{role}: expected a table of {', '.join(LIMIT_KEYS)}")
        unknown = sorted(set(table) - set(LIMIT_KEYS))
        if unknown:
            raise ValueError(f"limits.{role}: unknown key(s) {unknown}; known: {list(LIMIT_KEYS)}")
        for key, top in (("workers", 64), ("long", 1000)):
            v = table.get(key, 1)
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= top:
                raise ValueError(f"limits.{role}.{key}: expected an integer in 1..{top}, got {v!r}")
        names = table.get("services", [])
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ValueError(f"limits.{role}.services: expected a list of service names")


def roles(services: list[str], namespace: str, *, acl: dict | None, limits: dict, workers: int,
          long_slots: int) -> list[Role]:
    """The restricted roles, narrowest first: roles that may call exactly the same services are one (named
    together, "bridge, viewer"); a role that may call every service or none is not restricted."""
    everything = frozenset(services)
    if acl and acl.get("enabled"):
        may = acl_services(acl, services, namespace)
    else:
        may = {"viewer": VIEWER_SERVICES & everything}
    for name, table in limits.items():
        if "services" in table:
            unknown = sorted(set(table["services"]) - everything)
            if unknown:
                raise ValueError(f"limits.{name}.services: {unknown} are not services; known: {sorted(everything)}")
            may[name] = frozenset(table["services"])
        elif name not in may:
            raise ValueError(f"limits.{name}: no role of that name (roles: {sorted(may)}); give it services = [...]")
    by_set: dict[frozenset[str], list[str]] = {}
    for name, allowed in may.items():
        if allowed and allowed != everything:
            by_set.setdefault(allowed, []).append(name)
    out = []
    for allowed, names in sorted(by_set.items(), key=lambda kv: (len(kv[0]), sorted(kv[1]))):
        tables = [limits.get(n, {}) for n in sorted(names)]
        w = min((t["workers"] for t in tables if "workers" in t), default=default_workers(workers))
        lg = min((t["long"] for t in tables if "long" in t), default=default_long(long_slots))
        named = sorted(names)
        key = next((n for n in named if n in limits), "viewer" if "viewer" in named else named[0])
        out.append(Role(", ".join(named), allowed, w, lg, key))
    return out


def role_of(service: str, restricted: list[Role]) -> Role | None:
    """The narrowest restricted role that may call ``service`` (None: only unrestricted roles may)."""
    return next((r for r in restricted if service in r.services), None)


def for_daemon(cfg, services: list[str], bus) -> list[Role]:
    """The daemon's restricted roles: from its Zenoh config's access control (``bus.acl``), else the recipe's
    viewer, with ``cfg.limits`` over them; a bad ``[limits]`` table stops the start naming its key."""
    try:
        found = roles(services, cfg.namespace, acl=bus.acl, limits=cfg.limits, workers=cfg.workers,
                      long_slots=bus.long_slots)
    except ValueError as e:
        raise StartError(str(e)) from None
    for r in found:
        log.info("role %s: %d threads and %d long slots for %s", r.name, r.workers, r.long,
                 ", ".join(sorted(r.services)))
    return found
