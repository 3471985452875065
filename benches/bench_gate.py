"""Safety gate vs a naive per-point loop, and IK throughput (seed 002 §4.4: REEM took ~4,200 ms
to check a 600-point gesture point by point)."""

from __future__ import annotations

import tempfile

import numpy as np
import pinocchio as pin

from benches.common import best_of, best_of_interleaved, row
from daemon.config import Config
from daemon.plugins import PluginHost
from daemon.robots import RobotManager
from daemon.store import Store
from plugins.robots.urdf import erd_share

ARMS = {
    "panda": [f"panda_joint{i}" for i in range(1, 8)],
    "tiago": [f"arm_{i}_joint" for i in range(1, 8)],
}
#: where each arm waves from, relative to its default configuration (tiago's default is folded)
HOME = {"panda": np.zeros(7), "tiago": np.array([1.2, -0.3, -1.5, 1.8, 0, 0, 0])}


def gesture(robot, names, T=600, duration=12.0):
    """A waving gesture around the default configuration: 600 points at 0.02 s."""
    t = np.linspace(0, duration, T)
    x = t / duration
    env = np.sin(np.pi * x) ** 2
    amp = np.array([0.4, 0.3, 0.3, 0.4, 0.3, 0.3, 0.3])[: len(names)]
    wave = np.sin(2 * np.pi * 3 * x)[:, None] * amp * env[:, None]
    return t, robot.default_values(names) + wave


def scene_of(n: int, seed: int = 0) -> list[dict]:
    """n obstacles on a shell 0.9–1.2 m from the panda's base (around it, out of the gesture's reach)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        d = rng.normal(size=3)
        d[2] = abs(d[2])
        p = d / np.linalg.norm(d) * rng.uniform(0.9, 1.2)
        if i % 2:
            ob = {"shape": "sphere", "size": [float(rng.uniform(0.03, 0.1))]}
        else:
            ob = {"shape": "box", "size": rng.uniform(0.05, 0.2, 3).tolist()}
        out.append({"name": f"ob{i}", **ob, "pose": {"position": p.tolist(), "orientation": [0, 0, 0, 1]}})
    return out


def like_for_like(gate, r, names, t, X) -> dict:
    """The gate as ``check`` calls it, on a fresh trajectory each call (a new small offset: nothing of the last
    call's margins is reused), against the naive loop on the gate's *own* geometry — its convex hulls, its
    pairs, its 1 cm margin on every request — one ``computeCollisions`` per point, one thread. The naive loop
    checks the points only; the gate also certifies the motion between them. The two take their rounds in turn."""
    rng = np.random.default_rng(0)
    geom = r.geom.copy()
    gdata = pin.GeometryData(geom)
    for req in gdata.collisionRequests:
        req.security_margin = gate.margin
    data = r.model.createData()
    offsets = iter(rng.uniform(-0.01, 0.01, (10_000, X.shape[1])))

    def fresh():
        return X + next(offsets)
    gate.check(names, t, fresh())

    def ours():
        gate.check(names, t, fresh())

    def naive():
        for q in r.to_q(names, fresh()):
            pin.computeCollisions(r.model, data, geom, gdata, q, False)
    ours_s, anchor = best_of_interleaved([ours, naive], repeat=5)
    return row(f"gate_600pt_{r.name}_same_hulls", ours_s, "naive per-point computeCollisions, the gate's hulls + margin",
               anchor, pairs=len(geom.collisionPairs), fresh_trajectory=True,
               target=5.0 if r.name == "panda" else 30.0)


def rows() -> list[dict]:
    host = PluginHost()
    host.load_entry_points()
    d = tempfile.mkdtemp(prefix="motiond-bench-")
    robots = RobotManager(host, Config.load(None, data_dir=d), Store(d))
    out = []
    for name, names in ARMS.items():
        gate = robots.gate(name)
        r = gate.robot
        t, X = gesture(r, names)
        X = X + HOME[name]
        rep = gate.check(names, t, X)
        ours = best_of(lambda: gate.check(names, t, X), repeat=5)
        # the naive anchor: the URDF's meshes, the same enabled pairs, one computeCollisions per point
        model, geom, _ = pin.buildModelsFromUrdf(str(r.urdf), package_dirs=[str(erd_share())], mimic=True)
        geom.addAllCollisionPairs()
        keep = {(r.geom.geometryObjects[cp.first].name, r.geom.geometryObjects[cp.second].name)
                for cp in r.geom.collisionPairs}
        for cp in list(geom.collisionPairs):
            if (geom.geometryObjects[cp.first].name, geom.geometryObjects[cp.second].name) not in keep:
                geom.removeCollisionPair(cp)
        data, gdata = model.createData(), pin.GeometryData(geom)
        Q = r.to_q(names, X)

        def naive():
            for q in Q:
                pin.computeCollisions(model, data, geom, gdata, q, False)
        anchor = best_of(naive, repeat=3)
        out.append(row(f"gate_600pt_{name}", ours, "naive per-point pin.computeCollisions (meshes)", anchor,
                       checked=rep["checked"], ok=rep["ok"], pairs=len(r.geom.collisionPairs),
                       between_points="guaranteed (margin 1 cm)", reem_s=4.2))
        out.append(like_for_like(gate, r, names, t, X))

    # the panda gesture against a 20-obstacle scene (spheres and boxes around the workspace, none hit)
    gate = robots.gate("panda")
    names = ARMS["panda"]
    t, X = gesture(gate.robot, names)
    scene = scene_of(20)
    rep = gate.check(names, t, X, obstacles=scene)
    with_scene = best_of(lambda: gate.check(names, t, X, obstacles=scene), repeat=5)
    bare = best_of(lambda: gate.check(names, t, X), repeat=5)
    out.append(row("gate_600pt_panda_20_obstacles", with_scene, "the same gate without a scene", bare,
                   ok=rep["ok"], obstacles=len(rep["obstacles"]), target_ms=3.0))

    # IK: warm-started along a 600-pose path, and cold starts on 200 random reachable poses
    from daemon.ik import matrix_to_quat_xyzw
    r = robots.get("panda")
    solver = robots.ik("panda", None)
    t, X = gesture(r, solver.joint_names)
    P, R = r.fk(r.to_q(solver.joint_names, X))
    O = matrix_to_quat_xyzw(R)
    seed = r.to_q(solver.joint_names, X[:1])[0]
    per_pose = best_of(lambda: solver.solve(P, O, seed), repeat=3) / len(P)
    out.append(row("ik_warm_600_poses_panda", per_pose, "target 20,000 poses/s", 1 / 20000,
                   poses_per_s=1 / per_pose))
    rng = np.random.default_rng(0)
    lo = np.array([r.by_name[n].lower for n in solver.joint_names])
    hi = np.array([r.by_name[n].upper for n in solver.joint_names])
    Xr = lo + (hi - lo) * rng.uniform(0.05, 0.95, (400, len(lo)))
    # reachable = the pose of a configuration free of self-collision (IK rejects the others)
    Xr = Xr[[solver._free(q) for q in r.to_q(solver.joint_names, Xr)]][:200]
    Pr, Rr = r.fk(r.to_q(solver.joint_names, Xr))
    import time
    t0 = time.perf_counter()
    _, ok, _, _ = solver.solve(Pr, matrix_to_quat_xyzw(Rr), None)
    cold = (time.perf_counter() - t0) / 200
    out.append(row("ik_cold_200_random_panda", cold, "no anchor (per pose, 30 restarts)", cold,
                   success_rate=float(ok.mean())))
    return out
