"""The daemon side of the viewer: a logging process of its own, fed frames of plain data; a full queue drops,
a dead child stops logging, the daemon goes on."""

from __future__ import annotations

import logging
import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from .. import codec, handoff
from ..errors import ConfigError
from .frames import FRAME
from .scheduling import normal_policy


log = logging.getLogger("motiond.viz")


def new_recording(data_dir: Path, keep: int = 10) -> Path:
    """A recording of its own for this run: ``<data_dir>/recordings/motiond-<start time>.rrd``, with
    ``<data_dir>/motiond.rrd`` a link to the newest. A restart never truncates the run before it (the one
    a user most wants after a crash); only the oldest beyond ``keep`` (config ``[rerun] keep``) are removed."""
    import time
    folder = data_dir / "recordings"
    folder.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime())
    path = folder / f"motiond-{stamp}.rrd"
    k = 1
    while path.exists():
        k += 1
        path = folder / f"motiond-{stamp}-{k}.rrd"
    old = sorted(folder.glob("motiond-*.rrd"), key=lambda p: p.stat().st_mtime)
    for p in old[: max(0, len(old) - max(keep, 1) + 1)]:
        p.unlink(missing_ok=True)
    link = data_dir / "motiond.rrd"
    if link.is_symlink() or link.exists():
        if link.is_symlink():
            link.unlink()
        else:                                   # a recording from before per-run files: keep it with the others
            link.rename(folder / f"motiond-before-{stamp}.rrd")
    try:
        link.symlink_to(path.relative_to(data_dir))
    except OSError:                             # no symlinks here: the per-run file is still there
        pass
    return path


#: a plan is drawn with at most this many points (plus those its check names): a 600,000-point plan grew the
#: recording by 30 MB; the stored plan keeps every point
MAX_VIEW_POINTS = 4000
#: collisions and limit violations drawn per check
MAX_VIEW_FINDINGS = 200


