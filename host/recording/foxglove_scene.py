"""The team and the object on Foxglove's well-known schemas, so that its 3-D panel draws them.

Two channels are added to a session recording next to the session's own (docs/recording.md):

- ``/tf`` — ``foxglove.FrameTransforms``: one transform ``world → <body>`` per MuJoCo body
  (each arm's base, links 1–7 and pad, the object);
- ``/scene`` — ``foxglove.SceneUpdate``: one entity per arm (its geoms as cylinders, spheres
  and cubes), one for the object and one for the table, in frame ``world``.

Both are JSON messages with JSON schemas named as Foxglove names them, written from the team's
current MuJoCo state whenever the session records ``/robots/state`` (decimated to ``tf_hz``,
50 Hz, and ``scene_hz``, 10 Hz, of session time). :class:`SceneRecorder` wraps a recorder to do
that without the session knowing about it: the session loop only copies the poses, and the
recorder process (``host.recording.process``) turns them into messages.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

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

FRAME_TRANSFORMS_SCHEMA: dict[str, object] = {
    "title": "foxglove.FrameTransforms",
    "description": "A set of transforms between frames",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": {
        "type": "object", "title": "foxglove.FrameTransform",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3,
                       "rotation": _QUAT}}}},
}

SCENE_UPDATE_SCHEMA: dict[str, object] = {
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


def _quat_wxyz(q: Sequence[float] | np.ndarray) -> dict[str, float]:
    return {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])}


def _vec(p: Sequence[float] | np.ndarray) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


@dataclass(frozen=True)
class SceneLayout:
    """What of a MuJoCo model the scene needs, read once (plain data: it crosses to the
    recorder process): the bodies and their entities, and each drawn geom's shape."""

    bodies: tuple[tuple[int, str], ...]  # (body id, name), the world left out
    geoms: tuple[tuple[int, str, str, tuple[float, ...], dict[str, float]], ...]
    # (geom id, entity, kind "cube" | "sphere" | "cylinder", size [m] (x, y, z), colour)

    @classmethod
    def from_model(cls, model: Any) -> SceneLayout:
        import mujoco  # deferred: only a MuJoCo team has a scene

        T = mujoco.mjtGeom
        bodies = tuple((i, model.body(i).name or f"body{i}") for i in range(1, model.nbody))
        # entity of a body: "r0" for r0_*, else the body's own name
        entity_of = {i: (name.split("_", 1)[0] if "_" in name else name) for i, name in bodies}
        entity_of[0] = "table"
        geoms = []
        for g in range(model.ngeom):
            kind = int(model.geom_type[g])
            sz = [float(x) for x in model.geom_size[g]]
            if kind == int(T.mjGEOM_BOX):
                shape, size = "cube", (2 * sz[0], 2 * sz[1], 2 * sz[2])
            elif kind == int(T.mjGEOM_SPHERE):
                shape, size = "sphere", (2 * sz[0],) * 3
            elif kind in (int(T.mjGEOM_CAPSULE), int(T.mjGEOM_CYLINDER)):
                length = 2 * sz[1] + (2 * sz[0] if kind == int(T.mjGEOM_CAPSULE) else 0.0)
                shape, size = "cylinder", (2 * sz[0], 2 * sz[0], length)
            else:  # planes (the floor) and meshes are not drawn
                continue
            r, gr, b, al = (float(x) for x in model.geom_rgba[g])
            geoms.append((g, entity_of.get(int(model.geom_bodyid[g]), "world"), shape, size,
                          {"r": r, "g": gr, "b": b, "a": al if al > 0 else 1.0}))
        return cls(bodies=bodies, geoms=tuple(geoms))


def frame_transforms(layout: SceneLayout, xpos: np.ndarray, xquat: np.ndarray,
                     ns: int) -> dict[str, object]:
    """``/tf``: world → body for every body; ``xpos`` (nbody, 3) [m], ``xquat`` (nbody, 4)."""
    ts = stamp(ns)
    return {"transforms": [
        {"timestamp": ts, "parent_frame_id": WORLD, "child_frame_id": name,
         "translation": _vec(xpos[i]), "rotation": _quat_wxyz(xquat[i])}
        for i, name in layout.bodies]}


def scene_update(layout: SceneLayout, geom_xpos: np.ndarray, geom_xquat: np.ndarray,
                 ns: int) -> dict[str, object]:
    """``/scene``: one entity per arm, the object and the table; ``geom_xpos`` (ngeom, 3) [m],
    ``geom_xquat`` (ngeom, 4) wxyz."""
    ents: dict[str, dict[str, list[dict[str, object]]]] = {}
    for g, ent_name, shape, size, color in layout.geoms:
        ent = ents.setdefault(ent_name, {"cubes": [], "spheres": [], "cylinders": []})
        pose = {"position": _vec(geom_xpos[g]), "orientation": _quat_wxyz(geom_xquat[g])}
        item: dict[str, object] = {"pose": pose, "size": _vec(size), "color": color}
        if shape == "cylinder":
            item.update(bottom_scale=1.0, top_scale=1.0)
        ent[shape + "s"].append(item)
    ts = stamp(ns)
    return {"deletions": [], "entities": [
        {"timestamp": ts, "frame_id": WORLD, "id": name, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": False, "metadata": [], "arrows": [], "lines": [],
         "triangles": [], "texts": [], "models": [], **shapes}
        for name, shapes in sorted(ents.items())]}


