"""Airport layout files: GeoJSON (RFC 7946) of OpenStreetMap's aeroway tagging -> the core's
:class:`~safetaxi.core.airfield.Airfield` in the local ENU frame.

Format: ``docs/formats.md``, "Airport layout (GeoJSON)"; examples in ``fixtures/airports/``.
A FeatureCollection whose features carry the OpenStreetMap tags as properties, as exported
from OpenStreetMap (overpass turbo, osmtogeojson) or drawn in QGIS:

* ``aeroway=taxiway|taxilane|runway`` on a LineString (or MultiLineString): ``ref`` (name),
  ``width`` (m, a number or text such as ``"23"`` / ``"23 m"``), ``oneway`` (``yes``/``-1``/``no``);
* ``aeroway=holding_position|parking_position`` on a Point, with a ``ref``;
* ``aeroway=parking_position`` on a LineString (OpenStreetMap's stand mapped as a way): its
  lead-in line, drawn from a taxiway to where the nose wheel stops, so its *last* position is
  the stand; the line joins the taxiway graph (``width``, ``oneway`` as on a taxiway);
* ``aeroway=apron`` on a Polygon (drawn only).

Coordinates are WGS-84 longitude, latitude (RFC 7946), converted with pymap3d to ENU about
the foreign member ``"safetaxi": {"origin": [lat, lon, h], "scale": s}`` (absent: the centre of
the coordinates' box at height 0, scale 1), then multiplied by the scale (a small-scale lab
floor: a layout drawn at full size, flown at 1 : 1/s). Other aeroway values OpenStreetMap
documents (gate, hangar, terminal, ...) and features without an aeroway tag are skipped and
counted; a value it does not document is an error. Every problem is one
:class:`LayoutFileError` naming the file, the feature (``features[12].properties.width``) and
what is wrong; the size of the input is bounded before any work that grows with it.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safetaxi.constants import COORD_MAX_M
from safetaxi.core.airfield import LINE_KINDS, SPOT_KINDS, STAND, Airfield, Area, Spot, Way
from safetaxi.core.taxiway_graph import layout_problems

from .toml_schema import FormatError, identifier

MAX_BYTES = 32 * 1024 * 1024
MAX_FEATURES = 10_000
MAX_VERTICES = 200_000  # of the whole file
MAX_EXTENT_M = 50_000.0  # of any point from the origin, on the ground (before the scale)
SCALE_RANGE = (1e-4, 1.0)
WIDTH_RANGE_M = (0.5, 200.0)  # on the ground
#: the widths (m, on the ground) of a way without a ``width`` tag (a stand's lead-in: a taxilane's)
DEFAULT_WIDTH_M = {"taxiway": 15.0, "taxilane": 10.0, "runway": 30.0, STAND: 10.0}
#: aeroway values OpenStreetMap documents that a layout does not use (skipped)
SKIPPED = ("aerodrome", "gate", "hangar", "terminal", "windsock", "navigationaid", "helipad", "heliport",
           "stopway", "tower", "control_tower", "highway_strip", "jet_bridge", "spaceport", "papi", "beacon",
           "arresting_gear", "blast_pad", "airstrip", "fuel", "grass", "model_airfield", "launchpad")
ONEWAY = {"yes": 1, "true": 1, "1": 1, "-1": -1, "reverse": -1, "no": 0, "false": 0, "0": 0}
_KINDS = LINE_KINDS + SPOT_KINDS + ("apron",)
_GEOMETRY = {**{k: ("LineString", "MultiLineString") for k in LINE_KINDS},
             **{k: ("Point",) for k in SPOT_KINDS}, STAND: ("Point", "LineString"), "apron": ("Polygon",)}


class LayoutFileError(FormatError):
    """A bad layout file; ``problems`` holds every ``(key, problem)`` found (the message: the first)."""

    def __init__(self, file: str | os.PathLike[str], problems: list[tuple[str | None, str]]) -> None:
        key, problem = problems[0]
        more = f" (and {len(problems) - 1} more problem{'s' if len(problems) > 2 else ''})" if len(problems) > 1 else ""
        super().__init__(file, key, problem + more)
        self.problems = problems


@dataclass
class LayoutSummary:
    airfield: Airfield
    skipped: int  # features not used (no aeroway tag, or an aeroway value a layout does not use)


def _fail(file: str, key: str | None, problem: str) -> LayoutFileError:
    return LayoutFileError(file, [(key, problem)])


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number GeoJSON allows")


def read_document(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_BYTES:
            raise _fail(str(p), None, f"{size:,} bytes: larger than the {MAX_BYTES:,} a layout may have")
        raw = p.read_bytes()
    except FileNotFoundError:
        raise _fail(str(p), None, "does not exist (no such file)") from None
    except IsADirectoryError:
        raise _fail(str(p), None, "is a directory, not a file") from None
    except OSError as exc:
        raise _fail(str(p), None, f"cannot read: {exc.strerror}") from None
    try:
        doc = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError:
        raise _fail(str(p), None, "cannot read: not UTF-8 text") from None
    except RecursionError:
        raise _fail(str(p), None, "not GeoJSON: nested too deeply") from None
    except ValueError as exc:
        raise _fail(str(p), None, f"not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise _fail(str(p), None, "not GeoJSON: the document must be an object (a FeatureCollection)")
    return doc


class _Reader:
    def __init__(self, file: str) -> None:
        self.file = file
        self.vertices = 0

    def fail(self, key: str | None, problem: str) -> LayoutFileError:
        return _fail(self.file, key, problem)

    def number(self, v: Any, key: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise self.fail(key, f"must be a finite number, got {v!r:.40}")
        return float(v)

    def positions(self, v: Any, key: str, least: int) -> np.ndarray:
        """A list of [lon, lat(, h)] -> (K, 2) lat, lon degrees."""
        if not isinstance(v, list):
            raise self.fail(key, f"must be a list of positions, got {type(v).__name__}")
        if len(v) < least:
            raise self.fail(key, f"needs at least {least} positions, got {len(v)}")
        self.vertices += len(v)
        if self.vertices > MAX_VERTICES:
            raise self.fail(key, f"the file holds more than {MAX_VERTICES:,} positions")
        out = np.empty((len(v), 2))
        for i, pos in enumerate(v):
            out[i] = self.position(pos, f"{key}[{i}]")
        return out

    def position(self, pos: Any, key: str) -> tuple[float, float]:
        if not isinstance(pos, list) or not 2 <= len(pos) <= 3:
            raise self.fail(key, f"a position is [longitude, latitude] or [longitude, latitude, height], got {pos!r:.60}")
        lon, lat = self.number(pos[0], key + "[0]"), self.number(pos[1], key + "[1]")
        if len(pos) == 3:
            self.number(pos[2], key + "[2]")
        if not -180.0 <= lon <= 180.0:
            raise self.fail(key + "[0]", f"longitude {lon} outside -180 .. 180 degrees (WGS-84, RFC 7946: [lon, lat])")
        if not -90.0 <= lat <= 90.0:
            raise self.fail(key + "[1]", f"latitude {lat} outside -90 .. 90 degrees (WGS-84, RFC 7946: [lon, lat])")
        return lat, lon

    def text(self, v: Any, key: str) -> str:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = str(v)
        try:
            return identifier(self.file, key, v)
        except FormatError as exc:
            raise self.fail(exc.key, exc.problem) from None


def _width(r: _Reader, v: Any, key: str) -> float:
    if isinstance(v, str):
        t = v.strip().removesuffix("m").strip()
        try:
            w = float(t)
        except ValueError:
            raise r.fail(key, f"width {v!r:.40}: a number of metres (\"23\", \"23 m\")") from None
    else:
        w = r.number(v, key)
    if not WIDTH_RANGE_M[0] <= w <= WIDTH_RANGE_M[1]:
        raise r.fail(key, f"width {w} m outside {WIDTH_RANGE_M[0]} .. {WIDTH_RANGE_M[1]} m (on the ground)")
    return w


def _settings(r: _Reader, doc: dict[str, Any]) -> tuple[tuple[float, float, float] | None, float]:
    st = doc.get("safetaxi", {})
    if not isinstance(st, dict):
        raise r.fail("safetaxi", "must be an object {\"origin\": [lat, lon, h], \"scale\": s}")
    unknown = sorted(set(st) - {"origin", "scale"})
    if unknown:
        raise r.fail(f"safetaxi.{unknown[0]}", "unknown key (origin, scale)")
    origin = None
    if "origin" in st:
        o = st["origin"]
        if not isinstance(o, list) or len(o) != 3:
            raise r.fail("safetaxi.origin", f"must be [latitude deg, longitude deg, ellipsoidal height m], got {o!r:.60}")
        lat, lon, h = (r.number(x, f"safetaxi.origin[{i}]") for i, x in enumerate(o))
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -1000 <= h <= 10_000):
            raise r.fail("safetaxi.origin", f"[{lat}, {lon}, {h}]: latitude -90 .. 90, longitude -180 .. 180, "
                                            "height -1000 .. 10000 m")
        origin = (lat, lon, h)
    scale = r.number(st.get("scale", 1.0), "safetaxi.scale")
    if not SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]:
        raise r.fail("safetaxi.scale", f"{scale} outside {SCALE_RANGE[0]} .. {SCALE_RANGE[1]} "
                                       "(ENU metres per metre on the ground)")
    return origin, scale


def parse_layout(doc: dict[str, Any], source: str = "<layout>", *, check: bool = True) -> LayoutSummary:
    """A GeoJSON document (a dict) -> the airfield; :class:`LayoutFileError` on any problem.
    ``check``: also the topology (crossings, dangling ends, positions off the taxiways)."""
    r = _Reader(source)
    if doc.get("type") != "FeatureCollection":
        raise r.fail("type", f"must be \"FeatureCollection\", got {doc.get('type')!r:.40}")
    feats = doc.get("features")
    if not isinstance(feats, list):
        raise r.fail("features", "must be a list of features")
    if len(feats) > MAX_FEATURES:
        raise r.fail("features", f"{len(feats):,} features: more than the {MAX_FEATURES:,} a layout may have")
    name = r.text(doc.get("name", Path(source).stem or "layout"), "name")
    origin, scale = _settings(r, doc)
    # pass 1: the tags and the raw geometry (lat, lon)
    raw: list[tuple[int, str, str, dict[str, Any], list[np.ndarray]]] = []
    skipped = 0
    for i, f in enumerate(feats):
        key = f"features[{i}]"
        if not isinstance(f, dict) or f.get("type") != "Feature":
            raise r.fail(key, "must be an object with \"type\": \"Feature\"")
        props = f.get("properties") or {}
        if not isinstance(props, dict):
            raise r.fail(key + ".properties", "must be an object (the OpenStreetMap tags) or null")
        kind = props.get("aeroway")
        if kind is None or kind in SKIPPED:
            skipped += 1
            continue
        if kind not in _KINDS:
            raise r.fail(key + ".properties.aeroway", (
                f"unknown aeroway value {kind!r:.40}: a layout uses {', '.join(_KINDS)} (OpenStreetMap tags); "
                f"skipped: {', '.join(SKIPPED[:6])}, ..."))
        geom = f.get("geometry")
        if not isinstance(geom, dict):
            raise r.fail(key + ".geometry", f"aeroway={kind} needs a geometry")
        gtype = geom.get("type")
        if gtype not in _GEOMETRY[kind]:
            raise r.fail(key + ".geometry.type", f"aeroway={kind} must be a {' or '.join(_GEOMETRY[kind])}, "
                                                 f"got {gtype!r:.40}")
        c, ck = geom.get("coordinates"), key + ".geometry.coordinates"
        if gtype == "Point":
            parts = [np.array([r.position(c, ck)])]
        elif gtype == "LineString":
            parts = [r.positions(c, ck, 2)]
        elif gtype == "MultiLineString":
            if not isinstance(c, list) or not c:
                raise r.fail(ck, "must be a non-empty list of lines")
            parts = [r.positions(line, f"{ck}[{k}]", 2) for k, line in enumerate(c)]
        else:
            if not isinstance(c, list) or not c:
                raise r.fail(ck, "must be a non-empty list of rings")
            parts = [r.positions(c[0], ck + "[0]", 4)]  # the outer ring; holes are not drawn
        raw.append((i, kind, gtype, props, parts))
    if not raw:
        raise r.fail("features", "no aeroway feature a layout uses (taxiway, taxilane, runway, holding_position, "
                                 "parking_position, apron)")
    if origin is None:
        allpts = np.concatenate([p for *_, parts in raw for p in parts])
        lo, hi = allpts.min(axis=0), allpts.max(axis=0)
        origin = (float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2), 0.0)
    ways, spots, aprons = [], [], []
    for i, kind, gtype, props, parts in raw:
        key = f"features[{i}]"
        ref = r.text(props["ref"], key + ".properties.ref") if props.get("ref") not in (None, "") else ""
        enu = [_to_enu(r, p, origin, scale, key) for p in parts]
        if kind in SPOT_KINDS and not ref:
            raise r.fail(key + ".properties.ref", f"aeroway={kind} needs a ref (its name, to route to)")
        if kind in LINE_KINDS or gtype == "LineString":
            ways += _ways(r, kind, ref, props, enu, scale, i)
            if kind == STAND:  # a lead-in line: the stand is where it ends (OpenStreetMap: the nose wheel)
                spots.append(Spot(kind, ref, ways[-1].points[-1], i))
        elif kind in SPOT_KINDS:
            spots.append(Spot(kind, ref, (float(enu[0][0][0]), float(enu[0][0][1])), i))
        else:
            aprons.append(Area(ref, tuple((float(x), float(y)) for x, y in enu[0]), i))
    af = Airfield(name, tuple(ways), tuple(spots), tuple(aprons), origin, scale, source)
    if check:
        problems = layout_problems(af)
        if problems:
            raise LayoutFileError(source, [(None if p.feature is None else f"features[{p.feature}]", p.problem)
                                           for p in problems])
    return LayoutSummary(af, skipped)


def _ways(r: _Reader, kind: str, ref: str, props: dict[str, Any], enu: list[np.ndarray], scale: float,
          feature: int) -> list[Way]:
    """The lines of a feature (ENU m, repeated positions dropped) with its width and oneway."""
    key = f"features[{feature}]"
    width = _width(r, props["width"], key + ".properties.width") if "width" in props else DEFAULT_WIDTH_M[kind]
    ow = props.get("oneway", "no")
    ow_key = str(ow).strip().lower() if isinstance(ow, (str, int)) and not isinstance(ow, bool) else \
        {True: "yes", False: "no"}.get(ow)
    if ow_key not in ONEWAY:
        raise r.fail(key + ".properties.oneway", f"oneway {ow!r:.40}: yes, -1 or no (OpenStreetMap)")
    out = []
    for pts in enu:
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
        pts = pts[keep]
        if len(pts) < 2:
            raise r.fail(key + ".geometry.coordinates", f"aeroway={kind} {ref!r}: all its positions are one point")
        out.append(Way(kind, ref, tuple((float(x), float(y)) for x, y in pts), width * scale, ONEWAY[ow_key],
                       feature))
    return out


def _to_enu(r: _Reader, latlon: np.ndarray, origin: tuple[float, float, float], scale: float, key: str) -> np.ndarray:
    import pymap3d  # the layout's one geodetic conversion; imported here so that reading a scenario without one needs none

    e, n, _u = pymap3d.geodetic2enu(latlon[:, 0], latlon[:, 1], np.full(len(latlon), origin[2]), *origin)
    enu = np.column_stack([np.atleast_1d(e), np.atleast_1d(n)])
    far = np.abs(enu).max(axis=1)
    k = int(np.argmax(far))
    if far[k] > MAX_EXTENT_M:
        raise r.fail(key + ".geometry.coordinates", (
            f"a position is {far[k] / 1000:.0f} km from the origin {origin[:2]}: an airport is smaller "
            f"(at most {MAX_EXTENT_M / 1000:.0f} km)"))
    enu = enu * scale
    if far[k] * scale > COORD_MAX_M:
        raise r.fail(key + ".geometry.coordinates", f"a position lies {far[k] * scale:.0f} m from the origin in ENU, "
                                                    f"more than {COORD_MAX_M:.0f} m")
    return enu


def load_layout(path: str | os.PathLike[str], *, check: bool = True) -> LayoutSummary:
    return parse_layout(read_document(path), str(path), check=check)


__all__ = ["LayoutFileError", "LayoutSummary", "parse_layout", "load_layout", "read_document", "MAX_FEATURES",
           "MAX_VERTICES", "DEFAULT_WIDTH_M", "SKIPPED"]
