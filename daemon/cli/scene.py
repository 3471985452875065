"""The scene: get it, add or set obstacles from a JSON file, remove them by name, clear it."""

from __future__ import annotations

from .command import Command, read_json


def scene_arguments(p) -> None:
    p.add_argument("action", choices=["get", "add", "set", "remove", "clear"], help="what to do with the scene")
    p.add_argument("args", nargs="*", help="add/set: a .json file holding a list of obstacles (or "
                                           "{obstacles: [...]}); remove: obstacle names")
    p.add_argument("--replace", action="store_true", help="add: replace obstacles of the same name")


def scene_request(args) -> tuple[str, dict]:
    if args.action == "get":
        return "scene/get", {}
    if args.action == "clear":
        return "scene/set", {"obstacles": []}
    if args.action == "remove":
        if not args.args:
            raise SystemExit("motiond scene remove NAME [NAME ...]")
        return "scene/remove", {"names": args.args}
    if len(args.args) != 1:
        raise SystemExit(f"motiond scene {args.action} FILE.json")
    obstacles = read_json(args.args[0])
    if isinstance(obstacles, dict):
        obstacles = obstacles.get("obstacles")
    req = {"obstacles": obstacles}
    if args.action == "add" and args.replace:
        req["replace"] = True
    return f"scene/{args.action}", req


def scene_summary(service: str, r: dict) -> str | None:
    if service == 'scene/get':
        lines = [f"scene version {r['version']}: {len(r['obstacles'])} obstacle(s)"]
        for o in r["obstacles"]:
            p = (o.get("pose") or {}).get("position", [0, 0, 0])
            where = f"in {o['frame']} of {o.get('robot')}" if o.get("frame") not in (None, "world") else "in world"
            lines.append(f"  {o['name']:<16} {o['shape']:<9} at ({', '.join(f'{float(x):.3g}' for x in p)}) {where}"
                         + (f", robot {o['robot']} only" if o.get("robot") else ""))
        return "\n".join(lines)
    if service.startswith('scene/'):
        return f"scene version {r['version']}: {', '.join(r['obstacles']) or '(empty)'} (changed: {', '.join(r['changed'])})"
    return None


COMMANDS = [
    Command("scene", "the world model: get, add, set (from a JSON file), remove or clear obstacles",
            scene_arguments, scene_request, scene_summary),
]
