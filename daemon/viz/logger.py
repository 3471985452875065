"""The logger: the only module that imports rerun. It writes what the preparer made to the recording."""

from __future__ import annotations

import numpy as np



class Logger:
    """Child side: one RecordingStream; each frame kind is one method."""

    def __init__(self, opts: dict):
        import rerun as rr
        self.rr = rr
        self.rec = rr.RecordingStream("motiond", recording_id=f"motiond-{opts['name']}")
        if opts["mode"] == "save":
            self.rec.save(opts["path"])
        elif opts["mode"] == "serve":
            self.rec.serve_grpc(grpc_port=opts["port"])
        elif opts["mode"] == "connect":
            self.rec.connect_grpc(opts["url"])
        self.trees: dict = {}
        self.shapes: set = set()          # entity paths of logged shapes (what a clear clears)
        self.recognitions: dict = {}      # recognitions logged per model: the step on the recognition timeline

    def robot(self, m):
        tree = self.rr.urdf.UrdfTree.from_file_path(m["urdf"], entity_path_prefix="robots",
                                                    frame_prefix=f"{m['name']}/")
        (tree.log_to_recording if hasattr(tree, "log_to_recording") else tree.log_urdf_to_recording)(self.rec)
        self.trees[m["name"]] = tree

    def animate(self, m):
        rr, tree = self.rr, self.trees.get(m["robot"])
        if tree is None:
            return
        t = np.asarray(m["t"], float)
        index = (rr.TimeColumn(m["timeline"], timestamp=t) if m["timeline"] == "wall_time"
                 else rr.TimeColumn(m["timeline"], duration=t))
        for joint in tree.joints():
            values = m["joints"].get(joint.name)
            if joint.joint_type == "fixed" or values is None:
                continue
            self.rec.send_columns(f"robots/{m['robot']}/joints/{joint.name}", indexes=[index],
                                  columns=joint.compute_transform_columns(np.asarray(values, float).tolist(), clamp=False))

    def curves(self, m):
        rr = self.rr
        X = np.asarray(m["X"], float)
        for j, n in enumerate(m["names"]):
            self.rec.send_columns(f"{m['prefix']}/joints/{n}", indexes=[rr.TimeColumn(m["timeline"], duration=m["t"])],
                                  columns=rr.Scalars.columns(scalars=X[:, j]))

    def strip(self, m):
        self.rec.log(m["path"], self.rr.LineStrips3D([np.asarray(m["points"], float)]), static=True)

    def points(self, m):
        self.rec.log(m["path"], self.rr.Points3D(np.asarray(m["points"], float), labels=m["labels"], radii=0.02,
                                                 colors=[255, 0, 0]), static=True)

    def mesh(self, m):
        rr = self.rr
        self.rec.log(m["path"], rr.Transform3D(translation=m["translation"], mat3x3=m["rotation"],
                                               scale=m["scale"]), static=True)
        self.rec.log(m["path"], rr.Asset3D(path=m["mesh"], albedo_factor=[255, 40, 40, 200]), static=True)

    def shape(self, m):
        """A box, sphere, cylinder, halfspace (a 4 m square below local z = 0) or convex mesh, posed."""
        rr, kind, size = self.rr, m["shape"], m["size"]
        self.rec.log(m["path"], rr.Transform3D(translation=m["translation"], mat3x3=m["rotation"]), static=True)
        color = m.get("color", [255, 40, 40, 200])
        if kind == "box":
            arch = rr.Boxes3D(sizes=[size], colors=[color], fill_mode="solid")
        elif kind == "sphere":
            arch = rr.Ellipsoids3D(radii=[size[0]], colors=[color], fill_mode="solid")
        elif kind == "cylinder":
            arch = rr.Cylinders3D(radii=[size[0]], lengths=[size[1]], colors=[color], fill_mode="solid")
        elif kind == "halfspace":
            arch = rr.Boxes3D(sizes=[[4.0, 4.0, 0.002]], centers=[[0, 0, -0.001]], colors=[color], fill_mode="solid")
        else:
            from scipy.spatial import ConvexHull
            V = np.asarray(m["vertices"], float)
            arch = rr.Mesh3D(vertex_positions=V, triangle_indices=ConvexHull(V).simplices, albedo_factor=color)
        self.rec.log(m["path"], arch, static=True)
        self.shapes.add(m["path"])

    def clear(self, m):
        """Clear every shape logged under ``path`` — each entity flat (rerun deprecated recursive clears)."""
        prefix = m["path"].rstrip("/") + "/"
        for path in sorted(p for p in self.shapes if p == m["path"] or p.startswith(prefix)):
            self.rec.log(path, self.rr.Clear(recursive=False), static=True)
            self.shapes.discard(path)

    def text(self, m):
        rr = self.rr
        if m.get("timeline"):
            self.rec.set_time(m["timeline"], duration=m["time"])
            self.rec.log(m["path"], rr.TextLog(m["text"], level=m.get("level", "INFO")))
        else:
            self.rec.log(m["path"], rr.TextLog(m["text"]), static=True)

    def limits(self, m):
        rr = self.rr
        self.rec.log(m["path"], rr.SeriesPoints(colors=[255, 0, 0], markers="cross", names=m["name"]), static=True)
        self.rec.send_columns(m["path"], indexes=[rr.TimeColumn("plan_time", duration=m["t"])],
                              columns=rr.Scalars.columns(scalars=np.asarray(m["values"], float)))
        for time, why in zip(m["t"], m["why"]):
            self.rec.set_time("plan_time", duration=float(time))
            self.rec.log(f"{m['path']}/why", rr.TextLog(why, level="WARN"))

    def model(self, m):
        rr, prefix = self.rr, m["prefix"]
        for path, values in m["series"].items():
            self.rec.send_columns(f"{prefix}/{path}", indexes=[rr.TimeColumn("model_time", duration=m["t"])],
                                  columns=rr.Scalars.columns(scalars=np.asarray(values, float)))
        for path, values in m["bars"].items():
            self.rec.log(f"{prefix}/{path}", rr.BarChart(np.asarray(values, float)), static=True)
        for path, text in m["text"].items():
            self.rec.log(f"{prefix}/{path}", rr.TextDocument(text), static=True)

    def refine(self, m):
        rr = self.rr
        R = np.asarray(m["returns"], float)
        self.rec.send_columns(f"refine/{m['session']}/return", indexes=[rr.TimeColumn("episode", sequence=np.arange(len(R)))],
                              columns=rr.Scalars.columns(scalars=R))

    def recognition(self, m):
        rr = self.rr
        step = self.recognitions.get(m["model"], 0)
        self.recognitions[m["model"]] = step + 1
        prefix = f"recognitions/{m['model']}"
        order = np.argsort(np.nan_to_num(m["distances"], nan=np.inf))
        text = (f"{m['label']} ({m['method']}, from {100 * m['fraction']:.0f} % of the movement); distances: "
                + ", ".join(f"{m['labels'][i]} {m['distances'][i]:.3g}" for i in order[:10]))
        if m.get("goal") is not None:
            text += "; goal " + ", ".join(f"{g:.3g} ± {s:.2g}" for g, s in zip(m["goal"], m["goal_std"]))
        self.rec.set_time("recognition", sequence=step)
        self.rec.log(f"{prefix}/distances", rr.BarChart(np.nan_to_num(np.asarray(m["distances"], float))))
        self.rec.log(f"{prefix}/verdict", rr.TextLog(text))
        self.rec.reset_time()             # the next frames set their own timelines

    def execution(self, m):
        rr = self.rr
        self.rec.set_time("wall_time", timestamp=m["time"])
        self.rec.log(f"executions/{m['execution']}/index", rr.Scalars(m["index"]))
        self.rec.log(f"executions/{m['execution']}/state", rr.TextLog(m["state"]))

