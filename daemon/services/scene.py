"""The scene: its obstacles got, set, added to and removed from."""

from __future__ import annotations

from .base import ServiceBase

class SceneServices(ServiceBase):
    def scene_get(self, msg):
        return self.d.scene.get()

    def scene_set(self, msg):
        return self.d.scene.set(msg["obstacles"])

    def scene_add(self, msg):
        return self.d.scene.add(msg["obstacles"], replace=bool(msg.get("replace", False)))

    def scene_remove(self, msg):
        return self.d.scene.remove(msg["names"])
