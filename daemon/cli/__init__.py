"""``motiond``: run the daemon, list plugins, and thin client commands over Zenoh.

    motiond run [--listen tcp/127.0.0.1:7447] [--data-dir DIR] [--config motiond.toml]
    motiond plugins
    motiond info
    motiond demos add wave.csv --label wave
    motiond learn d-xxxxxxxx
    motiond plan --goal 0.1,0.2

The commands are a table (:data:`COMMANDS`), one module per group: :mod:`.serve` (run, router, plugins, demo,
view), :mod:`.info` (info, robots), :mod:`.fleet`, :mod:`.demos` (demos, record), :mod:`.models` (learn, models,
recognize, refine), :mod:`.plans` (plan, plans, check, retime), :mod:`.timing` (timing), :mod:`.motion` (execute),
:mod:`.executions` (executions, events, joint-states), :mod:`.scene`. Each command
is a :class:`.command.Command`; :mod:`.calls`, :mod:`.files` and :mod:`.output` are what they share.
"""

from __future__ import annotations

import argparse
import sys

from .. import __version__
from ..errors import ConfigError, PluginError, StartError
from . import demos, executions, fleet as fleet_commands, info, models, motion, plans, scene, serve, timing
from .calls import cmd_client
from .command import client_options
from .files import read_demo_file, read_plan_file
from .fleet import fleet

#: every command, in the order ``motiond --help`` lists them
GROUPS = (serve, info, fleet_commands, demos, models, plans, timing, motion, executions, scene)
COMMANDS = {c.name: c for group in GROUPS for c in group.COMMANDS}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="motiond", description="Demonstrations in, safe robot motion out, over Zenoh.")
    p.add_argument("--version", action="version", version=f"motiond {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)
    for command in COMMANDS.values():
        c = sub.add_parser(command.name, help=command.help)
        if command.client:
            client_options(c)
        command.add(c)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    command = COMMANDS[args.cmd]
    try:
        return command.run(args) if command.run is not None else cmd_client(args, command)
    except (ConfigError, PluginError, StartError) as e:
        print(f"motiond: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:         # bad input here (a file, a flag): one line, exit 2 as the README says
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
            return 2
        raise


__all__ = ["COMMANDS", "build_parser", "fleet", "main", "read_demo_file", "read_plan_file"]
