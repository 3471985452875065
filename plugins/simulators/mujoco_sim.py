"""The ``mujoco`` simulator: the robot with mass, gravity, joint damping and contacts (MuJoCo).

    motiond run --simulate panda:mujoco          # or simulate = ["panda:mujoco"] in the TOML

The robot's URDF is compiled by MuJoCo (``package://`` resolved through the robot's
``package_dirs``, visual meshes dropped: MuJoCo collides the collision geometry). Mimic
joints become joint equality constraints. The scene's obstacles (the config's
``[[obstacles]]`` and ``scene/*``) are static geoms; a scene change rebuilds the world
with the robot's state kept.

Control: one torque motor per interface joint, limited by the URDF's effort limit, driven
by computed torque on the reference the executor's command points define (the same
interpolation contract as the ``kinematic`` simulator: ``daemon.simulator.Follower``), with
gravity compensation (MuJoCo's ``gravcomp``, counted in the actuator force and so in the
published ``efforts`` and their limits):

    τ = M(q) (a_ref + kp (q_ref − q) + kd (v_ref − v)) + c(q, v) + b v + g(q),   clipped to ±effort

M(q) is the joint-space inertia *where the robot is* (MuJoCo's ``qM`` of the step), c the
Coriolis and centrifugal forces, b the joint damping, a_ref the reference's acceleration
(limited to the joint's acceleration limit). So the error dynamics are the same second-order
system in every configuration — a PD tuned at one pose was unstable at others (its kd / M
grew past what an explicit 1 ms step can integrate where M is small) — with ``kp = ω²``,
``kd = 2 ζ ω`` from a ``bandwidth`` (Hz) and ``damping_ratio``; ``kp`` [1/s²] and ``kd`` [1/s]
tables override them joint by joint. Options, in ``[plugins.simulators.mujoco]``:

    timestep = 0.001          # [s]: the physics (and control) step, 1 kHz
    bandwidth = 8.0           # [Hz]
    damping_ratio = 1.0
    joint_damping = 0.5       # [N·m·s/rad] for joints whose URDF gives none
    kp = { panda_joint1 = 2500.0 }
    kd = { panda_joint1 = 100.0 }

``rollout(...)`` runs a plan faster than real time in a private copy of the world (no
topics) and returns the measured trajectory, the contacts and the efforts: what
refinement learns from.
"""

from __future__ import annotations

import hashlib
import sys
import threading

import numpy as np

from daemon.codec import pack
from daemon.errors import BadRequest
from daemon.simulator import Follower, Simulator
from .mujoco_world import World, options


