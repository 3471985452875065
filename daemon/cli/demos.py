"""Demonstrations: add (from a file), list, get and delete them; record one from a robot."""

from __future__ import annotations

import json

from .command import Command
from .files import read_demo_file


def demos_arguments(p) -> None:
    p.add_argument("action", choices=["add", "list", "get", "delete"], help="what to do with demos")
    p.add_argument("target", nargs="?", help="FILE (add: .csv with a time column, or .npz) or demo id")
    p.add_argument("--robot", help="add: the robot the demo was recorded on; list: only this robot's")
    p.add_argument("--label", help="add: the demo's label (a motion library's class); list: only this label's")
    p.add_argument("--time-column", default=None, help="CSV column holding time (default: t or time)")
    p.add_argument("--dt", type=float, default=None, help="CSV without a time column: the sample period [s]")


def demos_request(args) -> tuple[str, dict]:
    if args.action == "add":
        if not args.target:
            raise SystemExit("motiond demos add FILE")
        req = read_demo_file(args.target, args.time_column, args.dt)
        for k in ("robot", "label"):
            if getattr(args, k):
                req[k] = getattr(args, k)
        return "demos/add", req
    if args.action == "list":
        return "demos/list", {k: getattr(args, k) for k in ("robot", "label") if getattr(args, k)}
    if not args.target:
        raise SystemExit(f"motiond demos {args.action} ID")
    return f"demos/{args.action}", {"id": args.target}


def demos_summary(service: str, r: dict) -> str | None:
    if service == 'demos/list':
        lines = [f"{d['id']}  {d.get('label') or '-':<12} {d.get('robot') or '-':<8} {d['space']:<5} "
                 f"{d['samples']:>6} samples {d['duration']:.2f} s" for d in r["demos"]]
        return "\n".join(lines) or "(no demos)"
    return None


def record_arguments(p) -> None:
    p.add_argument("action", choices=["start", "stop", "cancel"], help="start a session, stop (keep) or cancel it")
    p.add_argument("session", nargs="?", help="stop/cancel: the session record start printed")
    p.add_argument("--robot", help="start: the robot whose joint states (or frame) are recorded")
    p.add_argument("--input", default="joint", help="joint (default) | pose | a plugin's")
    p.add_argument("--label", help="start: the label of the demo it makes")
    p.add_argument("--source", help="pose: the device (default teleop)")
    p.add_argument("--frame", help="pose: the robot frame the device drives")
    p.add_argument("--joints", help="joint: a group of the robot (robots describe lists them) or J1,J2,...")
    p.add_argument("--smoothing", help="stop: a JSON smoothing spec, e.g. '{\"method\": \"savgol\"}'")


def record_request(args) -> tuple[str, dict]:
    if args.action == "start":
        req = {k: v for k, v in (("robot", args.robot), ("input", args.input), ("label", args.label),
                                 ("source", args.source), ("frame", args.frame)) if v is not None}
        if args.joints:
            req["joints"] = args.joints.split(",") if "," in args.joints else args.joints
        return "record/start", req
    if not args.session:
        raise SystemExit(f"motiond record {args.action} SESSION (the id record start printed)")
    req = {"session": args.session}
    if args.action == "stop" and args.smoothing:
        try:
            req["smoothing"] = json.loads(args.smoothing)
        except json.JSONDecodeError as e:
            raise SystemExit(f"motiond: --smoothing: not JSON ({e.msg})") from None
    return f"record/{args.action}", req


def record_summary(service: str, r: dict) -> str | None:
    if service == 'record/start':
        return f"recording {r['session']} (record stop {r['session']} to keep it, record cancel to drop it)"
    if service == 'record/stop':
        d = r["demo"]
        return (f"demo {d['id']}: {d.get('samples')} samples over {float(d.get('duration', 0)):.2f} s of "
                f"{len(d.get('joint_names') or [])} joints" if isinstance(d, dict) else f"demo {d}")
    return None


COMMANDS = [
    Command("demos", "add, list, get or delete demos", demos_arguments, demos_request, demos_summary),
    Command("record", "record a demonstration: start (prints the session), stop SESSION, cancel SESSION",
            record_arguments, record_request, record_summary),
]
