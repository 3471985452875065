"""Calls to a daemon: a client session from the common options, errors as one line and an exit code, and
the plain command (one request, its reply printed, written or summarised)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from . import shell
from .files import write_model, write_plan
from .output import EXIT_UNSAFE, decode, first_failure, ident, jsonable


def client(args, namespace: str | None = None):
    from ..client import Client
    endpoint(args.connect, "--connect")
    return Client([args.connect], namespace=namespace or args.namespace, timeout=args.timeout,
                  zenoh_config=getattr(args, "zenoh_config", None))


PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")


def endpoint(value: str, option: str) -> str:
    """A Zenoh endpoint, or one line saying what it should look like (exit 2): ``127.0.0.1:7447`` is
    ``tcp/127.0.0.1:7447``."""
    proto = value.split("/", 1)[0] if "/" in value else ""
    if proto not in PROTOCOLS:
        hint = f"; did you mean tcp/{value}?" if ":" in value and "/" not in value else ""
        raise SystemExit(f"motiond: {option} {value!r} is not a Zenoh endpoint (PROTOCOL/ADDRESS, e.g. "
                         f"tcp/127.0.0.1:7447){hint}")
    return value


def guarded(call):
    """``(call(), 0)``, or a remote error / no daemon as one line on stderr and its exit code (1; 4 for a
    refusal by safety — the gate, the start state —; 3 for no daemon)."""
    from ..client import NoReply, RemoteError
    try:
        return call(), 0
    except RemoteError as e:
        print(f"motiond: {e.code}: {e.message}", file=sys.stderr)
        return None, EXIT_UNSAFE if e.code == "unsafe" else 1
    except NoReply as e:
        print(f"motiond: {e}", file=sys.stderr)
        return None, 3


def cmd_client(args, command) -> int:
    """One request (the command's ``request`` of its arguments), its reply printed (``--json``, ``-q`` or the
    command's summary) and written (``--out``); exit 4 when a check in it failed."""
    out = getattr(args, "out", None)
    formats = (".mpk", ".json") if args.cmd == "models" else (".npz", ".csv", ".json")
    if out and Path(out).suffix.lower() not in formats:
        print(f"motiond: --out {out}: unknown format {Path(out).suffix or '(no suffix)'}; use {', '.join(formats)}",
              file=sys.stderr)
        return 2
    service, request = command.request(args)   # a bad file is reported before anything connects

    def call():
        with client(args) as c:
            return c.call(service, request)
    reply, code = guarded(call)
    if code:
        return code
    shell.remember(args, service, reply)
    if getattr(args, "out", None):
        if service == "models/get":
            write_model(reply, args.out)
        else:
            write_plan(reply["trajectory"] if service == "retime" else reply, args.out)
    if args.json:
        print(json.dumps(jsonable(reply), indent=2))
    elif getattr(args, "quiet", False) and ident(reply) is not None:
        print("\n".join(ident(reply)) if isinstance(ident(reply), list) else ident(reply))
    else:
        print(summarise(command, service, reply))
    check = reply.get("check") if isinstance(reply, dict) else None
    if service == "check":
        check = reply
    if isinstance(check, dict) and not check.get("ok", True):
        print(f"motiond: unsafe: {first_failure(check)}", file=sys.stderr)
        return EXIT_UNSAFE
    return 0


def summarise(command, service: str, reply: dict) -> str:
    """The reply in lines: the command's summary of it, else the id it names, else its JSON."""
    r = decode(reply)
    text = command.summary(service, r) if command.summary is not None else None
    if text is not None:
        return text
    if "id" in r and len(r) == 1:
        return r["id"]
    return json.dumps(jsonable(r), indent=2)