class RolloutPool:
    """Worker processes (``rollout_worker``) holding the same world: rollouts of one batch run side by side.
    A worker that fails is dropped and its job rolled out in this process; nothing is lost."""

    def __init__(self, robot: str, entry: dict, obstacles: list, opts: dict, workers: int):
        import subprocess
        from daemon.codec import pack
        from plugins.simulators.rollout_worker import read_frame, write_frame
        self._read, self._write = read_frame, write_frame
        self.procs = []
        init = pack({"robot": robot, "entry": entry, "obstacles": obstacles, "opts": opts})
        for _ in range(workers):
            p = subprocess.Popen([sys.executable, "-m", "plugins.simulators.rollout_worker"], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
            write_frame(p.stdin, init)
            self.procs.append(p)
        self.ready = [self._reply(p) is not None for p in self.procs]
        self.locks = [threading.Lock() for _ in self.procs]

    def _reply(self, p):
        from daemon.codec import decode_arrays, unpack
        frame = self._read(p.stdout)
        return None if frame is None else decode_arrays(unpack(frame, 1 << 31))

    def alive(self) -> int:
        return sum(1 for p, ok in zip(self.procs, self.ready) if ok and p.poll() is None)

    def run(self, i: int, job: dict):
        """Job on worker i (blocking; the read releases the GIL), or None when that worker is gone."""
        from daemon.codec import pack
        p = self.procs[i]
        with self.locks[i]:
            if not self.ready[i] or p.poll() is not None:
                return None
            try:
                self._write(p.stdin, pack(job))
                out = self._reply(p)
            except (BrokenPipeError, OSError, ValueError):
                out = None
            if out is None or "error" in out:
                self.ready[i] = False
                return None
            return out

    def close(self) -> None:
        for p in self.procs:
            try:
                p.stdin.close()
                p.wait(timeout=2)
            except Exception:  # noqa: BLE001 - it is going anyway
                p.kill()


class MujocoSimulator(Simulator):
    name = "mujoco"
    ROLLOUT_WORKERS = 2            # processes a batch of rollouts runs on (refinement); 0: in this process

    def __init__(self, context, robot: str, rate: float = 50.0):
        super().__init__(context, robot, rate)
        self.opts = options(dict(context.config.get("mujoco", {})))
        self.names = self.robot.joint_names
        _, obstacles = context.obstacles(robot)
        self.world = World(self.robot, obstacles, self.opts)
        self.data = self.world.new_data(self.robot.default_values())
        self.follower = Follower(self.names, self.robot.default_values(),
                                 np.array([j.velocity for j in self.robot.joints]))
        self._ref = (self.follower.q.copy(), np.zeros(len(self.names)))     # the reference at the state's time
        self._owed = 0.0                     # seconds passed and not yet stepped (less than one timestep)
        self._worlds: dict = {}
        self._pools: dict = {}               # obstacle set -> RolloutPool (rollout_many), the last 2 kept
        self._world_lock = threading.Lock()
        context.on_scene_change(self._scene_changed)

    # ---- the running robot ----
    def command(self, msg: dict) -> None:
        if msg.get("stop"):
            q, _, _ = self.world.state(self.data)
            self.follower.hold(self.names, list(q))
            self._ref = (self.follower.q.copy(), np.zeros(len(self.names)))
            return
        self.follower.command(msg)

    def step(self, dt: float) -> None:
        """Physics steps of the model's timestep for the time that passed; the remainder waits for the next
        step, so the simulated world keeps to the clock the states are stamped with."""
        h = self.world.model.opt.timestep
        self._owed += dt
        n = int(self._owed / h + 1e-9)
        self._owed -= n * h
        if n:
            self._ref = self.world.follow(self.data, self.follower, *self._ref, h, n, within_limits=True)

    def joint_state(self) -> dict:
        q, v, e = self.world.state(self.data)
        return {"names": self.names, "positions": q, "velocities": v, "efforts": e}

    def set_state(self, names, positions) -> None:
        with self.lock:
            q, _, _ = self.world.state(self.data)
            for n, p in zip(names, positions):
                q[self.names.index(n)] = float(p)
            self.data = self.world.new_data(q)
            self.follower.hold(self.names, list(q))
            self._ref = (self.follower.q.copy(), np.zeros(len(self.names)))

    def contacts(self) -> list[dict]:
        with self.lock:
            return self.world.contacts(self.data)

    def _scene_changed(self, version: int, changed: list) -> None:
        _, obstacles = self.context.obstacles(self.robot_name)
        world = World(self.robot, obstacles, self.opts)
        with self.lock:
            q, v, _ = self.world.state(self.data)
            data = world.new_data(q)
            data.qvel[world.dadr] = v
            self.world, self.data = world, data

    # ---- learning ----
    def rollout(self, names: list[str], t, X, V=None, start=None, obstacles: list | None = None,
                settle: float = 0.0) -> dict:
        """A plan in a private copy of the world: ``names`` must be the robot's joints in any order."""
        cols = [names.index(n) for n in self.names] if list(names) != self.names else None
        if cols is not None and (sorted(names) != sorted(self.names)):
            raise BadRequest(f"joint_names: a mujoco rollout needs all joints of {self.robot_name!r}: {self.names}")
        X = np.asarray(X, float)[:, cols] if cols else np.asarray(X, float)
        V = None if V is None else (np.asarray(V, float)[:, cols] if cols else np.asarray(V, float))
        world = self.world
        if obstacles:
            key = hashlib.sha256(pack(obstacles)).hexdigest()
            with self._world_lock:
                if key not in self._worlds:
                    _, scene = self.context.obstacles(self.robot_name)
                    self._worlds[key] = World(self.robot, scene + list(obstacles), self.opts)
                    while len(self._worlds) > 8:
                        self._worlds.pop(next(iter(self._worlds)))
                world = self._worlds[key]
        out = world.rollout(np.asarray(t, float), X, V, start, settle)
        out["names"] = self.names
        return out

    def rollout_many(self, names: list[str], jobs: list[dict], obstacles: list | None = None) -> list[dict]:
        """Several rollouts (``jobs``: {t, X, V?, start?, settle?}, joints in ``names`` order) side by side on
        worker processes holding the same world; in this process when there are no workers or one fails."""
        if len(jobs) < 2 or self.ROLLOUT_WORKERS < 1:
            return [self.rollout(names, j["t"], j["X"], j.get("V"), j.get("start"), obstacles, j.get("settle", 0.0))
                    for j in jobs]
        cols = [names.index(n) for n in self.names] if list(names) != self.names else None
        pool = self._pool(obstacles or [])
        results: list = [None] * len(jobs)

        def work(w: int):
            for i in range(w, len(jobs), len(pool.procs)):
                j = jobs[i]
                X = np.asarray(j["X"], float)[:, cols] if cols else np.asarray(j["X"], float)
                V = None if j.get("V") is None else (np.asarray(j["V"], float)[:, cols] if cols
                                                     else np.asarray(j["V"], float))
                results[i] = pool.run(w, {"t": np.asarray(j["t"], float), "X": X, "V": V, "start": j.get("start"),
                                          "settle": float(j.get("settle", 0.0))})
        threads = [threading.Thread(target=work, args=(w,), daemon=True) for w in range(len(pool.procs))]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        out = []
        for r, j in zip(results, jobs):
            if r is None:          # that worker failed: this process rolls it out
                r = self.rollout(names, j["t"], j["X"], j.get("V"), j.get("start"), obstacles, j.get("settle", 0.0))
            else:
                r["contacts"] = list(r.get("contacts") or [])
                r["names"] = self.names
            out.append(r)
        return out

    def close_workers(self) -> None:
        """End the rollout worker processes (the daemon stops)."""
        with self._world_lock:
            pools, self._pools = self._pools, {}
        for pool in pools.values():
            pool.close()

    def stop(self) -> None:
        super().stop()
        self.close_workers()

    def _pool(self, obstacles: list) -> "RolloutPool":
        """The worker pool for this scene + ``obstacles`` (built once per obstacle set, the last 2 kept)."""
        _, scene = self.context.obstacles(self.robot_name)
        key = hashlib.sha256(pack(scene + list(obstacles))).hexdigest()
        with self._world_lock:
            pools = self._pools
            pool = pools.get(key)
            if pool is None or pool.alive() == 0:
                pool = pools[key] = RolloutPool(self.robot_name, self.context.robot_config(self.robot_name),
                                                scene + list(obstacles), self.opts, self.ROLLOUT_WORKERS)
                while len(pools) > 2:
                    pools.pop(next(iter(pools))).close()
            return pool
