"""A MuJoCo rollout worker process: ``python -m plugins.simulators.rollout_worker``.

Refinement rolls several candidates out per iteration; the computed-torque loop is Python around
``mj_step`` and holds the GIL, so threads do not overlap (measured 1.0×). Worker processes do. The
protocol on stdin/stdout is length-prefixed msgpack frames (``daemon.codec``; no pickle): the first frame
``{robot, entry, obstacles, opts}`` builds the robot (its preset or URDF entry, as the daemon's config has
it) and the world; each next frame ``{t, X, V?, start?, settle}`` is answered with the rollout
``{t, positions, velocities, efforts, contacts}``, or ``{error}``.
"""

from __future__ import annotations

import struct
import sys


def read_frame(stream) -> bytes | None:
    head = stream.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack("<I", head)
    return stream.read(n)


def write_frame(stream, payload: bytes) -> None:
    stream.write(struct.pack("<I", len(payload)) + payload)
    stream.flush()


def main() -> int:
    import os
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    from daemon.codec import decode_arrays, pack, unpack
    from daemon.plugins import PluginHost
    from plugins.simulators.mujoco_world import World
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    first = read_frame(inp)
    if first is None:
        return 0
    init = decode_arrays(unpack(first, 1 << 30))
    host = PluginHost()
    host.load_entry_points()
    entry = dict(init.get("entry") or {})
    kind = entry.pop("preset", None) or ("urdf" if "urdf" in entry else init["robot"])
    robot = host.get("robots", kind)(init["robot"], entry)
    world = World(robot, list(init.get("obstacles") or []), init["opts"])
    write_frame(out, pack({"ready": True}))
    while True:
        frame = read_frame(inp)
        if frame is None:
            return 0
        job = decode_arrays(unpack(frame, 1 << 30))
        try:
            res = world.rollout(job["t"], job["X"], job.get("V"), job.get("start"), float(job.get("settle", 0.0)))
            write_frame(out, pack(res))
        except Exception as e:  # noqa: BLE001 - said to the parent, which rolls that one out itself
            write_frame(out, pack({"error": f"{type(e).__name__}: {e}"}))


if __name__ == "__main__":
    sys.exit(main())
