"""What the commands print: replies as JSON, the id a reply names (``-q``), the gate's first failure in one
line, and the exit codes."""

from __future__ import annotations

import numpy as np



EXIT_UNSAFE = 4      # exit codes: 0 ok, 1 the daemon refused the request, 2 bad input here, 3 no daemon, 4 unsafe,
EXIT_ABORTED = 5     # 5 an execution ended aborted (or was cancelled by Ctrl-C)


def decode(v):
    from ..codec import decode_arrays
    return decode_arrays(v)


def jsonable(v):
    v = decode(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, list):
        return [jsonable(x) for x in v]
    if isinstance(v, bytes):
        return v.hex()
    return v


def ident(reply):
    """What a reply made or names, for ``-q``: a recording session, a demo, a model, a plan, an execution; a
    list's ids (one a line); the daemon's name for ``info``."""
    if not isinstance(reply, dict):
        return None
    for key in ("demos", "models", "plans", "executions"):
        if isinstance(reply.get(key), list):
            return [str(x.get("id", x.get("execution"))) for x in reply[key] if isinstance(x, dict)]
    if "protocol" in reply and isinstance(reply.get("name"), str):
        return reply["name"]
    for key in ("session", "demo", "execution"):
        if isinstance(reply.get(key), str):
            return reply[key]
    for key in ("model", "demo"):
        if isinstance(reply.get(key), dict) and "id" in reply[key]:
            return reply[key]["id"]
    return reply.get("id") if isinstance(reply.get("id"), str) else None


def first_failure(check: dict) -> str:
    """The gate's first failure in one line: ``panda_hand_0 hits box1 at t = 0.950 s`` or a joint's limit."""
    ff = check.get("first_failure") or {}
    for c in check.get("collisions") or []:
        if c.get("index") == ff.get("index") or ff.get("kind") == "collision":
            where = " (between points)" if c.get("between") else ""
            return f"{c['a']} hits {c['b']} at t = {float(c['time']):.3f} s{where}"
    for v in check.get("limit_violations") or []:
        if v.get("kind") == ff.get("kind") and v.get("index") == ff.get("index"):
            where = " between points" if v.get("between") else ""
            return (f"{v['joint']} {v['kind']} {float(v['value']):.4g} beyond its limit {float(v['limit']):.4g} "
                    f"at t = {float(v.get('time', 0.0)):.3f} s{where}")
    return f"{ff.get('kind', 'failure')} at index {ff.get('index')}"
