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
import math
import re
import sys
import threading
from pathlib import Path

import numpy as np
import pinocchio as pin

from daemon.codec import pack
from daemon.errors import BadRequest
from daemon.safety import obstacle_geometry
from daemon.simulator import Follower, Simulator

DEFAULTS = {"timestep": 0.001, "bandwidth": 8.0, "damping_ratio": 1.0, "joint_damping": 0.5, "kp": {}, "kd": {}}


def options(config: dict) -> dict:
    unknown = sorted(set(config) - set(DEFAULTS))
    if unknown:
        raise BadRequest(f"plugins.simulators.mujoco: unknown option(s) {unknown}; known: {sorted(DEFAULTS)}")
    out = {**DEFAULTS, **config}
    for key in ("timestep", "bandwidth", "damping_ratio", "joint_damping"):
        v = out[key]
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
            raise BadRequest(f"plugins.simulators.mujoco.{key}: expected a non-negative number")
    if not 1e-5 <= out["timestep"] <= 0.01:
        raise BadRequest("plugins.simulators.mujoco.timestep: expected 1e-5 to 0.01 s")
    return out


def _urdf_text(robot) -> str:
    if robot.urdf is None:
        raise BadRequest(f"simulate: robot {robot.name!r} has no URDF; the mujoco simulator compiles the URDF")
    text = robot.urdf.read_text()

    def resolve(m):
        package, rest = m.group(1), m.group(2)
        for d in robot.package_dirs:
            path = Path(d) / package / rest
            if path.exists():
                return str(path)
        return str(Path(robot.package_dirs[0]) / package / rest) if robot.package_dirs else m.group(0)
    text = re.sub(r"package://([^/\"]+)/([^\"]+)", resolve, text)
    text = re.sub(r"<visual\b.*?</visual>", "", text, flags=re.S)
    if not text.lstrip().startswith("<?xml") and "<robot" not in text:
        raise BadRequest(f"simulate: {robot.urdf} is not a URDF")
    # relative mesh paths resolve next to the URDF; keep MuJoCo from stripping them
    return re.sub(r"(<robot\b[^>]*>)", r'\1<mujoco><compiler strippath="false" discardvisual="true" '
                  r'balanceinertia="true"/></mujoco>', text, count=1)


