"""The scene: the world model every plan, check and execution is checked against.

Named static obstacles — ``box`` [x, y, z] full sides, ``sphere`` [r], ``cylinder``
[r, length] along local z, ``halfspace`` (the solid below local z = 0) and ``mesh``
(``vertices`` [[x, y, z], ...], tested as their convex hull) — each with a ``pose`` in
``frame``: ``"world"`` (default; the base frame of every robot) or a frame fixed to the
base of the obstacle's ``robot``. An obstacle with ``robot`` applies to that robot only.

The scene is persisted in the store, and every change bumps its ``version``, is
announced on ``<ns>/events`` (``scene_changed``), drawn in rerun, and re-checks the
remaining points of every running execution (the robot stops when they now collide).
Reports name the scene version and the obstacles they used.

Obstacles from the config file (``[[obstacles]]``) are always there too; they are not
part of the scene and cannot be removed over the wire.
"""

from __future__ import annotations

import copy
import threading

from .errors import BadRequest, Conflict, NotFound
from .safety import base_frame_placement, obstacle_geometry

MAX_OBSTACLES = 1000


class Scene:
    def __init__(self, store, robots):
        self.store, self.robots = store, robots
        self._lock = threading.Lock()
        self.version, self._obstacles = store.scene_load()
        self._pos = {o["name"]: i for i, o in enumerate(self._obstacles)}   # stored row order
        self.listeners: list = []          # f(version, changed names) after every change

    # ---- reading ----
    def get(self) -> dict:
        with self._lock:
            return {"version": self.version, "obstacles": copy.deepcopy(self._obstacles)}

    def for_robot(self, robot: str) -> tuple[int, list[dict]]:
        """The scene version and the obstacles that apply to ``robot`` (wire form, for the gate)."""
        with self._lock:
            obs = [o for o in self._obstacles if o.get("robot") in (None, robot)]
            return self.version, [{k: v for k, v in o.items() if k != "robot"} for o in obs]

    # ---- changing ----
    def validate(self, obstacles, field: str = "obstacles") -> list[dict]:
        """Each obstacle checked (shape, size, vertices, pose, frame, robot); returns plain copies."""
        if not isinstance(obstacles, list):
            raise BadRequest(f"{field}: expected a list of obstacles")
        out, names = [], set()
        for i, ob in enumerate(obstacles):
            f = f"{field}[{i}]"
            if not isinstance(ob, dict):
                raise BadRequest(f"{f}: expected an obstacle {{name, shape, size, pose}}")
            name = ob.get("name")
            if not isinstance(name, str) or not name:
                raise BadRequest(f"{f}.name: a scene obstacle needs a name")
            if name in names:
                raise BadRequest(f"{f}.name: {name!r} appears twice")
            names.add(name)
            robot = ob.get("robot")
            if robot is not None:
                robot_obj = self.robots.get(robot, f"{f}.robot")
            frame = ob.get("frame")
            if frame not in (None, "world"):
                if robot is None:
                    raise BadRequest(f"{f}.frame: a frame other than 'world' belongs to a robot; give robot too")
                base_frame_placement(robot_obj, frame, f"{f}.frame")
            obstacle_geometry(ob, i, None, field=f)          # shape, size, vertices, pose
            out.append(copy.deepcopy(ob))
        return out

    def set(self, obstacles: list) -> dict:
        new = self.validate(obstacles)
        with self._lock:
            changed = sorted({o["name"] for o in self._obstacles} | {o["name"] for o in new})
            self._obstacles = new
            reply = self._commit(changed, upsert=new, clear=True)
        return self._notify(reply)

    def add(self, obstacles: list, replace: bool = False) -> dict:
        new = self.validate(obstacles)
        with self._lock:
            have = {o["name"]: i for i, o in enumerate(self._obstacles)}
            clash = [o["name"] for o in new if o["name"] in have]
            if clash and not replace:
                raise Conflict(f"obstacles: {clash} already in the scene; remove them first, or send replace: true (motiond scene add --replace)")
            if len(self._obstacles) + len(new) - len(clash) > MAX_OBSTACLES:
                raise BadRequest(f"obstacles: the scene holds at most {MAX_OBSTACLES} obstacles")
            for o in new:
                if o["name"] in have:
                    self._obstacles[have[o["name"]]] = o
                else:
                    self._obstacles.append(o)
            reply = self._commit([o["name"] for o in new], upsert=new)
        return self._notify(reply)

    def remove(self, names: list) -> dict:
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise BadRequest("names: expected a list of obstacle names")
        with self._lock:
            have = {o["name"] for o in self._obstacles}
            missing = [n for n in names if n not in have]
            if missing:
                raise NotFound(f"names: no obstacle(s) {missing} in the scene; it holds {sorted(have)}")
            self._obstacles = [o for o in self._obstacles if o["name"] not in set(names)]
            reply = self._commit(list(names), delete=list(names))
        return self._notify(reply)

    def _commit(self, changed: list[str], upsert: list = (), delete: list = (), clear: bool = False) -> dict:
        """Persist what changed (only that: one row per obstacle) and bump the version (the caller holds the
        lock)."""
        if clear:
            self._pos = {}
        for n in delete:
            self._pos.pop(n, None)
        rows = []
        for o in upsert:
            if o["name"] not in self._pos:
                self._pos[o["name"]] = max(self._pos.values(), default=-1) + 1
            rows.append((self._pos[o["name"]], o))
        self.store.scene_write(self.version + 1, rows, list(delete), clear=clear)
        self.version += 1
        return {"version": self.version, "obstacles": [o["name"] for o in self._obstacles], "changed": changed}

    def _notify(self, reply: dict) -> dict:
        """Listeners (events, rerun, running executions) run once the lock is released, before the reply."""
        for f in list(self.listeners):
            f(reply["version"], reply["changed"])
        return reply
