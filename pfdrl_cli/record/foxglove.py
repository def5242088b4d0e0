"""`/foxglove/scene`: the world of one slot as a `foxglove.SceneUpdate` (JSON encoding).

The JSON schema registered with the channel is the published foxglove.SceneUpdate schema
(github.com/foxglove/schemas, schemas/jsonschema/SceneUpdate.json) restricted to the members
pfdrl emits (entities with cubes, spheres, cylinders, lines and texts; deletions); the field names,
titles and nesting are the published ones, so Foxglove's 3D panel renders the messages.

Frame `world`: x, y in metres on the area [0, L]^2, z up. UAVs are cubes at altitude H, users
spheres on the ground coloured by their serving UAV (grey when unserved), obstacles cylinders,
association a LINE_LIST from each UAV to its users.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import orjson

from pfdrl_cli.sim.scenario import Scenario

SCHEMA_NAME = "foxglove.SceneUpdate"
FRAME_ID = "world"

# one colour per UAV index (cycled), RGBA in [0, 1]
PALETTE = [
    (0.12, 0.47, 0.71),
    (1.0, 0.5, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.4, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.5, 0.5, 0.5),
]
UNSERVED = (0.6, 0.6, 0.6)


def _obj(title: str, props: dict[str, Any], description: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {"title": title, "type": "object", "properties": props}
    if description:
        out["description"] = description
    return out


def _num(desc: str) -> dict[str, Any]:
    return {"type": "number", "description": desc}


def _array(items: dict[str, Any], desc: str) -> dict[str, Any]:
    return {"type": "array", "items": items, "description": desc}


def scene_update_jsonschema() -> dict[str, Any]:
    time = {
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
    }
    duration = {
        "type": "object",
        "title": "duration",
        "properties": {
            "sec": {"type": "integer"},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
    }
    vec3 = _obj("foxglove.Vector3", {k: _num(f"{k} coordinate length") for k in "xyz"})
    point3 = _obj("foxglove.Point3", {k: _num(f"{k} coordinate position") for k in "xyz"})
    quat = _obj("foxglove.Quaternion", {k: _num(f"{k} value") for k in "xyzw"})
    pose = _obj("foxglove.Pose", {"position": vec3, "orientation": quat})
    color = _obj("foxglove.Color", {k: _num(f"{k} value between 0 and 1") for k in "rgba"})
    cube = _obj("foxglove.CubePrimitive", {"pose": pose, "size": vec3, "color": color})
    sphere = _obj("foxglove.SpherePrimitive", {"pose": pose, "size": vec3, "color": color})
    cylinder = _obj(
        "foxglove.CylinderPrimitive",
        {"pose": pose, "size": vec3, "bottom_scale": _num("0-1"), "top_scale": _num("0-1"), "color": color},
    )
    line_type = {
        "title": "foxglove.LineType",
        "oneOf": [
            {"title": "LINE_STRIP", "const": 0},
            {"title": "LINE_LOOP", "const": 1},
            {"title": "LINE_LIST", "const": 2},
        ],
    }
    line = _obj(
        "foxglove.LinePrimitive",
        {
            "type": line_type,
            "pose": pose,
            "thickness": _num("Line thickness"),
            "scale_invariant": {"type": "boolean"},
            "points": _array(point3, "Points along the line"),
            "color": color,
            "colors": _array(color, "Per-point colors"),
            "indices": _array({"type": "integer", "minimum": 0}, "Indices into points"),
        },
    )
    text = _obj(
        "foxglove.TextPrimitive",
        {
            "pose": pose,
            "billboard": {"type": "boolean"},
            "font_size": _num("Font size"),
            "scale_invariant": {"type": "boolean"},
            "color": color,
            "text": {"type": "string"},
        },
    )
    kv = _obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})
    entity = _obj(
        "foxglove.SceneEntity",
        {
            "timestamp": time,
            "frame_id": {"type": "string"},
            "id": {"type": "string"},
            "lifetime": duration,
            "frame_locked": {"type": "boolean"},
            "metadata": _array(kv, "metadata"),
            "cubes": _array(cube, "Cube primitives"),
            "spheres": _array(sphere, "Sphere primitives"),
            "cylinders": _array(cylinder, "Cylinder primitives"),
            "lines": _array(line, "Line primitives"),
            "texts": _array(text, "Text primitives"),
        },
    )
    deletion_type = {
        "title": "foxglove.SceneEntityDeletionType",
        "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}],
    }
    deletion = _obj(
        "foxglove.SceneEntityDeletion", {"timestamp": time, "type": deletion_type, "id": {"type": "string"}}
    )
    schema = _obj(
        "foxglove.SceneUpdate",
        {
            "deletions": _array(deletion, "Scene entities to delete"),
            "entities": _array(entity, "Scene entities to add or replace"),
        },
        "An update to the entities displayed in a 3D scene",
    )
    schema["$comment"] = "Subset of https://github.com/foxglove/schemas schemas/jsonschema/SceneUpdate.json"
    return schema


def schema_bytes() -> bytes:
    return orjson.dumps(scene_update_jsonschema(), option=orjson.OPT_SORT_KEYS)


def _pose(x: float, y: float, z: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def scene_message(
    sc: Scenario,
    log_time_ns: int,
    uav_xy: np.ndarray,
    user_xy: np.ndarray,
    served: np.ndarray,
    episode: int,
    t: int,
) -> bytes:
    """One SceneUpdate for one slot: uav_xy [N, 2], user_xy [M, 2] metres, served [M]."""
    stamp = {"sec": log_time_ns // 1_000_000_000, "nsec": log_time_ns % 1_000_000_000}
    H = sc.altitude_m
    uavs = uav_xy.tolist()
    users = user_xy.tolist()
    srv = served.tolist()
    cubes = [
        {
            "pose": _pose(x, y, H),
            "size": {"x": 6.0, "y": 6.0, "z": 2.0},
            "color": _color(PALETTE[n % len(PALETTE)]),
        }
        for n, (x, y) in enumerate(uavs)
    ]
    spheres = [
        {
            "pose": _pose(x, y, 1.0),
            "size": {"x": 3.0, "y": 3.0, "z": 3.0},
            "color": _color(PALETTE[s % len(PALETTE)] if s >= 0 else UNSERVED),
        }
        for (x, y), s in zip(users, srv, strict=True)
    ]
    points: list[dict[str, float]] = []
    colors: list[dict[str, float]] = []
    for (x, y), s in zip(users, srv, strict=True):
        if s >= 0:
            ux, uy = uavs[s]
            c = _color(PALETTE[s % len(PALETTE)], 0.6)
            points += [{"x": ux, "y": uy, "z": H}, {"x": x, "y": y, "z": 1.0}]
            colors += [c, c]
    cylinders = [
        {
            "pose": _pose(x, y, H / 2.0),
            "size": {"x": 2 * r, "y": 2 * r, "z": H},
            "bottom_scale": 1.0,
            "top_scale": 1.0,
            "color": _color((0.35, 0.3, 0.25), 0.8),
        }
        for x, y, r in sc.obstacles
    ]
    L = sc.area_m
    border = {
        "type": 1,
        "pose": _pose(0.0, 0.0, 0.0),
        "thickness": 0.5,
        "scale_invariant": False,
        "points": [
            {"x": 0.0, "y": 0.0, "z": 0.0},
            {"x": L, "y": 0.0, "z": 0.0},
            {"x": L, "y": L, "z": 0.0},
            {"x": 0.0, "y": L, "z": 0.0},
        ],
        "color": _color((0.2, 0.2, 0.2)),
    }
    lines = [border]
    if points:
        lines.append(
            {
                "type": 2,
                "pose": _pose(0.0, 0.0, 0.0),
                "thickness": 0.3,
                "scale_invariant": False,
                "points": points,
                "colors": colors,
            }
        )
    entity = {
        "timestamp": stamp,
        "frame_id": FRAME_ID,
        "id": "world",
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [{"key": "episode", "value": str(episode)}, {"key": "t", "value": str(t)}],
        "cubes": cubes,
        "spheres": spheres,
        "cylinders": cylinders,
        "lines": lines,
        "texts": [],
    }
    return orjson.dumps({"deletions": [], "entities": [entity]})