class World:
    """A compiled MuJoCo model of one robot and its static obstacles, with the joint maps and gains."""

    def __init__(self, robot, obstacles: list, opts: dict):
        import mujoco
        self.mj = mujoco
        self.robot = robot
        self.names = robot.joint_names
        spec = mujoco.MjSpec.from_string(_urdf_text(robot))
        spec.option.timestep = float(opts["timestep"])
        effort = {}
        for k in range(1, robot.model.njoints):
            name = robot.model.names[k]
            jm = robot.model.joints[k]
            if jm.nv == 1 and jm.nq in (1, 2):
                effort[name] = float(robot.model.effortLimit[jm.idx_v])
        for body in spec.bodies:
            body.gravcomp = 1.0
        for j in spec.joints:
            j.actgravcomp = True
            if not np.any(np.asarray(j.damping)):
                j.damping = float(opts["joint_damping"])
        self._mimic(spec)
        for name in self.names:
            a = spec.add_actuator()
            a.name, a.target = f"motor_{name}", name
            a.trntype = mujoco.mjtTrn.mjTRN_JOINT
            e = effort.get(name, 0.0)
            if e > 0 and math.isfinite(e):
                a.ctrllimited, a.ctrlrange = True, [-e, e]
        for i, ob in enumerate(obstacles):
            self._add_obstacle(spec, ob, i)
        try:
            self.model = spec.compile()
        except Exception as e:  # noqa: BLE001 - mujoco.FatalError / ValueError: one line naming the robot
            raise BadRequest(f"simulate: MuJoCo could not compile robot {robot.name!r}: {e}") from None
        m = self.model
        jid = [m.joint(n).id for n in self.names]
        self.qadr = np.array([m.jnt_qposadr[j] for j in jid])
        self.dadr = np.array([m.jnt_dofadr[j] for j in jid])
        self.act = np.array([m.actuator(f"motor_{n}").id for n in self.names])
        self.lo = np.where(m.actuator_ctrllimited[self.act], m.actuator_ctrlrange[self.act, 0], -np.inf)
        self.hi = np.where(m.actuator_ctrllimited[self.act], m.actuator_ctrlrange[self.act, 1], np.inf)
        self.kp, self.kd = self._gains(opts)
        self.geom_label = [self._label(g) for g in range(m.ngeom)]
        self.obstacle_geoms = {g for g in range(m.ngeom) if m.geom(g).name.startswith("obstacle:")}

    def _mimic(self, spec) -> None:
        """Joint equalities for mimic joints the URDF importer did not already couple."""
        coupled = {e.name1 for e in spec.equalities}
        m = self.robot.model
        by_q = {m.joints[k].idx_q: m.names[k] for k in range(1, m.njoints) if m.joints[k].nq == 1}
        for k in range(1, m.njoints):
            jm = m.joints[k]
            if jm.shortname() == "JointModelMimic" and jm.idx_q in by_q and m.names[k] not in coupled:
                mimic = jm.extract()
                eq = spec.add_equality()
                eq.type = self.mj.mjtEq.mjEQ_JOINT
                eq.objtype = self.mj.mjtObj.mjOBJ_JOINT
                eq.name1, eq.name2 = m.names[k], by_q[jm.idx_q]
                eq.data[:5] = [float(mimic.offset), float(mimic.scaling), 0.0, 0.0, 0.0]

    def _add_obstacle(self, spec, ob: dict, i: int) -> None:
        import coal
        name, geom, M = obstacle_geometry(ob, i, self.robot)
        g = spec.worldbody.add_geom()
        g.name = f"obstacle:{name}"
        q = pin.Quaternion(M.rotation)
        g.pos, g.quat = M.translation.tolist(), [q.w, q.x, q.y, q.z]
        t = self.mj.mjtGeom
        if isinstance(geom, coal.Box):
            g.type, g.size = t.mjGEOM_BOX, np.asarray(geom.halfSide).tolist()
        elif isinstance(geom, coal.Sphere):
            g.type, g.size = t.mjGEOM_SPHERE, [geom.radius, 0, 0]
        elif isinstance(geom, coal.Cylinder):
            g.type, g.size = t.mjGEOM_CYLINDER, [geom.radius, geom.halfLength, 0]
        elif isinstance(geom, coal.Halfspace):
            g.type, g.size = t.mjGEOM_PLANE, [0, 0, 1]          # infinite; collides as the solid below
        else:                                                    # a convex mesh
            mesh = spec.add_mesh()
            mesh.name = f"obstacle_mesh_{i}"
            mesh.uservert = np.asarray(ob["vertices"], dtype=float).ravel().tolist()
            g.type, g.meshname = t.mjGEOM_MESH, mesh.name

    def _label(self, g: int) -> str:
        m = self.model
        name = m.geom(g).name
        if name:
            return name.removeprefix("obstacle:")
        return m.body(m.geom_bodyid[g]).name

    def _gains(self, opts: dict):
        """Per-unit-inertia gains (the inertia is applied where the robot is, every step)."""
        w = 2 * math.pi * float(opts["bandwidth"])
        kp = np.full(len(self.names), w * w)
        kd = np.full(len(self.names), 2 * float(opts["damping_ratio"]) * w)
        for table, arr in (("kp", kp), ("kd", kd)):
            unknown = sorted(set(opts[table]) - set(self.names))
            if unknown:
                raise BadRequest(f"plugins.simulators.mujoco.{table}: no joint(s) {unknown} on {self.robot.name!r}")
            for n, v in opts[table].items():
                arr[self.names.index(n)] = float(v)
        m = self.model
        self._vec, self._res = np.zeros(m.nv), np.zeros(m.nv)
        as_slice = lambda idx: slice(int(idx[0]), int(idx[-1]) + 1) if len(idx) and np.array_equal(  # noqa: E731
            idx, np.arange(idx[0], idx[0] + len(idx))) else idx
        self._qi, self._di, self._ai = as_slice(self.qadr), as_slice(self.dadr), as_slice(self.act)
        self.damping = np.asarray(m.dof_damping[self.dadr], dtype=float).copy()
        amax = np.array([j.acceleration for j in self.robot.joints])
        self.amax = np.where(np.isfinite(amax), amax, 50.0)
        return kp, kd

    def full_q(self, values: np.ndarray) -> np.ndarray:
        """MuJoCo qpos with the interface joints at ``values`` (mimic joints follow, the rest at 0)."""
        q = np.zeros(self.model.nq)
        q[self.qadr] = values
        m = self.robot.model
        for k in range(1, m.njoints):
            jm = m.joints[k]
            if jm.shortname() == "JointModelMimic":
                mimic = jm.extract()
                master = next((c for c, j in enumerate(self.robot.joints) if j.idx_q == jm.idx_q), None)
                if master is not None:
                    q[self.model.jnt_qposadr[self.model.joint(m.names[k]).id]] = \
                        mimic.offset + mimic.scaling * values[master]
        return q

    def new_data(self, values: np.ndarray):
        d = self.mj.MjData(self.model)
        d.qpos[:] = self.full_q(values)
        self.mj.mj_forward(self.model, d)
        return d

    #: physics steps whose reference is taken at once: a 10 s segment between two points (a plan's dt may be 10 s)
    #: is 10,000 steps, and a plugin's longer one must not cost memory in proportion
    CHUNK = 4096

    def follow(self, d, follower, q_ref, v_ref, h, n: int, each=None):
        """``n`` physics steps along the follower's reference: the feedback acts on the reference *at the state's
        time* (q_ref, v_ref), the feed-forward is the reference's acceleration over the step; returns the next
        reference. (Feedback on the reference one step ahead left a constant lag of v·h, 1–2 mrad.) The
        reference is taken CHUNK steps at a time (``Follower.advance_many``: bit for bit its steps one by one);
        ``each(k)``, if given, runs after the k-th step (0-based)."""
        for k0 in range(0, n, self.CHUNK):
            Q, Vr = follower.advance_many(h, min(self.CHUNK, n - k0))
            Ar = np.diff(Vr, axis=0, prepend=v_ref[None]) / h
            for k in range(len(Q)):
                self.control_step(d, q_ref, v_ref, Ar[k])
                q_ref, v_ref = Q[k], Vr[k]
                if each is not None:
                    each(k0 + k)
        return q_ref.copy(), v_ref.copy()

    def control_step(self, d, q_ref: np.ndarray, v_ref: np.ndarray, a_ref: np.ndarray | None = None) -> None:
        """One physics step under computed torque toward (q_ref, v_ref, a_ref) (module docstring).
        ~25 µs of Python around MuJoCo's step: index maps are slices where they can be, no np.clip."""
        qi, di = self._qi, self._di
        q, v = d.qpos[qi], d.qvel[di]
        acc = self.kp * (q_ref - q) + self.kd * (v_ref - v)
        if a_ref is not None:
            acc += np.minimum(np.maximum(a_ref, -self.amax), self.amax)
        vec, res = self._vec, self._res
        vec[di] = acc
        self.mj.mj_mulM(self.model, d, res, vec)            # M(q) · acc, without forming M
        # + Coriolis and centrifugal forces and the joint damping (gravity is compensated by gravcomp)
        tau = res[di] + d.qfrc_bias[di] - d.qfrc_gravcomp[di] + self.damping * v
        d.ctrl[self._ai] = np.minimum(np.maximum(tau, self.lo), self.hi)
        self.mj.mj_step(self.model, d)

    def contacts(self, d) -> list[dict]:
        """Touching pairs now: {a, b, depth [m], force [N]} (normal force), robot parts by link name."""
        out = []
        f6 = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            if c.dist > 0:
                continue
            self.mj.mj_contactForce(self.model, d, i, f6)
            out.append({"a": self.geom_label[c.geom1], "b": self.geom_label[c.geom2],
                        "depth": float(-c.dist), "force": float(abs(f6[0])),
                        "obstacle": bool(c.geom1 in self.obstacle_geoms or c.geom2 in self.obstacle_geoms)})
        return out

    def state(self, d) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return d.qpos[self.qadr].copy(), d.qvel[self.dadr].copy(), d.qfrc_actuator[self.dadr].copy()

    def rollout(self, t: np.ndarray, X: np.ndarray, V: np.ndarray | None = None, start: np.ndarray | None = None,
                settle: float = 0.0) -> dict:
        """Follow the command points (t (N,), X (N, k) of all interface joints, V optional) from ``start``
        (default X[0]) at rest, faster than real time; the state at every point's time (and ``settle`` s
        after the last), every contact of any physics step (the strongest per pair and segment, ``index`` the
        point the segment leads to, ``t`` when it was strongest), the effort."""
        dt = self.model.opt.timestep
        start = X[0] if start is None else start
        d = self.new_data(start)
        vmax = np.array([j.velocity for j in self.robot.joints])
        f = Follower(self.names, start, vmax)
        times = list(np.asarray(t, float)) + ([float(t[-1]) + settle] if settle > 0 else [])
        P, Vm, E = (np.empty((len(times), len(self.names))) for _ in range(3))
        touched: dict = {}             # (a, b, point index) -> the deepest contact of that pair on that segment
        now = float(t[0])
        q_ref, v_ref = np.array(start, dtype=float), np.zeros(len(self.names))
        for i, ti in enumerate(times):
            if i < len(t):
                f.command({"execution": "rollout", "t": float(t[i]), "names": self.names, "positions": X[i],
                           "velocities": None if V is None else V[i]})
            n, t_seg = 0, now          # the physics steps up to this point's time, from the segment's start
            while now < ti - 1e-12:
                now += dt
                n += 1

            def touching(k, i=i, t_seg=t_seg):
                if d.ncon:             # every physics step, not only at the points: contacts between them count
                    for c in self.contacts(d):
                        key = (c["a"], c["b"], i)
                        if key not in touched or c["force"] > touched[key]["force"]:
                            touched[key] = {"t": t_seg + (k + 1) * dt, "index": i, **c}
            q_ref, v_ref = self.follow(d, f, q_ref, v_ref, dt, n, touching)
            P[i], Vm[i], E[i] = self.state(d)
        contacts = sorted(touched.values(), key=lambda c: c["t"])
        return {"t": np.array(times), "positions": P, "velocities": Vm, "efforts": E, "contacts": contacts}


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
            self._ref = self.world.follow(self.data, self.follower, *self._ref, h, n)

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
