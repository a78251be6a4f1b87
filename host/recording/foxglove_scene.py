"""The team and the object on Foxglove's well-known schemas, so that its 3-D panel draws them.

Two channels are added to a session recording next to the session's own (docs/recording.md):

- ``/tf`` — ``foxglove.FrameTransforms``: one transform ``world → <body>`` per MuJoCo body
  (each arm's base, links 1–7 and pad, the object);
- ``/scene`` — ``foxglove.SceneUpdate``: one entity per arm (its geoms as cylinders, spheres
  and cubes), one for the object and one for the table, in frame ``world``.

Both are JSON messages with JSON schemas named as Foxglove names them, written from the team's
current MuJoCo state whenever the session records ``/robots/state`` (decimated to
``tf_hz`` / ``scene_hz`` of session time). :class:`SceneRecorder` wraps a
:class:`~host.recording.recorder.Recorder` to do that without the session knowing about it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

TF_CHANNEL = "/tf"
SCENE_CHANNEL = "/scene"
WORLD = "world"

_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"},
                                          "nsec": {"type": "integer"}}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_SHAPE = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR}}
_CYLINDER = {"type": "object", "properties": {
    "pose": _POSE, "size": _VEC3, "bottom_scale": {"type": "number"},
    "top_scale": {"type": "number"}, "color": _COLOR}}

FRAME_TRANSFORMS_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransforms",
    "description": "A set of transforms between frames",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": {
        "type": "object", "title": "foxglove.FrameTransform",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3,
                       "rotation": _QUAT}}}},
}

SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate",
    "description": "Entities to add or replace in a 3-D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {
            "type": "object", "title": "foxglove.SceneEntity",
            "properties": {
                "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": _TIME, "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object"}},
                "cubes": {"type": "array", "items": _SHAPE},
                "spheres": {"type": "array", "items": _SHAPE},
                "cylinders": {"type": "array", "items": _CYLINDER},
                "arrows": {"type": "array", "items": {"type": "object"}},
                "lines": {"type": "array", "items": {"type": "object"}},
                "triangles": {"type": "array", "items": {"type": "object"}},
                "texts": {"type": "array", "items": {"type": "object"}},
                "models": {"type": "array", "items": {"type": "object"}},
            }}},
    },
}


def stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def _quat_wxyz(q: Any) -> dict[str, float]:
    return {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])}


def _vec(p: Any) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


class MujocoScene:
    """Foxglove messages of a MuJoCo model's current state (``model``, ``data``)."""

    def __init__(self, model: Any, data: Any) -> None:
        import mujoco

        self.model, self.data = model, data
        self._mj = mujoco
        self.bodies = [(i, model.body(i).name or f"body{i}") for i in range(1, model.nbody)]
        # entity of a body: "r0" for r0_*, else the body's own name
        self.entity_of = {i: (name.split("_", 1)[0] if "_" in name else name)
                          for i, name in self.bodies}
        self.entity_of[0] = "table"

    def frame_transforms(self, ns: int) -> dict[str, Any]:
        d = self.data
        ts = stamp(ns)
        return {"transforms": [
            {"timestamp": ts, "parent_frame_id": WORLD, "child_frame_id": name,
             "translation": _vec(d.xpos[i]), "rotation": _quat_wxyz(d.xquat[i])}
            for i, name in self.bodies]}

    def scene_update(self, ns: int) -> dict[str, Any]:
        m, d, mj = self.model, self.data, self._mj
        T = mj.mjtGeom
        ents: dict[str, dict[str, Any]] = {}
        q = np.zeros(4)
        for g in range(m.ngeom):
            kind = int(m.geom_type[g])
            if kind == int(T.mjGEOM_PLANE):
                continue
            ent = ents.setdefault(self.entity_of.get(int(m.geom_bodyid[g]), "world"), {
                "cubes": [], "spheres": [], "cylinders": []})
            mj.mju_mat2Quat(q, d.geom_xmat[g])
            pose = {"position": _vec(d.geom_xpos[g]), "orientation": _quat_wxyz(q)}
            r, g_, b, a = (float(x) for x in m.geom_rgba[g])
            color = {"r": r, "g": g_, "b": b, "a": a if a > 0 else 1.0}
            s = m.geom_size[g]
            if kind == int(T.mjGEOM_BOX):
                ent["cubes"].append({"pose": pose, "size": _vec(2 * s), "color": color})
            elif kind == int(T.mjGEOM_SPHERE):
                ent["spheres"].append({"pose": pose, "size": _vec([2 * s[0]] * 3),
                                       "color": color})
            elif kind in (int(T.mjGEOM_CAPSULE), int(T.mjGEOM_CYLINDER)):
                length = 2 * s[1] + (2 * s[0] if kind == int(T.mjGEOM_CAPSULE) else 0.0)
                ent["cylinders"].append({"pose": pose, "size": _vec([2 * s[0], 2 * s[0],
                                                                     length]),
                                         "bottom_scale": 1.0, "top_scale": 1.0,
                                         "color": color})
        ts = stamp(ns)
        return {"deletions": [], "entities": [
            {"timestamp": ts, "frame_id": WORLD, "id": name, "lifetime": {"sec": 0, "nsec": 0},
             "frame_locked": False, "metadata": [], "arrows": [], "lines": [],
             "triangles": [], "texts": [], "models": [], **shapes}
            for name, shapes in sorted(ents.items())]}


class SceneRecorder:
    """A Recorder that also writes ``/tf`` and ``/scene`` (module docstring) from ``team``'s
    MuJoCo state each time ``/robots/state`` is written; everything else is the Recorder's."""

    def __init__(self, recorder: Any, team: Any, *, tf_hz: float = 50.0,
                 scene_hz: float = 10.0) -> None:
        self._rec = recorder
        model, data = getattr(team, "model", None), getattr(team, "data", None)
        self._scene = MujocoScene(model, data) if model is not None else None
        self._tf_dt, self._scene_dt = 1.0 / tf_hz, 1.0 / scene_hz
        self._next_tf = self._next_scene = -math.inf
        if self._scene is not None:
            recorder.register(TF_CHANNEL, FRAME_TRANSFORMS_SCHEMA,
                              schema_name="foxglove.FrameTransforms")
            recorder.register(SCENE_CHANNEL, SCENE_UPDATE_SCHEMA,
                              schema_name="foxglove.SceneUpdate")

    def write(self, channel: str, t: float, message: Any) -> None:
        self._rec.write(channel, t, message)
        if channel == "/robots/state" and self._scene is not None:
            ns = self._rec.time_origin_ns + int(round(t * 1e9))
            if t >= self._next_tf:
                self._next_tf = t + self._tf_dt * 0.999
                self._rec.write_json(TF_CHANNEL, t, self._scene.frame_transforms(ns))
            if t >= self._next_scene:
                self._next_scene = t + self._scene_dt * 0.999
                self._rec.write_json(SCENE_CHANNEL, t, self._scene.scene_update(ns))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rec, name)

    def __enter__(self) -> SceneRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self._rec.close()
