"""The taxiway map the SOC plans on and draws: a scenario file or an airport layout file.

Both become an :class:`AirfieldMap`: the core's :class:`Scenario` (routes,
intersections, planner parameters; validated by the core's
``parse_scenario``), the polylines to draw, and the clearance map box.

An airport layout file (``fixtures/airports/*.toml``, format in the fixture's
header) adds ``[airport]``, ``[bounds]``, ``[[taxiway]]``, ``[[holding_point]]``
and names the aircraft routes ``[[route]]``; ``[planner]``, ``[controller]``,
``[[intersection]]`` and ``[[obstacle]]`` are those of a scenario file. For a
scenario file the taxiways drawn are the aircraft routes.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safetaxi.wire.mavlink.clearance import MapBounds
from safetaxi.core.scenario import Scenario, ScenarioError, parse_scenario
from safetaxi.files.scenario_file import load_scenario, read_toml


@dataclass(frozen=True)
class Taxiway:
    id: str
    points: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class AirfieldMap:
    name: str
    scenario: Scenario
    taxiways: tuple[Taxiway, ...]
    holding_points: tuple[tuple[str, tuple[float, float]], ...]
    bounds: MapBounds
    source: str

    def to_json(self) -> dict[str, Any]:
        sc = self.scenario
        return {
            "name": self.name,
            "source": self.source,
            "bounds": [self.bounds.east_min, self.bounds.east_max, self.bounds.north_min, self.bounds.north_max],
            "taxiways": [{"id": t.id, "points": [list(p) for p in t.points]} for t in self.taxiways],
            "holding_points": [{"id": i, "position": list(p)} for i, p in self.holding_points],
            "intersections": [{"id": x.id, "index": k, "center": list(x.center), "radius": x.radius}
                              for k, x in enumerate(sc.intersections)],
            "routes": {a.id: [list(w) for w in a.waypoints] for a in sc.aircraft},
            "obstacles": [{"id": o.id, "position": list(o.position), "velocity": list(o.velocity),
                           "radius": o.radius} for o in sc.obstacles],
        }


def _bounds_of(points: list[tuple[float, float]], margin: float = 2.0) -> MapBounds:
    xs = [p[0] for p in points]
    ys = [p[1] for p in points]
    return MapBounds(min(xs) - margin, max(xs) + margin, min(ys) - margin, max(ys) + margin)


def _all_points(sc: Scenario, taxiways: tuple[Taxiway, ...]) -> list[tuple[float, float]]:
    pts = [w for a in sc.aircraft for w in a.waypoints]
    pts += [p for t in taxiways for p in t.points]
    pts += [o.position for o in sc.obstacles]
    for x in sc.intersections:
        pts += [(x.center[0] - x.radius, x.center[1] - x.radius), (x.center[0] + x.radius, x.center[1] + x.radius)]
    return pts


def load_map(kind: str, path: str | Path) -> AirfieldMap:
    """``kind`` = ``"scenario"`` or ``"airport"``; ``ScenarioError`` on any problem."""
    if kind == "scenario":
        sc = load_scenario(path)
        taxiways = tuple(Taxiway(a.id, a.waypoints) for a in sc.aircraft)
        return AirfieldMap(sc.name, sc, taxiways, (), _bounds_of(_all_points(sc, taxiways)), str(path))
    if kind != "airport":
        raise ValueError(f"map kind must be 'scenario' or 'airport', got {kind!r}")
    return parse_airport(read_toml(path), str(path))


def _points(raw: Any, source: str, key: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(raw, list) or len(raw) < 2:
        raise ScenarioError(source, key, "needs at least two [x, y] points")
    out = []
    for k, p in enumerate(raw):
        if not (isinstance(p, list) and len(p) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)):
            raise ScenarioError(source, f"{key}[{k}]", f"must be [x, y], got {p!r}")
        out.append((float(p[0]), float(p[1])))
    return tuple(out)


def parse_airport(data: dict[str, Any], source: str = "<airport>") -> AirfieldMap:
    known = {"airport", "bounds", "taxiway", "holding_point", "route", "planner", "controller",
             "intersection", "obstacle"}
    for k in data:
        if k not in known:
            raise ScenarioError(source, k, "unknown section")
    ap = data.get("airport")
    if not isinstance(ap, dict) or not isinstance(ap.get("name"), str) or set(ap) - {"name"}:
        raise ScenarioError(source, "airport", "needs a table with exactly a 'name' string")
    taxiways = []
    for i, t in enumerate(data.get("taxiway", [])):
        if not isinstance(t, dict) or set(t) != {"id", "points"}:
            raise ScenarioError(source, f"taxiway[{i}]", "needs exactly 'id' and 'points'")
        taxiways.append(Taxiway(str(t["id"]), _points(t["points"], source, f"taxiway[{i}].points")))
    holds = []
    for i, h in enumerate(data.get("holding_point", [])):
        if not isinstance(h, dict) or set(h) != {"id", "position"}:
            raise ScenarioError(source, f"holding_point[{i}]", "needs exactly 'id' and 'position'")
        pos = h["position"]
        if not (isinstance(pos, list) and len(pos) == 2):
            raise ScenarioError(source, f"holding_point[{i}].position", "must be [x, y]")
        holds.append((str(h["id"]), (float(pos[0]), float(pos[1]))))
    doc = {"scenario": {"name": ap["name"]}, "aircraft": data.get("route", [])}
    for k in ("planner", "controller", "intersection", "obstacle"):
        if k in data:
            doc[k] = data[k]
    if not doc["aircraft"]:
        raise ScenarioError(source, "route", "at least one [[route]] is required")
    sc = parse_scenario(doc, source)
    tw = tuple(taxiways) or tuple(Taxiway(a.id, a.waypoints) for a in sc.aircraft)
    if "bounds" in data:
        b = data["bounds"]
        try:
            bounds = MapBounds(float(b["east_min"]), float(b["east_max"]), float(b["north_min"]), float(b["north_max"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ScenarioError(source, "bounds", f"needs east_min, east_max, north_min, north_max: {exc}") from None
        for p in _all_points(sc, tw):
            if not bounds.contains(*p):
                raise ScenarioError(source, "bounds", f"point {p} of the layout lies outside the bounds")
    else:
        bounds = _bounds_of(_all_points(sc, tw))
    return AirfieldMap(sc.name, sc, tw, tuple(holds), bounds, source)


__all__ = ["Taxiway", "AirfieldMap", "load_map", "parse_airport"]
