"""The MuJoCo world of one robot: its URDF compiled with motors, mimic constraints and the scene's obstacles,
the computed-torque control that follows the interpolation contract, and rollouts of a plan faster than real
time. Shared by the running simulator (:mod:`.mujoco_sim`) and its rollout workers (:mod:`.rollout_worker`)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pinocchio as pin

from daemon.errors import BadRequest
from daemon.handoff import checkpoint
from daemon.safety import obstacle_geometry
from daemon.simulator import Follower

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

    def follow(self, d, follower, q_ref, v_ref, h, n: int, each=None, within_limits: bool = False):
        """``n`` physics steps along the follower's reference: the feedback acts on the reference *at the state's
        time* (q_ref, v_ref), the feed-forward is the reference's acceleration over the step; returns the next
        reference. (Feedback on the reference one step ahead left a constant lag of v·h, 1–2 mrad.) The
        reference is taken CHUNK steps at a time (``Follower.advance_many``: bit for bit its steps one by one);
        ``each(k)``, if given, runs after the k-th step (0-based). ``within_limits``: the commanded acceleration
        (feed-forward and feedback together) is held to the joints' acceleration limits, as a drive that respects
        them (the running simulator: a plan at 0.98 of the limits was executed at up to 4.5×, the feedback
        correcting a tracking error at full gain)."""
        for k0 in range(0, n, self.CHUNK):
            Q, Vr = follower.advance_many(h, min(self.CHUNK, n - k0))
            Ar = np.diff(Vr, axis=0, prepend=v_ref[None]) / h
            for k in range(len(Q)):
                checkpoint()
                self.control_step(d, q_ref, v_ref, Ar[k], within_limits)
                q_ref, v_ref = Q[k], Vr[k]
                if each is not None:
                    each(k0 + k)
        return q_ref.copy(), v_ref.copy()

    def control_step(self, d, q_ref: np.ndarray, v_ref: np.ndarray, a_ref: np.ndarray | None = None,
                     within_limits: bool = False) -> None:
        """One physics step under computed torque toward (q_ref, v_ref, a_ref) (module docstring).
        ~25 µs of Python around MuJoCo's step: index maps are slices where they can be, no np.clip."""
        qi, di = self._qi, self._di
        q, v = d.qpos[qi], d.qvel[di]
        acc = self.kp * (q_ref - q) + self.kd * (v_ref - v)
        if a_ref is not None:
            acc += np.minimum(np.maximum(a_ref, -self.amax), self.amax)
        if within_limits:
            acc = np.minimum(np.maximum(acc, -self.amax), self.amax)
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

