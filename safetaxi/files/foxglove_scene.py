"""``foxglove.SceneUpdate`` messages (JSON encoding) for Foxglove's 3D panel: the taxiway map, the
routes, the conflict zones, the aircraft, the obstacles and the MPC's predicted horizon.

The schema (:data:`SCENE_UPDATE_SCHEMA`) is Foxglove's ``foxglove.SceneUpdate`` as a JSON Schema,
with Foxglove's field names (``SceneEntity``: timestamp, frame_id, id, lifetime, frame_locked,
metadata, arrows, cubes, spheres, cylinders, lines, triangles, texts, models; ``LinePrimitive`` type
0 LINE_STRIP / 1 LINE_LOOP / 2 LINE_LIST; ``Pose``, ``Vector3``, ``Quaternion``, ``Color`` r g b a
0..1; times ``{sec, nsec}``, lifetime 0 = forever). Every entity is in frame ``map`` (ENU metres,
z up), the frame of every other Foxglove message the programs write (``PosesInFrame``,
``FrameTransforms``). An entity sent again with the same ``id`` replaces the earlier one, so
moving things (aircraft, obstacles, horizons) are re-sent under a stable id.

Entity ids: ``map/taxiway/<id>``, ``map/bounds``, ``route/<aircraft>``, ``zone/<id>``,
``aircraft/<id>``, ``obstacle/<id>``, ``horizon/<aircraft>``.
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

FRAME = "map"


def foxglove_time(t: float) -> dict[str, int]:
    """Unix seconds as Foxglove's ``{sec, nsec}`` (the same nanosecond an MCAP log time has)."""
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"time must be finite, got {t!r}")
    ns = max(0, int(round(t * 1e9)))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


_NUM = {"type": "number"}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
         "required": ["sec", "nsec"]}
_DURATION = {"type": "object", "properties": {"sec": {"type": "integer"},
                                               "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
             "required": ["sec", "nsec"]}
_VEC3 = {"type": "object", "properties": {k: _NUM for k in ("x", "y", "z")}, "required": ["x", "y", "z"]}
_POINT3 = _VEC3
_QUAT = {"type": "object", "properties": {k: _NUM for k in ("x", "y", "z", "w")}, "required": ["x", "y", "z", "w"]}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT},
         "required": ["position", "orientation"]}
_COLOR = {"type": "object", "properties": {k: {"type": "number", "minimum": 0, "maximum": 1}
                                           for k in ("r", "g", "b", "a")}, "required": ["r", "g", "b", "a"]}


def _obj(props: dict[str, Any]) -> dict[str, Any]:
    return {"type": "object", "properties": props, "required": list(props)}


_ARROW = _obj({"pose": _POSE, "shaft_length": _NUM, "shaft_diameter": _NUM, "head_length": _NUM,
               "head_diameter": _NUM, "color": _COLOR})
