"""Demonstrations: add (from a file), list, get and delete them; record one from a robot."""

from __future__ import annotations

import json

from .command import Command
from .files import read_demo_file


def demos_arguments(p) -> None:
    p.add_argument("action", choices=["add", "list", "get", "delete"], help="what to do with demos")
    p.add_argument("target", nargs="?", help="FILE (add: .csv with a time column, .npz, or a ROS bag: a rosbag2 "
                                             "folder, .mcap, .db3 or ROS 1 .bag) or demo id")
    p.add_argument("--robot", help="add: the robot the demo was recorded on; list: only this robot's")
    p.add_argument("--label", help="add: the demo's label (a motion library's class); list: only this label's")
    p.add_argument("--time-column", default=None, help="CSV column holding time (default: t or time)")
    p.add_argument("--dt", type=float, default=None, help="CSV without a time column: the sample period [s]")
    p.add_argument("--topic", default="/joint_states",
                   help="bag: the sensor_msgs/JointState topic (default %(default)s)")
    p.add_argument("--split", action="store_true", help="bag: one demo per movement, cut at the arm's rests")
    p.add_argument("--start", type=float, help="bag: from this many seconds after its first joint state")
    p.add_argument("--end", type=float, help="bag: up to this many seconds after its first joint state")


def demos_run(args) -> int:
    """``demos add BAG`` makes one demo per movement (or one), the rest is one call."""
    from ..bags import is_bag
    from .calls import cmd_client
    if args.action == "add" and args.target and is_bag(args.target):
        return add_from_bag(args)
    if args.action == "add" and args.target and args.robot and not args.quiet:
        missing_joints(args)
    return cmd_client(args, DEMOS)


def missing_joints(args) -> None:
    """A file of a robot's demo that lacks some of its joints is said on stderr (a panda CSV without
    panda_joint7 was stored as a 6-joint demo with no word); the demo is added as it is."""
    import sys

    from .calls import client, guarded
    names = read_demo_file(args.target, args.time_column, args.dt)["joint_names"]

    def describe():
        with client(args) as c:
            return c.call(f"robots/{args.robot}/describe", {})["joint_names"]
    joints, code = guarded(describe)
    if code:
        return                             # the add says what is wrong
    missing = [n for n in joints if n not in names]
    if missing:
        print(f"motiond: {args.target} has no column for {', '.join(missing)}: the demo holds "
              f"{len([n for n in names if n in joints])} of {args.robot!r}'s {len(joints)} joints", file=sys.stderr)


def add_from_bag(args) -> int:
    """The joint states of a bag as demos (``--robot``: its joints only, by name); prints each demo, or with
    ``-q`` only the ids, one a line."""
    import sys

    from ..bags import BagError, read_joint_states, split_at_rests
    from .calls import client, guarded
    from .output import jsonable
    try:
        rec = read_joint_states(args.target, args.topic, args.start, args.end)
    except BagError as e:
        raise SystemExit(f"motiond: {e}") from None
    names, X = rec.names, rec.positions

    def add_all():
        out = []
        with client(args) as c:
            cols = list(range(len(names)))
            if args.robot:
                robot_joints = c.call(f"robots/{args.robot}/describe", {})["joint_names"]
                cols = [i for i, n in enumerate(names) if n in robot_joints]
                extra = [n for n in names if n not in robot_joints]
                missing = [n for n in robot_joints if n not in names]
                if not cols:
                    raise SystemExit(f"motiond: {args.target}: none of its joints {names[:8]} is a joint of "
                                     f"{args.robot!r} ({robot_joints[:8]})")
                if extra and not args.quiet:
                    print(f"motiond: {args.topic}: joints not of {args.robot!r} dropped: {', '.join(extra)}",
                          file=sys.stderr)
                if missing and not args.quiet:
                    print(f"motiond: {args.topic}: the bag has no {', '.join(missing)}: the demos hold "
                          f"{len(cols)} of {args.robot!r}'s {len(robot_joints)} joints", file=sys.stderr)
            parts = split_at_rests(rec.t, X[:, cols]) if args.split else [slice(0, len(rec.t))]
            if not parts:
                raise SystemExit(f"motiond: {args.target}: no movement in {args.topic} (every joint slower "
                                 "than 0.02 rad/s throughout); add it without --split to keep it whole")
            for sl in parts:
                req = {"t": rec.t[sl] - rec.t[sl][0], "positions": X[sl][:, cols],
                       "joint_names": [names[i] for i in cols],
                       "meta": {"source": {"bag": str(args.target), "topic": args.topic,
                                           "from": float(rec.t[sl][0]), "to": float(rec.t[sl][-1])}}}
                for k in ("robot", "label"):
                    if getattr(args, k):
                        req[k] = getattr(args, k)
                out.append((c.call("demos/add", req), req))
        return out
    added, code = guarded(add_all)
    if code:
        return code
    for reply, req in added:
        if args.json:
            print(json.dumps(jsonable(reply)))
        elif args.quiet:
            print(reply["id"])
        else:
            src = req["meta"]["source"]
            print(f"demo {reply['id']}: {len(req['t'])} samples over {req['t'][-1]:.2f} s of "
                  f"{len(req['joint_names'])} joints ({args.topic} {src['from']:.2f}–{src['to']:.2f} s)")
    return 0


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
    if service == "demos/get":          # a summary: the numbers with --json
        t, names = r.get("t"), r.get("joint_names") or []
        n = len(t) if t is not None else 0
        span = f" over {float(t[-1] - t[0]):.2f} s" if n else ""
        return (f"demo {r.get('id', '')}: {n} samples{span} of {len(names)} joints ({', '.join(names[:8])}"
                f"{', …' if len(names) > 8 else ''}); label {r.get('label') or '-'}, robot {r.get('robot') or '-'}, "
                f"space {r.get('space', 'joint')} (--json for the values)")
    if service == "demos/add":
        return r.get("id")
    return None


def record_arguments(p) -> None:
    p.add_argument("action", choices=["start", "stop", "cancel"], help="start a session, stop (keep) or cancel it")
    p.add_argument("session", nargs="?", help="stop/cancel: the session record start printed")
    p.add_argument("--robot", help="start: the robot whose joint states (or frame) are recorded")
    p.add_argument("--input", default="joint", help="joint (default) | pose | ros2_pose | a plugin's")
    p.add_argument("--label", help="start: the label of the demo it makes")
    p.add_argument("--source", help="pose: the device (default teleop)")
    p.add_argument("--frame", help="pose: the robot frame the device drives")
    p.add_argument("--topic", help="ros2_pose: the ROS 2 topic of the device's geometry_msgs/PoseStamped")
    p.add_argument("--domain-id", type=int, help="ros2_pose: the ROS_DOMAIN_ID (default 0)")
    p.add_argument("--joints", help="joint: a group of the robot (robots describe lists them) or J1,J2,...")
    p.add_argument("--smoothing", help="stop: a JSON smoothing spec, e.g. '{\"method\": \"savgol\"}'")


def record_request(args) -> tuple[str, dict]:
    if args.action == "start":
        req = {k: v for k, v in (("robot", args.robot), ("input", args.input), ("label", args.label),
                                 ("source", args.source), ("frame", args.frame), ("topic", args.topic),
                                 ("domain_id", args.domain_id)) if v is not None}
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


DEMOS = Command("demos", "add (a CSV, .npz or ROS bag), list, get or delete demos", demos_arguments, demos_request,
                demos_summary, run=demos_run)

COMMANDS = [
    DEMOS,
    Command("record", "record a demonstration: start (prints the session), stop SESSION, cancel SESSION",
            record_arguments, record_request, record_summary),
]
