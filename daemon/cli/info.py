"""The daemon and its robots: info, robots describe."""

from __future__ import annotations

from .command import Command
from .command import no_arguments


def info_request(args) -> tuple[str, dict]:
    return "info", {}


def info_summary(service: str, r: dict) -> str | None:
    if service == 'info':
        return (f"{r['name']} {r['version']} (protocol {r['protocol']}, namespace {r.get('namespace')})\n"
                + "\n".join(f"  {k}: {', '.join(r[k]) or '-'}" for k in ("robots", "inputs", "learners", "simulators", "rewards")))
    return None


def robots_arguments(p) -> None:
    p.add_argument("action", choices=["describe"], help="describe: joints, limits, frames, groups")
    p.add_argument("robot", help="the robot's name (motiond info lists them)")


def robots_request(args) -> tuple[str, dict]:
    return f"robots/{args.robot}/describe", {"fields": ["name", "joint_names", "position_limits", "velocity_limits",
                                                        "end_effector", "groups"]}


def robots_summary(service: str, r: dict) -> str | None:
    if service.startswith('robots/'):
        lim, vel = r.get("position_limits") or {}, r.get("velocity_limits") or []

        def num(x):
            return "-" if x is None else f"{float(x):.3g}"
        lines = [f"{r.get('name', service.split('/')[1])}: {len(r['joint_names'])} joints, end effector "
                 f"{r.get('end_effector')}"]
        for i, j in enumerate(r["joint_names"]):
            lo, hi = (lim.get(k) or [None] * len(r["joint_names"]) for k in ("lower", "upper"))
            lines.append(f"  {j:<24} [{num(lo[i])}, {num(hi[i])}]  velocity {num(vel[i] if i < len(vel) else None)}")
        if r.get("groups"):
            lines.append("groups: " + "; ".join(f"{g}: {', '.join(js)}" for g, js in r["groups"].items()))
        return "\n".join(lines)
    return None


COMMANDS = [
    Command("info", "the daemon's version and registered plugins", no_arguments, info_request, info_summary),
    Command("robots", "describe a robot: joints, limits, frames, groups, collision pairs", robots_arguments,
            robots_request, robots_summary),
]
