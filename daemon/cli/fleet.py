"""The fleet: every daemon reachable from here, and a model copied between namespaces."""

from __future__ import annotations

import json
import sys

from .calls import client, guarded
from .command import Command, no_arguments
from .output import jsonable


def fleet(c, timeout: float = 3.0) -> list[dict]:
    """The live daemons reachable from client ``c``: {name, namespace, robots, learners, simulators} each."""
    from ..keys import FLEET, Keys, parse_fleet_key
    from ..codec import unpack
    out = []
    for key in sorted(set(c.bus.alive(f"{FLEET}/**", timeout=timeout))):
        who = parse_fleet_key(key)
        if who is None:
            continue
        entry = {"name": who[0], "namespace": who[1]}
        replies = c.bus.get(Keys(who[1]).service("info"), b"", timeout=timeout)
        if replies and replies[0][0]:
            info = unpack(replies[0][1], 1 << 24)
            entry.update({k: info.get(k) for k in ("version", "robots", "learners", "simulators")})
        else:
            entry["error"] = "no info reply"
        out.append(entry)
    return out


def cmd_fleet(args) -> int:
    def listing():
        with client(args) as c:
            return fleet(c, timeout=min(args.timeout, 5.0))
    daemons, code = guarded(listing)
    if code:
        return code
    if args.json:
        print(json.dumps(daemons, indent=2))
    elif not daemons:
        print(f"no daemon is reachable from {args.connect}")
    else:
        for d in daemons:
            print(f"{d['name']:<16} {d['namespace']:<28} robots {', '.join(d.get('robots') or []) or '-'}; "
                  f"learners {', '.join(d.get('learners') or []) or '-'}" + (f"  ({d['error']})" if "error" in d else ""))
    return 0


def cmd_models_copy(args) -> int:
    """Export a model from one namespace and import it into another (lineage kept)."""
    if not (args.id and args.from_ns and args.to_ns):
        print("motiond: motiond models copy ID --from NAMESPACE --to NAMESPACE", file=sys.stderr)
        return 2

    def copy():
        with client(args, args.from_ns) as src:
            exported = src.call("models/get", {"id": args.id})
            return src.call("models/put", {"model": exported["model"], "data": exported["data"],
                                           "source": {"namespace": args.from_ns}}, namespace=args.to_ns)
    reply, code = guarded(copy)
    if code:
        return code
    m = reply["model"]
    print(json.dumps(jsonable(reply), indent=2) if args.json else
          f"copied {args.id} from {args.from_ns} to {args.to_ns} as {m['id']} ({m['learner']})")
    return 0


COMMANDS = [
    Command("fleet", "the daemons reachable from here, in every namespace, and what each offers", no_arguments,
            run=cmd_fleet),
]
