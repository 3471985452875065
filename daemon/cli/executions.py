"""Executions and what the daemon says: list, watch, cancel or retarget executions; tail the events and a robot's
joint states."""

from __future__ import annotations

import json
import sys
import time

from .command import Command, floats


def executions_arguments(p) -> None:
    p.add_argument("action", choices=["list", "watch", "cancel", "retarget"],
                   help="list the running and recent executions, watch one until it ends, cancel or retarget it")
    p.add_argument("id", nargs="?", help="watch/cancel/retarget: the execution id (e-...)")
    p.add_argument("--goal", type=floats, help="retarget: the new goal, one value per joint of the plan")


def executions_run(args) -> int:
    from .calls import cmd_client
    if args.action == "watch":
        return watch(args)
    return cmd_client(args, EXECUTIONS)


def executions_request(args) -> tuple[str, dict]:
    if args.action == "list":
        return "executions/list", {}
    if not args.id:
        raise SystemExit(f"motiond executions {args.action} ID (motiond executions list shows them)")
    if args.action == "cancel":
        return f"executions/{args.id}/cancel", {}
    if args.goal is None:
        raise SystemExit("motiond executions retarget ID --goal 0.1,0.2,...")
    return f"executions/{args.id}/retarget", {"goal": args.goal}


def executions_summary(service: str, r: dict) -> str | None:
    if service == "executions/list":
        lines = [f"{e['execution']}  {e['robot']:<10} {e['state']:<8} {e['index']:>6}/{e['points']:<6} "
                 f"{e['duration']:.2f} s" + (f"  ({e['reason']})" if e.get("reason") else "")
                 for e in r["executions"]]
        return "\n".join(lines) or "(no executions)"
    if service.endswith("/cancel"):
        return f"{r['execution']}: {r['state']} at point {r['index']}"
    if service.endswith("/retarget"):
        if r.get("switched"):
            return f"{r['execution']}: switched at point {r['index']} (t = {r['t']:.3f} s), {r['points']} points"
        return f"{r['execution']}: not switched ({r.get('why')}); {r.get('state')}"
    return None


def watch(args) -> int:
    """Follow one execution's progress until it ends: a line per message (JSON with --json); exit 0 when done,
    5 when aborted."""
    from ..codec import unpack
    from .calls import client, guarded
    from .output import EXIT_ABORTED
    if not args.id:
        raise SystemExit("motiond executions watch ID")
    got: list = []

    def follow():
        with client(args) as c:
            c.bus.subscribe(f"{args.namespace}/executions/{args.id}", lambda p, k: got.append(unpack(p, 1 << 20)))
            known = [e for e in c.call("executions/list", {})["executions"] if e["execution"] == args.id]
            if not known:
                raise SystemExit(f"motiond: execution {args.id!r} is not running and not among the recent ones")
            if known[0]["state"] != "running":        # it had ended: say how
                e = known[0]
                print(json.dumps(e) if args.json else f"{e['state']} {e['index']}/{e['points']}"
                      + (f" ({e['reason']})" if e.get("reason") else ""), flush=True)
                return e
            deadline = time.monotonic() + args.timeout + known[0]["duration"]
            shown = 0
            while time.monotonic() < deadline:
                while shown < len(got):
                    m = got[shown]
                    shown += 1
                    print(json.dumps(m) if args.json else f"{m.get('state')} {m.get('index')}/{m.get('points')}"
                          + (f" ({m['reason']})" if m.get("reason") else ""), flush=True)
                    if m.get("state") in ("done", "aborted"):
                        return m
                time.sleep(0.05)
            raise SystemExit(f"motiond: {args.id} did not end within --timeout {args.timeout:g} s of its duration")
    final, code = guarded(follow)
    if code:
        return code
    return 0 if final.get("state") == "done" else EXIT_ABORTED


def tail_arguments(p) -> None:
    p.add_argument("--count", type=int, default=0, help="stop after this many messages (default: until Ctrl-C)")


def joint_states_arguments(p) -> None:
    p.add_argument("robot", help="the robot whose <ns>/robots/<robot>/joint_states to print")
    tail_arguments(p)


def tail(args, key: str) -> int:
    """Print the messages on ``key`` as JSON lines (``--count`` of them, or until Ctrl-C)."""
    from ..codec import decode_arrays, unpack
    from .calls import client
    from .output import jsonable
    got: list = []
    with client(args) as c:
        c.bus.subscribe(key, lambda p, k: got.append(p))
        shown = 0
        try:
            while not args.count or shown < args.count:
                while shown < len(got) and (not args.count or shown < args.count):
                    try:
                        m = decode_arrays(unpack(got[shown], 1 << 24))
                    except Exception:  # noqa: BLE001 - not a motiond message
                        m = {"undecodable": len(got[shown])}
                    shown += 1
                    print(json.dumps(jsonable(m)), flush=True)
                time.sleep(0.02)
        except KeyboardInterrupt:
            pass
    sys.stdout.flush()
    return 0


def events_run(args) -> int:
    return tail(args, f"{args.namespace}/events")


def joint_states_run(args) -> int:
    return tail(args, f"{args.namespace}/robots/{args.robot}/joint_states")


EXECUTIONS = Command("executions", "list, watch, cancel or retarget executions", executions_arguments,
                     executions_request, executions_summary, run=executions_run)

COMMANDS = [
    EXECUTIONS,
    Command("events", "print the daemon's events as JSON lines (--count N, or until Ctrl-C)", tail_arguments,
            run=events_run),
    Command("joint-states", "print a robot's joint states as JSON lines (--count N, or until Ctrl-C)",
            joint_states_arguments, run=joint_states_run),
]