_CUBE = _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR})
_SPHERE = _CUBE
_CYLINDER = _obj({"pose": _POSE, "size": _VEC3, "bottom_scale": _NUM, "top_scale": _NUM, "color": _COLOR})
_LINE = _obj({"type": {"type": "integer", "enum": [0, 1, 2]}, "pose": _POSE, "thickness": _NUM,
              "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _POINT3},
              "color": _COLOR, "colors": {"type": "array", "items": _COLOR},
              "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}})
_TRIANGLES = _obj({"pose": _POSE, "points": {"type": "array", "items": _POINT3}, "color": _COLOR,
                   "colors": {"type": "array", "items": _COLOR},
                   "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}})
_TEXT = _obj({"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _NUM,
              "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}})
_MODEL = {"type": "object", "properties": {"pose": _POSE, "scale": _VEC3, "color": _COLOR,
                                           "override_color": {"type": "boolean"}, "url": {"type": "string"},
                                           "media_type": {"type": "string"}, "data": {"type": "string"}}}
_KV = _obj({"key": {"type": "string"}, "value": {"type": "string"}})
_ENTITY = {"title": "foxglove.SceneEntity", **_obj({
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _DURATION,
    "frame_locked": {"type": "boolean"}, "metadata": {"type": "array", "items": _KV},
    "arrows": {"type": "array", "items": _ARROW}, "cubes": {"type": "array", "items": _CUBE},
    "spheres": {"type": "array", "items": _SPHERE}, "cylinders": {"type": "array", "items": _CYLINDER},
    "lines": {"type": "array", "items": _LINE}, "triangles": {"type": "array", "items": _TRIANGLES},
    "texts": {"type": "array", "items": _TEXT}, "models": {"type": "array", "items": _MODEL}})}
_DELETION = {"title": "foxglove.SceneEntityDeletion", **_obj({
    "timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1]}, "id": {"type": "string"}})}

#: Foxglove's ``foxglove.SceneUpdate``, as a JSON Schema
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate", "description": "An update to the entities displayed in a 3D scene",
    **_obj({"deletions": {"type": "array", "items": _DELETION}, "entities": {"type": "array", "items": _ENTITY}}),
}

#: aircraft colours, in the order of the scenario
PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
           (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5))


def color(rgb: Sequence[float], a: float = 1.0) -> dict[str, float]:
    return {"r": float(rgb[0]), "g": float(rgb[1]), "b": float(rgb[2]), "a": float(a)}


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    """A pose in the map frame: position (m) and a rotation about z by ``yaw`` (rad, CCW from East)."""
    return {"position": {"x": float(x), "y": float(y), "z": float(z)},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def line(points: Iterable[Sequence[float]], rgb: Sequence[float], *, thickness: float = 0.05, alpha: float = 1.0,
         loop: bool = False, z: float = 0.0) -> dict[str, Any]:
    return {"type": 1 if loop else 0, "pose": pose(), "thickness": float(thickness), "scale_invariant": False,
            "points": [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2]) if len(p) > 2 else z} for p in points],
            "color": color(rgb, alpha), "colors": [], "indices": []}


def cylinder(x: float, y: float, radius: float, height: float, rgb: Sequence[float], alpha: float = 1.0
             ) -> dict[str, Any]:
    return {"pose": pose(x, y, height / 2), "size": {"x": 2 * radius, "y": 2 * radius, "z": float(height)},
            "bottom_scale": 1.0, "top_scale": 1.0, "color": color(rgb, alpha)}


def cube(x: float, y: float, yaw: float, size: Sequence[float], rgb: Sequence[float], alpha: float = 1.0
         ) -> dict[str, Any]:
    return {"pose": pose(x, y, size[2] / 2, yaw), "size": {"x": float(size[0]), "y": float(size[1]),
                                                           "z": float(size[2])}, "color": color(rgb, alpha)}


def arrow(x: float, y: float, yaw: float, length: float, rgb: Sequence[float]) -> dict[str, Any]:
    return {"pose": pose(x, y, 0.05, yaw), "shaft_length": 0.7 * length, "shaft_diameter": 0.04,
            "head_length": 0.3 * length, "head_diameter": 0.1, "color": color(rgb)}


def text(x: float, y: float, z: float, words: str, rgb: Sequence[float] = (1.0, 1.0, 1.0),
         font_size: float = 14.0) -> dict[str, Any]:
    return {"pose": pose(x, y, z), "billboard": True, "font_size": float(font_size), "scale_invariant": True,
            "color": color(rgb), "text": str(words)}


def entity(ident: str, t: float, *, lifetime_s: float = 0.0, metadata: dict[str, str] | None = None,
           **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    """A SceneEntity at time ``t`` (Unix s) in the map frame; ``primitives``: arrows=[...], lines=[...] ..."""
    ns = int(round(lifetime_s * 1e9))
    e: dict[str, Any] = {"timestamp": foxglove_time(t), "frame_id": FRAME, "id": ident,
                         "lifetime": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}, "frame_locked": False,
                         "metadata": [{"key": str(k), "value": str(v)} for k, v in (metadata or {}).items()]}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[kind] = list(primitives.pop(kind, []))
    if primitives:
        raise ValueError(f"unknown SceneEntity primitives {sorted(primitives)}")
    return e


def scene_update(entities: Iterable[dict[str, Any]]) -> dict[str, Any]:
    return {"deletions": [], "entities": list(entities)}


# ------------------------------------------------------------------ what the programs draw
def map_entities(t: float, *, taxiways: Iterable[tuple[str, Sequence[Sequence[float]]]],
                 routes: Iterable[tuple[str, Sequence[Sequence[float]]]],
                 zones: Iterable[tuple[str, Sequence[float], float]],
                 bounds: Sequence[float] | None = None) -> list[dict[str, Any]]:
    """The static picture: taxiways (grey polylines), each aircraft's route (its colour), conflict
    zones (translucent discs with their names), the map box ``(east_min, east_max, north_min, north_max)``."""
    out = [entity(f"map/taxiway/{tid}", t, lines=[line(pts, (0.6, 0.6, 0.6), thickness=0.3, alpha=0.6)],
                  metadata={"kind": "taxiway"}) for tid, pts in taxiways]
    for k, (aid, pts) in enumerate(routes):
        out.append(entity(f"route/{aid}", t, lines=[line(pts, PALETTE[k % len(PALETTE)], thickness=0.05, z=0.01)],
                          metadata={"kind": "route", "aircraft": aid}))
    for zid, center, radius in zones:
        out.append(entity(f"zone/{zid}", t, cylinders=[cylinder(center[0], center[1], radius, 0.02, (1.0, 0.8, 0.0), 0.3)],
                          texts=[text(center[0], center[1], 0.3, zid, (1.0, 0.8, 0.0))],
                          metadata={"kind": "conflict_zone"}))
    if bounds is not None:
        e0, e1, n0, n1 = bounds
        out.append(entity("map/bounds", t, lines=[line([(e0, n0), (e1, n0), (e1, n1), (e0, n1)], (0.3, 0.3, 0.3),
                                                      thickness=0.03, loop=True)], metadata={"kind": "bounds"}))
    return out


def aircraft_entity(t: float, aid: str, index: int, x: float, y: float, theta: float, length: float,
                    radius: float, label: str = "") -> dict[str, Any]:
    """One aircraft at (x, y) heading ``theta``: a body the size of its footprint, an arrow, its name."""
    rgb = PALETTE[index % len(PALETTE)]
    return entity(f"aircraft/{aid}", t, cubes=[cube(x, y, theta, (length, 2 * radius * 0.6, 0.15), rgb, 0.9)],
                  arrows=[arrow(x, y, theta, 1.5 * length, rgb)],
                  cylinders=[cylinder(x, y, radius, 0.01, rgb, 0.25)],
                  texts=[text(x, y, 0.5, f"{aid} {label}".strip(), rgb)], metadata={"kind": "aircraft"})


def obstacle_entity(t: float, oid: str, x: float, y: float, radius: float, lifetime_s: float = 0.0
                    ) -> dict[str, Any]:
    return entity(f"obstacle/{oid}", t, lifetime_s=lifetime_s,
                  cylinders=[cylinder(x, y, radius, 0.4, (0.9, 0.1, 0.1), 0.7)],
                  texts=[text(x, y, 0.6, oid, (0.9, 0.1, 0.1))], metadata={"kind": "obstacle"})


def horizon_entity(t: float, aid: str, points: Sequence[Sequence[float]], source: str = "mpc",
                   lifetime_s: float = 0.0) -> dict[str, Any]:
    """The MPC's predicted horizon (states x, y in metres) as a line, re-sent every control step."""
    return entity(f"horizon/{aid}", t, lifetime_s=lifetime_s,
                  lines=[line([(p[0], p[1]) for p in points], (0.0, 0.9, 0.9), thickness=0.04, z=0.03)],
                  metadata={"kind": "mpc_horizon", "aircraft": aid, "source": source})


__all__ = ["SCENE_UPDATE_SCHEMA", "FRAME", "foxglove_time", "PALETTE", "color", "pose", "line", "cylinder", "cube", "arrow", "text",
           "entity", "scene_update", "map_entities", "aircraft_entity", "obstacle_entity", "horizon_entity"]
