"""Giving memory back: glibc keeps what a large request freed (a 100,000-point plan, a big library fit) in its
heaps, so a long-running daemon's RSS climbs to its highest water mark and stays there (the fuzz run: +54 MB
after schema-random plans). After a long request the daemon asks glibc to return free pages (``malloc_trim``),
at most once a second and off the reply path; and it keeps two malloc arenas instead of glibc's eight per
core, one of which each busy thread would otherwise fill and keep. Elsewhere (macOS, musl) these do nothing."""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
import time

M_ARENA_MAX = -8
_lock = threading.Lock()
_last = [0.0]


def _libc():
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return lib if hasattr(lib, "malloc_trim") and hasattr(lib, "mallopt") else None
    except OSError:
        return None


LIBC = _libc()


def limit_arenas(n: int = 2) -> None:
    """At most ``n`` malloc arenas (call before the worker threads start). Process-wide: a daemon embedded in
    another program sets it for that program too."""
    if LIBC is not None:
        LIBC.mallopt(M_ARENA_MAX, n)


def trim(every: float = 1.0) -> bool:
    """Return free heap pages to the system, unless that was done less than ``every`` seconds ago."""
    if LIBC is None:
        return False
    now = time.monotonic()
    with _lock:
        if now - _last[0] < every:
            return False
        _last[0] = now
    LIBC.malloc_trim(0)
    return True
