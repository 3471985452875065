"""This shell's session: the model the last ``motiond learn`` (``models put|activate``, ``refine``) in this shell
made active, so that ``plan``, ``recognize`` and ``refine`` without ``--model`` use it — not whatever a script or
another user last made the daemon's active model (a script's 2-DoF model broke a user's next 7-joint plan).

Which model a command uses: ``--model ID``, else ``$MOTIOND_MODEL``, else this shell's last model for the
daemon at that endpoint and namespace, else the daemon's active model. The file is
``$MOTIOND_SESSION`` if set, else ``$XDG_RUNTIME_DIR/motiond/shell-<session id>.json`` (``~/.cache/motiond``
without XDG_RUNTIME_DIR): one per terminal session (``os.getsid``), gone with the machine's runtime folder."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

#: services whose reply names a model that this shell should use next
MAKES_MODEL = ("learn", "models/put", "models/activate", "refine")


def path() -> Path:
    if os.environ.get("MOTIOND_SESSION"):
        return Path(os.environ["MOTIOND_SESSION"])
    base = os.environ.get("XDG_RUNTIME_DIR") or str(Path.home() / ".cache")
    return Path(base) / "motiond" / f"shell-{os.getsid(0)}.json"


def _key(args) -> str:
    return f"{args.connect} {args.namespace}"


def _read() -> dict:
    try:
        data = json.loads(path().read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def model(args) -> str | None:
    """The model a command without ``--model`` uses (None: the daemon's active one)."""
    if getattr(args, "model", None):
        return args.model
    if os.environ.get("MOTIOND_MODEL"):
        return os.environ["MOTIOND_MODEL"]
    found = _read().get(_key(args))
    return found if isinstance(found, str) else None


def remember(args, service: str, reply) -> None:
    """After a call of one of :data:`MAKES_MODEL`: its model is this shell's from now on (never fails a command:
    a folder that cannot be written only loses the memory)."""
    m = reply.get("model") if isinstance(reply, dict) else None
    model_id = m.get("id") if isinstance(m, dict) else None
    if service not in MAKES_MODEL or not isinstance(model_id, str) or not m.get("active"):
        return                                      # a model that did not become active is not "the" model
    data = _read()
    data[_key(args)] = model_id
    p = path()
    try:
        p.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(data, f)
        os.replace(tmp, p)
    except OSError:
        pass
