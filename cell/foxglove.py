"""Foxglove message builders (JSON encoding) and their JSON schemas.

Only the fields the cell writes are built; the schemas follow the
foxglove/schemas JSON-schema definitions so Foxglove Studio renders the
channels natively (images, 3-D lines in the plane, transforms, logs).
"""
from __future__ import annotations

import base64
import json

import numpy as np
from scipy.spatial.transform import Rotation

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}

SCHEMAS: dict[str, dict] = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "data": {"type": "string", "contentEncoding": "base64"},
                       "format": {"type": "string"}},
    },
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform", "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3, "rotation": _QUAT},
    },
    "foxglove.Log": {
        "title": "foxglove.Log", "type": "object",
        "properties": {"timestamp": _TIME, "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
                       "message": {"type": "string"}, "name": {"type": "string"},
                       "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}},
    },
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate", "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": {"type": "object"}},
            "entities": {"type": "array", "items": {
                "type": "object",
                "properties": {
                    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                    "lifetime": _TIME, "frame_locked": {"type": "boolean"},
                    "metadata": {"type": "array", "items": {"type": "object"}},
                    "lines": {"type": "array", "items": {
                        "type": "object",
                        "properties": {"type": {"type": "integer", "enum": [0, 1, 2]}, "pose": _POSE,
                                       "thickness": {"type": "number"},
                                       "scale_invariant": {"type": "boolean"},
                                       "points": {"type": "array", "items": _VEC3},
                                       "color": _COLOR,
                                       "colors": {"type": "array", "items": _COLOR},
                                       "indices": {"type": "array", "items": {"type": "integer"}}}}},
                }}},
        },
    },
}

LOG_LEVEL = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name]).encode()


def stamp(t: float) -> dict:
    t = max(0.0, float(t))
    sec = int(t)
    return {"sec": sec, "nsec": int(round((t - sec) * 1e9)) % 1_000_000_000}


def compressed_image(t: float, data: bytes, fmt: str, frame_id: str = "camera") -> dict:
    return {"timestamp": stamp(t), "frame_id": frame_id, "data": base64.b64encode(data).decode(),
            "format": fmt}


def frame_transform(t: float, parent: str, child: str, T) -> dict:
    T = np.asarray(T, dtype=float)
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
    return {"timestamp": stamp(t), "parent_frame_id": parent, "child_frame_id": child,
            "translation": dict(zip("xyz", map(float, T[:3, 3]))),
            "rotation": dict(zip("xyzw", map(float, q)))}


def log(t: float, level: str, message: str, name: str = "dlo-cell") -> dict:
    return {"timestamp": stamp(t), "level": LOG_LEVEL[level], "message": message, "name": name,
            "file": "", "line": 0}


def line_entity(t: float, ident: str, xy, rgba, frame_id: str = "plane", thickness: float = 0.004) -> dict:
    """A line strip of plane points (x, y) drawn in the plane frame (z = 0)."""
    pts = [{"x": float(x), "y": float(y), "z": 0.0} for x, y in np.asarray(xy, dtype=float)[:, :2]]
    return {
        "timestamp": stamp(t), "frame_id": frame_id, "id": ident, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": True, "metadata": [],
        "lines": [{"type": 0, "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                       "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                   "thickness": thickness, "scale_invariant": False, "points": pts,
                   "color": dict(zip("rgba", map(float, rgba))), "colors": [], "indices": []}],
    }


def scene_update(entities: list[dict]) -> dict:
    return {"deletions": [], "entities": entities}
