"""Motion: execute a plan on a robot and follow its progress (Ctrl-C cancels it)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .calls import client, guarded
from .command import Command
from .files import read_plan_file
from .output import EXIT_ABORTED, jsonable


def cmd_execute(args) -> int:
    """Execute a plan and follow its progress on <ns>/executions/<id> until it ends; Ctrl-C cancels it."""
    import threading
    from ..codec import unpack
    # a file (read here; a missing one is one line) or a stored plan's id
    plan = read_plan_file(args.plan) if Path(args.plan).suffix.lower() in (".json", ".npz", ".csv") else args.plan
    states, ended = [], threading.Event()

    def on_progress(payload, key):
        try:
            m = unpack(payload, 1 << 20)
        except Exception:  # noqa: BLE001 - not ours
            return
        states.append(m)
        if m.get("state") in ("done", "aborted"):
            ended.set()

    def run(c):
        target = args.target
        if target is None and isinstance(plan, str):
            target = c.call("plans/get", {"id": plan}).get("robot")
        if target is None:
            raise SystemExit("motiond: execute: give --target ROBOT (the plan names no robot)")
        c.bus.subscribe(f"{args.namespace}/executions/*", on_progress)
        req = {"plan": plan, "target": target, **({"approach": True} if args.approach else {}),
               **({"retime": True} if args.retime else {})}
        return c.call("execute", req)
    from ..client import NoReply, RemoteError
    try:
        c = client(args)
    except Exception as e:  # noqa: BLE001 - no router / daemon reachable
        print(f"motiond: {e}", file=sys.stderr)
        return 3
    with c:
        reply, code = guarded(lambda: run(c))
        if code:
            return code
        eid = reply["execution"]
        if args.json and args.no_wait:
            print(json.dumps(jsonable(reply), indent=2))
            return 0
        if not args.json:
            print(eid if args.quiet else f"executing {eid} on {args.target or 'the plan robot'}: {reply.get('points')} "
                                         f"points over {float(reply.get('duration', 0.0)):.2f} s", flush=True)
        if args.no_wait:
            return 0
        try:
            while not ended.wait(0.2):
                if any(m.get("execution") == eid and m.get("state") in ("done", "aborted") for m in states):
                    break
        except KeyboardInterrupt:
            try:
                c.call(f"executions/{eid}/cancel", {})
            except (RemoteError, NoReply) as e:
                print(f"motiond: cancel: {e}", file=sys.stderr)
            ended.wait(5.0)
            print(f"motiond: cancelled {eid}", file=sys.stderr)
            return EXIT_ABORTED
        final = [m for m in states if m.get("execution") == eid][-1]
        if args.json:
            print(json.dumps(jsonable(final), indent=2))
        elif not args.quiet:
            print(f"{eid}: {final['state']}" + (f" ({final['reason']})" if final.get("reason") else ""))
        return 0 if final["state"] == "done" else EXIT_ABORTED


def execute_arguments(p) -> None:
    p.add_argument("plan", help="a plan id, or FILE (.npz/.csv: t and one column per joint; .json: a plan)")
    p.add_argument("--target", help="the robot (default: the plan's robot)")
    p.add_argument("--approach", action="store_true",
                   help="start with a checked approach from where the robot is, if it is not at the start")
    p.add_argument("--no-wait", action="store_true", help="return once it starts (print its id)")
    p.add_argument("--retime", action="store_true",
                   help="a trajectory FILE timed to the robot's limits along its path first (TOPP-RA)")


COMMANDS = [
    Command("execute", "execute a plan (an id, or a .npz/.csv/.json file) on a robot and follow it; Ctrl-C cancels it",
            execute_arguments, run=cmd_execute),
]