def geom_quats(geom_xmat: np.ndarray) -> np.ndarray:
    """Unit quaternions wxyz (ngeom, 4) of row-major rotation matrices (ngeom, 9)."""
    import mujoco  # deferred: only a MuJoCo team has a scene

    out = np.empty((geom_xmat.shape[0], 4))
    for g in range(geom_xmat.shape[0]):
        mujoco.mju_mat2Quat(out[g], geom_xmat[g])
    return out


@dataclass(frozen=True)
class SceneFrame:
    """One sample of the scene's moving parts (copied off the MuJoCo data): what the
    recorder process turns into ``/tf`` and, with the geoms, ``/scene``."""

    t: float  # session time [s]
    ns: int  # its log time [ns]
    xpos: np.ndarray  # (nbody, 3)
    xquat: np.ndarray  # (nbody, 4)
    geom_xpos: np.ndarray | None = None  # (ngeom, 3), with a /scene update
    geom_xmat: np.ndarray | None = None  # (ngeom, 9)


class SceneSink(Protocol):
    """What the scene is encoded on (a Recorder): its channels' declaration and JSON
    messages."""

    def register(self, channel: str, schema: Mapping[str, object] | None = None,
                 example: object = None, schema_name: str | None = None) -> None: ...

    def write_json(self, channel: str, t: float, message: dict[str, object]) -> None: ...


def write_scene_frame(rec: SceneSink, layout: SceneLayout, f: SceneFrame) -> None:
    """Write ``f`` as ``/tf`` (and ``/scene``) on ``rec`` (a Recorder): the encoding."""
    rec.write_json(TF_CHANNEL, f.t, frame_transforms(layout, f.xpos, f.xquat, f.ns))
    if f.geom_xpos is not None and f.geom_xmat is not None:
        rec.write_json(SCENE_CHANNEL, f.t, scene_update(layout, f.geom_xpos,
                                                        geom_quats(f.geom_xmat), f.ns))


def register_scene(rec: SceneSink) -> None:
    """Declare ``/tf`` and ``/scene`` on ``rec`` with Foxglove's schema names."""
    rec.register(TF_CHANNEL, FRAME_TRANSFORMS_SCHEMA, schema_name="foxglove.FrameTransforms")
    rec.register(SCENE_CHANNEL, SCENE_UPDATE_SCHEMA, schema_name="foxglove.SceneUpdate")


class SceneRecorder:
    """A recorder that also writes ``/tf`` and ``/scene`` (module docstring) from ``team``'s
    MuJoCo state each time ``/robots/state`` is written; everything else is the recorder's.

    The loop only copies the bodies' and geoms' poses (:class:`SceneFrame`); a recorder with
    ``write_scene`` (``host.recording.process.RecorderProcess``) encodes them in its own
    process, any other here.
    """

    def __init__(self, recorder: Any, team: Any, *, tf_hz: float = 50.0,
                 scene_hz: float = 10.0) -> None:
        self._rec = recorder
        model, data = getattr(team, "model", None), getattr(team, "data", None)
        self._data = data
        self._layout = SceneLayout.from_model(model) if model is not None else None
        self._tf_dt, self._scene_dt = 1.0 / tf_hz, 1.0 / scene_hz
        self._next_tf = self._next_scene = -math.inf
        self._remote = hasattr(recorder, "write_scene")
        if self._layout is not None:
            if self._remote:
                recorder.scene_layout(self._layout)
            else:
                register_scene(recorder)

    def write(self, channel: str, t: float, message: object) -> None:
        self._rec.write(channel, t, message)
        d = self._data
        if (channel == "/robots/state" and self._layout is not None and d is not None
                and t >= self._next_tf):
            self._next_tf = t + self._tf_dt * 0.999
            with_geoms = t >= self._next_scene
            if with_geoms:
                self._next_scene = t + self._scene_dt * 0.999
            f = SceneFrame(t=t, ns=self._rec.time_origin_ns + int(round(t * 1e9)),
                           xpos=d.xpos.copy(), xquat=d.xquat.copy(),
                           geom_xpos=d.geom_xpos.copy() if with_geoms else None,
                           geom_xmat=d.geom_xmat.copy() if with_geoms else None)
            if self._remote:
                self._rec.write_scene(f)
            else:
                write_scene_frame(self._rec, self._layout, f)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rec, name)

    def __enter__(self) -> SceneRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self._rec.close()
