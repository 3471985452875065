"""Models: learn one from demos, list, get, delete, activate, update, copy or put (import) them, recognize a
movement with a motion library, refine one by PoWER."""

from __future__ import annotations

from . import shell
from .command import Command, param, read_json
from .files import read_model_file


def learn_arguments(p) -> None:
    p.add_argument("demos", nargs="+", help="the demo ids to learn from")
    p.add_argument("--learner", default="dmp", help="the learner (default dmp; motiond info lists them)")
    p.add_argument("--param", action="append", type=param, default=[], metavar="NAME=VALUE",
                   help="a learner parameter (repeatable), VALUE as JSON: --param n_bases=40")


def learn_request(args) -> tuple[str, dict]:
    return "learn", {"learner": args.learner, "demos": args.demos, "params": dict(args.param)}


def models_arguments(p) -> None:
    p.add_argument("action", choices=["list", "get", "delete", "activate", "update", "copy", "put"],
                   help="what to do with models")
    p.add_argument("id", nargs="?", help="a model id (put: the file)")
    p.add_argument("--out", help="get: write the model to FILE (.mpk: msgpack, binary and compact; .json)")
    p.add_argument("--activate", action="store_true", help="put: make the imported model the active one")
    p.add_argument("demos", nargs="*", help="update: the demos to add")
    p.add_argument("--from", dest="from_ns", metavar="NS", help="copy: the namespace to export from")
    p.add_argument("--to", dest="to_ns", metavar="NS", help="copy: the namespace to import into")


def models_run(args) -> int:
    """``models copy`` talks to two namespaces; the other actions are one call."""
    from .calls import cmd_client
    from .fleet import cmd_models_copy
    return cmd_models_copy(args) if args.action == "copy" else cmd_client(args, MODELS)


def models_request(args) -> tuple[str, dict]:
    if args.action == "list":
        return "models/list", {}
    if args.action == "put":
        if not args.id:
            raise SystemExit("motiond models put FILE (a file models get ID --out FILE wrote)")
        return "models/put", {**read_model_file(args.id), **({"activate": True} if args.activate else {})}
    if not args.id:
        raise SystemExit(f"motiond models {args.action} ID")
    if args.action == "update":
        if not args.demos:
            raise SystemExit("motiond models update ID DEMO [DEMO ...]")
        return "models/update", {"id": args.id, "demos": args.demos}
    return f"models/{args.action}", {"id": args.id}


def models_summary(service: str, r: dict) -> str | None:
    if service == 'models/list':
        lines = [f"{'*' if m['active'] else ' '} {m['id']}  {m['learner']:<14} demos {','.join(m['demos'])}"
                 for m in r["models"]]
        return "\n".join(lines) or "(no models)"
    if service == 'learn':
        m, fit = r["model"], r["fit"]
        rmse = fit.get("rmse", fit.get("position_rmse"))
        if isinstance(rmse, (int, float)):
            rmse = [rmse]
        return f"learned {m['id']} ({m['learner']}, active={m['active']})" + (
            f"; reproduction RMSE: {', '.join(f'{x:.4g}' for x in rmse)}" if rmse else
            f"; {fit['demos']} demos, labels {', '.join(fit.get('labels') or []) or '-'}" if "demos" in fit else "")
    if service in ('models/update', 'models/activate'):
        m = r["model"]
        return (f"{m['id']} ({m['learner']}): {len(m.get('demos') or [])} demos"
                + (f", labels {', '.join(m['fit'].get('labels') or [])}" if isinstance(m.get("fit"), dict)
                   and m["fit"].get("labels") else "") + (" (active)" if m.get("active") else ""))
    return None


def recognize_arguments(p) -> None:
    p.add_argument("demo", help="the demo id of the (partial) movement")
    p.add_argument("--model", help="the motion library (default: $MOTIOND_MODEL, else the last model this shell "
                                   "made active, else the daemon's active model)")
    p.add_argument("--fraction", type=float, help="share of the whole movement the demo covers")
    p.add_argument("--d", type=int, help="eigenforces per library")
    p.add_argument("--method", choices=["kernel", "positions", "eigenforces"],
                   help="the recogniser (default: kernel, where the library has its statistics)")


def recognize_request(args) -> tuple[str, dict]:
    return "recognize", {k: v for k, v in (("demo", args.demo), ("model", shell.model(args)),
                                           ("fraction", args.fraction), ("d", args.d),
                                           ("method", args.method)) if v is not None}


def refine_arguments(p) -> None:
    p.add_argument("rewards", help="a .json file: a list of reward terms, or a refine request {rewards, ...}")
    p.add_argument("--model", help="the model to improve (default: $MOTIOND_MODEL, else the last model this shell "
                                   "made active, else the daemon's active model)")
    p.add_argument("--simulator", help="kinematic (default) or mujoco")
    p.add_argument("--episodes", type=int, help="rollouts to spend (default: the service's)")
    p.add_argument("--seed", type=int, help="the exploration's random seed (the same seed, the same result)")
    p.add_argument("--activate", action="store_true", help="make the refined model the active one")


def refine_request(args) -> tuple[str, dict]:
    spec = read_json(args.rewards)
    req = dict(spec) if isinstance(spec, dict) else {"rewards": spec}
    model = args.model or (None if "model" in req else shell.model(args))     # a file's model over the shell's
    req.update({k: v for k, v in (("model", model), ("simulator", args.simulator),
                                  ("episodes", args.episodes), ("seed", args.seed)) if v is not None})
    if args.activate:
        req["activate"] = True
    return "refine", req


def recognize_summary(service: str, r: dict) -> str | None:
    if service == 'recognize':
        near = ", ".join(f"{s['label']} {s['distance']:.3g}" for s in r["scores"][:5])
        return f"{r['label']}  ({r.get('method', '-')}; nearest: {near})"
    return None


def refine_summary(service: str, r: dict) -> str | None:
    if service == 'refine':
        m = r["model"]
        cost = (f" (cost {r['initial_cost']:.4g} → {r['best_cost']:.4g})"
                if r.get("initial_cost") is not None and r.get("best_cost") is not None else "")
        return (f"refined {m['id']} from {r['parent']}: return {r['initial_return']:.3g} → {r['best_return']:.3g}"
                f"{cost} in {r['episodes']} episodes ({r['unsafe']} unsafe candidates never run; stopped: {r['stopped']})"
                + (" (active)" if m.get("active") else ""))
    return None


MODELS = Command("models", "list, get, delete, activate, update (motion library), copy or put (import a file "
                 "models get --out wrote) models", models_arguments, models_request, models_summary, run=models_run)

COMMANDS = [
    Command("learn", "learn a model from demos", learn_arguments, learn_request, models_summary),
    MODELS,
    Command("recognize", "which label of a motion library a (partial) demo is", recognize_arguments,
            recognize_request, recognize_summary),
    Command("refine", "improve a model by PoWER in a simulator: motiond refine REWARDS.json [--model ID]",
            refine_arguments, refine_request, refine_summary),
]
