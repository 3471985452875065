"""A command of the ``motiond`` table: its name, help, arguments and what it does — a plain request to a daemon
(``request`` and ``summary``) or a function of its own (``run``). Every group module lists its commands."""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from typing import Callable

from ..config import DEFAULT_ENDPOINT


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    add: Callable[[argparse.ArgumentParser], None]     # adds the command's own arguments
    request: Callable | None = None    # args -> (service, request): one call, the reply printed (calls.cmd_client)
    summary: Callable | None = None    # (service, reply) -> the reply in lines, or None for the default
    run: Callable | None = None        # args -> exit code, for a command that is more than one call
    client: bool = True                # takes the client options (--connect, --namespace, --timeout, ...)


def no_arguments(p: argparse.ArgumentParser) -> None:
    """A command with only the common options."""


def client_options(c: argparse.ArgumentParser) -> None:
    """The options every command that talks to a daemon takes."""
    c.add_argument("--connect", default=os.environ.get("MOTIOND_CONNECT", DEFAULT_ENDPOINT), metavar="ENDPOINT",
                   help="the daemon's endpoint (default $MOTIOND_CONNECT, else %(default)s)")
    c.add_argument("--namespace", default=os.environ.get("MOTIOND_NAMESPACE", "motiond"),
                   help="the daemon's namespace (default $MOTIOND_NAMESPACE, else motiond)")
    c.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the reply")
    c.add_argument("--json", action="store_true", help="print the reply as JSON")
    c.add_argument("-q", "--quiet", action="store_true",
                   help="print only what the call made or names (an id), for shell scripts: id=$(motiond ... -q)")
    c.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 file: user/password, TLS certificates")


def floats(text: str) -> list[float]:
    """``0.1,0.2,-0.3`` → [0.1, 0.2, -0.3] (an argument type)."""
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def param(text: str):
    """``NAME=VALUE`` → (NAME, VALUE as JSON, or the text when it is not JSON) (an argument type)."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        return k, json.loads(v)
    except json.JSONDecodeError:
        return k, v


def read_json(path: str):
    """A JSON file's contents; a missing or broken file is one line naming it."""
    from pathlib import Path
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SystemExit(f"motiond: {path}: no such file") from None
    except json.JSONDecodeError as e:
        raise SystemExit(f"motiond: {path}: not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
