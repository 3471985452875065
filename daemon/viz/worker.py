"""The logging process (``python -m daemon.viz``): frames from the daemon in, prepared and logged."""

from __future__ import annotations

import logging
import os
import signal
import sys

from .. import codec
from .frames import FRAME, MAX_FRAME
from .logger import Logger
from .preparer import make_preparer
from .scheduling import idle_policy

log = logging.getLogger("motiond.viz")


EVENTS = ("demo", "plan", "model", "execution", "executed", "retarget", "scene", "refine", "recognition")


def worker(stdin=None, stdout=None, idle: bool = False) -> None:
    """``python -m daemon.viz``: read frames from stdin until ``close`` or end of input.

    SIGINT and SIGTERM are ignored: a terminal's Ctrl-C and systemd's stop reach the whole process group,
    and the daemon closes this process itself after flushing (else frames are lost and the file has no footer)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    hurry = []                   # SIGUSR1: the daemon is stopping and will not wait for the backlog
    signal.signal(signal.SIGUSR1, lambda *a: hurry.append(True))
    stdin = stdin or sys.stdin.buffer
    stdout = stdout or sys.stdout
    logger = preparer = None
    skipped = 0
    while True:
        head = stdin.read(FRAME.size)
        if len(head) < FRAME.size:
            break
        frame = codec.decode_arrays(codec.unpack(stdin.read(FRAME.unpack(head)[0]), MAX_FRAME, check=False))
        kind, payload = frame["k"], frame["m"]
        if kind == "close":
            break
        try:
            if kind == "open":
                logger = Logger(payload)
                preparer = make_preparer(payload)
            elif kind == "flush":
                if logger is not None:
                    logger.rec.flush()
                if idle and not hurry:   # before the ack: the daemon's next hurry comes after it (priority)
                    idle_policy()
                stdout.write(f"{payload}\n")
                stdout.flush()
            elif hurry and kind in EVENTS:
                skipped += 1
            elif logger is not None and kind in EVENTS:
                for sub, m in getattr(preparer, kind)(payload):
                    getattr(logger, sub)(m)
        except Exception:  # noqa: BLE001 - one bad frame never ends the recording
            log.exception("rerun logging failed on a %s frame", kind)
    if skipped:
        log.warning("rerun: %d frame(s) not logged: the daemon stopped before they were", skipped)
    if logger is not None:
        logger.rec.flush()
        logger.rec.disconnect()          # the file sink is dropped: its footer is written
    stdout.flush()
    os._exit(0)                          # rerun's interpreter teardown took ~2 s; everything is on disk

