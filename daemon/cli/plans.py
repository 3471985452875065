"""Plans: plan a model to a goal, the stored plans (list, get, delete), check a trajectory file."""

from __future__ import annotations

import json
from pathlib import Path

from . import shell
from .command import Command, floats
from .files import read_plan_file
from .output import first_failure


def plan_arguments(p) -> None:
    p.add_argument("--model", help="the model to plan (default: $MOTIOND_MODEL, else the last model this shell "
                                   "made active, else the daemon's active model)")
    p.add_argument("--start", type=floats, help="the start, one value per joint: 0.1,0.2 (default: the demo's)")
    p.add_argument("--goal", type=floats, help="the goal, one value per joint (default: the demo's)")
    p.add_argument("--duration", type=float, help="[s] the plan's duration (default: the demo's)")
    p.add_argument("--dt", type=float, help="[s] the time between points (default: the model's)")
    p.add_argument("--goal-tolerance", type=float, help="how close to the goal counts as reached")
    p.add_argument("--timing", choices=["demo", "fastest", "exact"],
                   help="demo (default): stretched to the robot's limits where too fast; fastest: time-optimal "
                        "along the path (TOPP-RA); exact: as asked, refused by the check where a limit breaks")
    p.add_argument("--no-check", action="store_true", help="do not check the plan against the limits and the scene")
    p.add_argument("--out", help="write the plan to FILE (.npz or .csv)")


def plan_request(args) -> tuple[str, dict]:
    req = {k: v for k, v in (("model", shell.model(args)), ("start", args.start), ("goal", args.goal),
                             ("duration", args.duration), ("dt", args.dt),
                             ("goal_tolerance", args.goal_tolerance), ("timing", args.timing)) if v is not None}
    if args.no_check:
        req["check"] = False
    return "plan", req


def plan_summary(service: str, r: dict) -> str | None:
    if service == 'plan':
        t, q = r["t"], r["positions"]
        check = r.get("check")
        verdict = (f"not checked: {r.get('unchecked') or 'no robot'}" if check is None
                   else ("safe" if check["ok"] else "UNSAFE"))
        tm = r.get("timing") or {}
        timed = (f" (asked {tm['requested']:.2f} s, stretched {tm['stretch']:.2f}× for {tm['limiting']})"
                 if tm.get("mode") == "demo" and tm.get("stretch", 1.0) > 1.0 else
                 f" (fastest within the limits; {tm['limiting']} at its limit)" if tm.get("mode") == "fastest" else "")
        return (f"plan {r['id']}: {len(t)} points over {t[-1] - t[0]:.2f} s{timed}, {q.shape[1]} joints; "
                f"stop: {r['stop_reason']}, reached goal: {r['reached_goal']} (error {r['goal_error']:.3g}); {verdict}")
    return None


def plans_arguments(p) -> None:
    p.add_argument("action", choices=["list", "get", "delete"], help="what to do with stored plans")
    p.add_argument("id", nargs="?", help="get/delete: the plan id")
    p.add_argument("--model", help="list: only this model's")
    p.add_argument("--out", help="get: write the plan to FILE (.npz, .csv or .json)")


def plans_request(args) -> tuple[str, dict]:
    if args.action == "list":
        return "plans/list", {"model": args.model} if args.model else {}
    if not args.id:
        raise SystemExit(f"motiond plans {args.action} ID")
    return f"plans/{args.action}", {"id": args.id}


def plans_summary(service: str, r: dict) -> str | None:
    if service == 'plans/list':
        lines = [f"{p['id']}  {p.get('model') or '-':<12} {p.get('name') or '':<12} "
                 f"{'unchecked' if p.get('ok') is None else 'safe' if p['ok'] else 'UNSAFE'}" for p in r["plans"]]
        return "\n".join(lines) or "(no plans)"
    if service == "plans/get":          # the plan's summary line: the values with --json or --out
        return plan_summary("plan", r)
    return None


def check_arguments(p) -> None:
    p.add_argument("file", help="the trajectory: .npz/.csv (t and one column per joint) or .json (a plan)")
    p.add_argument("--robot", required=True, help="the robot whose limits and scene it is checked against")
    p.add_argument("--obstacles", help="a .json file of extra obstacles")


def check_request(args) -> tuple[str, dict]:
    req = {"robot": args.robot, "trajectory": read_plan_file(args.file)}
    if args.obstacles:
        try:
            obs = json.loads(Path(args.obstacles).read_text())
        except (FileNotFoundError, json.JSONDecodeError) as e:
            raise SystemExit(f"motiond: {args.obstacles}: {e}") from None
        req["obstacles"] = obs.get("obstacles") if isinstance(obs, dict) else obs
    return "check", req


def check_summary(service: str, r: dict) -> str | None:
    if service == 'check':
        return "safe" if r["ok"] else f"UNSAFE: {first_failure(r)}"
    return None


def retime_arguments(p) -> None:
    p.add_argument("file", help="the trajectory: .npz/.csv (t and one column per joint) or .json (a plan)")
    p.add_argument("--robot", required=True, help="the robot whose limits it is timed to")
    p.add_argument("--timing", choices=["fastest", "scale"],
                   help="fastest (default): time-optimal along the path (TOPP-RA); scale: its own times stretched "
                        "or shrunk uniformly to the limits")
    p.add_argument("--dt", type=float, help="fastest: the sample period [s] (default 0.01)")
    p.add_argument("--out", help="write the timed trajectory to FILE (.npz, .csv or .json)")


def retime_request(args) -> tuple[str, dict]:
    traj = read_plan_file(args.file)
    req = {"robot": args.robot, "trajectory": traj}
    for k in ("timing", "dt"):
        if getattr(args, k) is not None:
            req[k] = getattr(args, k)
    return "retime", req


def retime_summary(service: str, r: dict) -> str | None:
    tr = r["trajectory"]
    return (f"{len(tr['t'])} points over {r['duration']:.3f} s ({r['timing']}; {r['limiting'] or 'no limit'} "
            "reached); --out FILE writes it")


COMMANDS = [
    Command("plan", "plan the active (or given) model to a goal", plan_arguments, plan_request, plan_summary),
    Command("plans", "list, get or delete stored plans", plans_arguments, plans_request, plans_summary),
    Command("check", "check a trajectory FILE (.npz/.csv/.json) against a robot's limits and the scene",
            check_arguments, check_request, check_summary),
    Command("retime", "time a trajectory FILE to a robot's limits along the same path (same ends exactly)",
            retime_arguments, retime_request, retime_summary),
]