def thin_plan(view: dict) -> dict:
    """``view`` with evenly spaced points, always keeping the last one and every point its check's drawn
    findings name (their ``index`` renumbered into the thinned plan)."""
    t = np.asarray(view["t"], dtype=float)
    check = view.get("check")
    if check is not None:
        check = {**check, "collisions": list(check.get("collisions") or [])[:MAX_VIEW_FINDINGS],
                 "limit_violations": list(check.get("limit_violations") or [])[:MAX_VIEW_FINDINGS]}
    if len(t) <= MAX_VIEW_POINTS:
        return {**view, "check": check} if check is not None else view
    stride = -(-len(t) // MAX_VIEW_POINTS)
    named = [f["index"] for k in ("collisions", "limit_violations") for f in (check or {}).get(k, [])
             if isinstance(f.get("index"), int) and 0 <= f["index"] < len(t)]
    keep = np.unique(np.r_[np.arange(0, len(t), stride), len(t) - 1, np.asarray(named, dtype=int)])
    out = {**view, "t": t[keep], "positions": np.asarray(view["positions"])[keep]}
    if view.get("std") is not None and np.ndim(view["std"]) == 2:
        out["std"] = np.asarray(view["std"])[keep]
    if view.get("poses") is not None:
        out["poses"] = {"positions": np.asarray(view["poses"]["positions"])[keep]}
    if check is not None:
        def renumber(f):
            return {**f, "index": int(np.searchsorted(keep, f["index"]))} if isinstance(f.get("index"), int) else f
        check["collisions"] = [renumber(f) for f in check["collisions"]]
        check["limit_violations"] = [renumber(f) for f in check["limit_violations"]]
        out["check"] = check
    return out


class Viewer:
    """Daemon side: turns demos, plans, checks, models and executions into logging frames."""

    def __init__(self, cfg, robots):
        self.robots = robots
        self.cfg_obstacles = list(cfg.obstacles or [])
        opts = dict(cfg.rerun or {})
        self.mode = opts.get("mode", "save")
        # the mode and the other keys were checked with the config (Config.validate)
        if self.mode == "serve" and not opts.get("allow_remote", False):
            # rerun's gRPC server has no bind address: it listens on every interface
            raise ConfigError("rerun.mode = 'serve': rerun's gRPC server listens on every interface (it has no "
                              "loopback option); set [rerun] allow_remote = true to accept that, or use mode = "
                              "'connect' to a viewer on this machine (rerun --serve-web, or rerun)")
        self.path = new_recording(Path(cfg.data_dir), int(opts.get("keep", 10))) if self.mode == "save" else None
        self._proc = None
        self._acks: dict[int, threading.Event] = {}
        self._ack_lock = threading.Lock()
        self._n = 0
        if self.mode == "off":
            return
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        self._proc = subprocess.Popen([sys.executable, "-m", "daemon.viz"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, env=env, close_fds=True)
        self._q: queue.Queue = queue.Queue(maxsize=10_000)
        self._thread = threading.Thread(target=self._work, name="motiond-viz", daemon=True)
        self._thread.start()
        self._reader = threading.Thread(target=self._read_acks, name="motiond-viz-acks", daemon=True)
        self._reader.start()
        self._send(["open", {"mode": self.mode, "path": str(self.path) if self.path else None,
                             "name": cfg.name, "port": int(opts.get("port", 9876)),
                             "url": opts.get("url", "rerun+http://127.0.0.1:9876/proxy"),
                             "data_dir": str(cfg.data_dir), "robots": cfg.robots, "margin": cfg.margin}])

    # ---- plumbing ----
    @property
    def on(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def _send(self, frame) -> None:
        data = codec.pack({"k": frame[0], "m": frame[1] if len(frame) > 1 else None})
        try:
            self._proc.stdin.write(FRAME.pack(len(data)) + data)
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            log.warning("the rerun logging process is gone; logging stops")

    def _read_acks(self) -> None:
        for line in self._proc.stdout:
            try:
                n = int(line)
            except ValueError:
                continue
            with self._ack_lock:
                ev = self._acks.pop(n, None)
                others = bool(self._acks)
            if others:                   # the child went back to idle after this flush: the others still wait
                self._hurry()
            if ev is not None:
                ev.set()

    def _work(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            handoff.wait_quiet()           # between requests: a plan's frames beside the next request slowed it
            while job is not None:         # then what queued meanwhile, at once
                try:
                    for frame in job():
                        self._send(frame)
                except Exception:  # noqa: BLE001 - a viewer problem never reaches a client
                    log.exception("rerun logging failed")
                try:
                    job = self._q.get_nowait()
                except queue.Empty:
                    break
                if job is None:
                    return

    def _submit(self, fn, *args) -> None:
        if not self.on:
            return
        try:
            self._q.put_nowait(lambda: fn(*args))
        except queue.Full:
            log.warning("rerun queue full: dropping a log call")

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until everything submitted so far is logged and written (tests, the demo); False on timeout."""
        if not self.on:
            return True
        with self._ack_lock:
            self._n += 1
            n, ev = self._n, threading.Event()
            self._acks[n] = ev
        self._hurry()
        self._q.put(lambda: [["flush", n]])
        return ev.wait(timeout)

    def _hurry(self) -> None:
        """Someone waits for the recording: the child's threads leave SCHED_IDLE (:func:`priority`) until it has
        acknowledged the flushes asked for (set from here: the child need not be scheduled to hear it)."""
        if self._proc is not None:
            normal_policy(self._proc.pid)

    def close(self) -> None:
        if self._proc is None:
            return
        if self.on:
            # what is queued is logged if the child keeps up; on a stop under load the backlog is dropped
            # after half a second (counted in the log) so the recording still closes cleanly and at once:
            # SIGUSR1 tells the child to read past the frames it has not logged yet, up to the close
            if not self.flush(timeout=0.5):
                try:
                    self._proc.send_signal(signal.SIGUSR1)
                except (OSError, ValueError):
                    pass
            dropped = 0
            while True:
                try:
                    self._q.get_nowait()
                    dropped += 1
                except queue.Empty:
                    break
            if dropped:
                log.warning("rerun: %d queued log call(s) dropped at stop", dropped)
            self._q.put(None)
            self._thread.join(timeout=10)
            self._hurry()                # the close and the file's footer at the normal policy
            self._send(["close"])
            try:
                self._proc.stdin.close()
            except OSError:
                pass
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
        self._proc = None

    # ---- events (forwarded as they are; the child prepares and logs them) ----
    def _event(self, kind: str, payload: dict) -> None:
        self._submit(lambda: [[kind, payload]])

    def demo(self, demo_id: str, wire: dict) -> None:
        self._event("demo", {"id": demo_id, "wire": wire})

    def plan(self, plan_id: str, plan: dict, obstacles: list | None = None) -> None:
        """A plan, its check and the request's own ``obstacles`` it was checked against."""
        keep = ("t", "joint_names", "positions", "robot", "check", "std")
        view = {k: plan[k] for k in keep if plan.get(k) is not None}
        if plan.get("poses") is not None:
            view["poses"] = {"positions": plan["poses"]["positions"]}
        view = thin_plan(view)
        if obstacles and plan.get("check") is not None:
            view["obstacles"] = list(obstacles)
        self._event("plan", {"id": plan_id, "plan": view})

    def model(self, model_id: str, model, demo) -> None:
        """A model's insides, computed in the child from the model's plain data."""
        if not hasattr(model, "insides"):
            return
        data = model.insides_data() if hasattr(model, "insides_data") else model.to_data()
        self._event("model", {"id": model_id, "learner": model.learner, "data": data,
                              "demo": demo.to_wire() if demo is not None else None})

    def scene(self, scene: dict, robots: list[str]) -> None:
        """The scene's obstacles (and the config's), per robot, drawn where they are."""
        cfg_obs = [dict(o, name=o.get("name") or f"obstacle_{i}") for i, o in enumerate(self.cfg_obstacles)]
        self._event("scene", {"version": scene["version"], "obstacles": cfg_obs + scene["obstacles"],
                              "robots": list(robots)})

    def executed(self, execution: str, robot: str, names: list, times, X) -> None:
        """The points an execution sent (wall-clock times): the robot replays them on wall_time."""
        self._event("executed", {"execution": execution, "robot": robot, "names": list(names),
                                 "times": np.asarray(times, float), "X": np.asarray(X, float)})

    def retarget(self, execution: str, robot: str, names: list, t_old, X_old, t_new, X_new, k: int) -> None:
        """A goal switch during an execution: the remainder it had and the one it has from the switch point
        (end-effector paths under executions/<id>/retarget/<n>/old and /new)."""
        self._event("retarget", {"execution": execution, "robot": robot, "names": list(names), "k": int(k),
                                 "old": np.asarray(X_old[k:], float), "new": np.asarray(X_new[k:], float)})

    def refine(self, session: str, returns, targets=None) -> None:
        """The return of every episode of a refinement, under refine/<session>/return, and the 3-D points its
        reward asked for (via points, goals) under refine/<session>/targets."""
        self._event("refine", {"session": session, "returns": np.asarray(returns, float),
                               "targets": [[str(label), [float(x) for x in p]] for label, p in (targets or [])]})

    def recognition(self, model_id: str, labels: list, result: dict, fraction: float) -> None:
        """A recognition: the distance to every label (in the library's label order) as a bar chart and the
        verdict as text, under recognitions/<model> on the ``recognition`` timeline (one step per call)."""
        dist = {s["label"]: s["distance"] for s in result["scores"]}
        goal = result.get("goal")
        self._event("recognition", {
            "model": model_id, "labels": [str(x) for x in labels], "label": result["label"],
            "distances": np.array([dist.get(x, np.nan) for x in labels], float), "method": result["method"],
            "fraction": float(fraction), "goal": None if goal is None else np.asarray(goal, float),
            "goal_std": None if goal is None else np.asarray(result["goal_std"], float)})

    def execution(self, progress: dict) -> None:
        self._event("execution", {"execution": progress["execution"], "time": float(progress["time"]),
                                  "index": float(progress["index"]), "state": progress["state"]})

