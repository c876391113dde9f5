"""The taxiway map the SOC plans on and draws: a scenario file or an airport layout file.

Both become an :class:`AirfieldMap`: the core's :class:`Scenario` (routes,
intersections, planner parameters), the polylines to draw, and the clearance
map box.

An airport layout file (format: ``docs/formats.md``, "Airport layout file";
example ``fixtures/airports/paper_intersection.toml``) adds ``[airport]``,
``[bounds]``, ``[[taxiway]]``, ``[[holding_point]]`` and names the aircraft
routes ``[[route]]``; ``[planner]``, ``[controller]``, ``[[intersection]]`` and
``[[obstacle]]`` are those of a scenario file, checked the same way. For a
scenario file the taxiways drawn are the aircraft routes, unless it is a scenario on a GeoJSON
layout (``[scenario] layout``): then the layout's taxiways, runways, aprons, stands and holding
positions are drawn (the SOC's snapshot names each aircraft's taxiways and next holding point).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from safetaxi.constants import COORD_MAX_M as COORD_M
from safetaxi.constants import MAX_AIRCRAFT
from safetaxi.core.airfield import HOLDING, ROUTE_KINDS, STAND
from safetaxi.core.route import Route
from safetaxi.core.taxi_routing import TaxiRoute
from safetaxi.core.scenario import AircraftSpec, Intersection, ObstacleSpec, PlannerParams, Scenario
from safetaxi.files.companion_config import bounds_problems
from safetaxi.files.scenario_file import (MAX_ITEMS, ROUTE_CHECKS, ControllerTable, load_scenario, scenario_of,
                                          traffic_problems)
from safetaxi.files.toml_schema import Format, read_toml
from safetaxi.wire.mavlink.clearance import MapBounds

_POINT = {"point": True, "ge": -COORD_M, "le": COORD_M, "unit": "m"}


@dataclass(frozen=True)
class Taxiway:
    id: str = field(metadata={"name": True, "doc": "the taxiway's name"})
    points: tuple[tuple[float, float], ...] = field(metadata={
        **_POINT, "min_len": 2, "max_len": 10_000, "doc": "its polyline [[east, north], ...] (drawn)"})


@dataclass(frozen=True)
class HoldingPoint:
    id: str = field(metadata={"name": True, "doc": "the holding point's name"})
    position: tuple[float, float] = field(metadata={**_POINT, "doc": "where it is (drawn)"})


@dataclass(frozen=True)
class AirportTable:
    """``[airport]``."""

    name: str = field(metadata={"name": True, "doc": "the airport's (the map's) name"})


@dataclass(frozen=True)
class AirportFile:
    airport: AirportTable = field(metadata={"doc": "the layout"})
    bounds: MapBounds | None = field(default=None, metadata={
        "doc": "the clearance map box; absent: every point of the layout + 2 m"})
    taxiway: tuple[Taxiway, ...] = field(default=(), metadata={
        "max_len": MAX_ITEMS, "doc": "polylines drawn on the console; absent: the routes"})
    holding_point: tuple[HoldingPoint, ...] = field(default=(), metadata={"max_len": MAX_ITEMS,
                                                                          "doc": "points drawn on the console"})
    route: tuple[AircraftSpec, ...] = field(default=(), metadata={
        "min_len": 1, "max_len": MAX_AIRCRAFT, "doc": "the aircraft routes (id = the aircraft id of the SOC config)"})
    planner: PlannerParams = field(default_factory=PlannerParams, metadata={"doc": "as in a scenario file"})
    controller: ControllerTable = field(default_factory=ControllerTable, metadata={"doc": "as in a scenario file"})
    intersection: tuple[Intersection, ...] = field(default=(), metadata={"max_len": MAX_ITEMS,
                                                                         "doc": "as in a scenario file"})
    obstacle: tuple[ObstacleSpec, ...] = field(default=(), metadata={"max_len": MAX_ITEMS,
                                                                     "doc": "as in a scenario file"})


def _airport_problems(f: Any) -> Iterator[tuple[str, str]]:
    yield from traffic_problems(f.controller.params, f.route, f.obstacle, f.intersection, aircraft_key="route")
    if f.bounds is not None:
        tw = f.taxiway or tuple(Taxiway(a.id, a.waypoints) for a in f.route)
        for p in _points_of(f.route, f.obstacle, f.intersection, tw):
            if not f.bounds.contains(*p):
                yield "bounds", f"point {p} of the layout lies outside the bounds"


AIRPORT = Format(AirportFile, {**ROUTE_CHECKS, MapBounds: bounds_problems, AirportFile: _airport_problems})


@dataclass(frozen=True)
class AirfieldMap:
    name: str
    scenario: Scenario
    taxiways: tuple[Taxiway, ...]
    holding_points: tuple[tuple[str, tuple[float, float]], ...]
    bounds: MapBounds
    source: str
    stands: tuple[tuple[str, tuple[float, float]], ...] = ()
    runways: tuple[Taxiway, ...] = ()
    aprons: tuple[tuple[tuple[float, float], ...], ...] = ()
    scale: float = 1.0  # ENU metres per metre on the ground (a small-scale lab floor: < 1)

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
            "stands": [{"id": i, "position": list(p)} for i, p in self.stands],
            "runways": [{"id": t.id, "points": [list(p) for p in t.points]} for t in self.runways],
            "aprons": [[list(p) for p in ring] for ring in self.aprons],
            "scale": self.scale,
        }


def next_holding_position(route: TaxiRoute, position: tuple[float, ...], passed_m: float = 0.0) -> str | None:
    """The first holding position on a cleared route ahead of ``position`` (ENU m; projected
    onto the route), None past the last. One the aircraft stands at or has passed by at most
    ``passed_m`` still counts: an aircraft the planner holds there stops about on it, and the
    console names where it waits (the SOC passes its stop-bar overrun tolerance)."""
    if not route.holding_positions:
        return None
    s = Route(np.asarray(route.points, float)).project(np.asarray(position[:2], float))
    return next((h for h, at in route.holding_positions if at > s - passed_m + 1e-6), None)


def _bounds_of(points: list[tuple[float, float]], margin: float = 2.0) -> MapBounds:
    xs = [p[0] for p in points]
    ys = [p[1] for p in points]
    return MapBounds(min(xs) - margin, max(xs) + margin, min(ys) - margin, max(ys) + margin)


def _points_of(aircraft: tuple[AircraftSpec, ...], obstacles: tuple[ObstacleSpec, ...],
               intersections: tuple[Intersection, ...], taxiways: tuple[Taxiway, ...]) -> list[tuple[float, float]]:
    pts = [w for a in aircraft for w in a.waypoints]
    pts += [p for t in taxiways for p in t.points]
    pts += [o.position for o in obstacles]
    for x in intersections:
        pts += [(x.center[0] - x.radius, x.center[1] - x.radius), (x.center[0] + x.radius, x.center[1] + x.radius)]
    return pts


def _all_points(sc: Scenario, taxiways: tuple[Taxiway, ...]) -> list[tuple[float, float]]:
    return _points_of(sc.aircraft, sc.obstacles, sc.intersections, taxiways)


def load_map(kind: str, path: str | Path) -> AirfieldMap:
    """``kind`` = ``"scenario"`` or ``"airport"``; ``FormatError`` on any problem."""
    if kind == "scenario":
        sc = load_scenario(path)
        if sc.airfield is not None:
            return _layout_map(sc, str(path))
        taxiways = tuple(Taxiway(a.id, a.waypoints) for a in sc.aircraft)
        return AirfieldMap(sc.name, sc, taxiways, (), _bounds_of(_all_points(sc, taxiways)), str(path))
    if kind != "airport":
        raise ValueError(f"map kind must be 'scenario' or 'airport', got {kind!r}")
    return parse_airport(read_toml(path), str(path))


def _layout_map(sc: Scenario, source: str) -> AirfieldMap:
    af = sc.airfield
    assert af is not None
    taxi = tuple(Taxiway(w.ref or f"feature {w.feature}", w.points) for w in af.ways if w.kind in ROUTE_KINDS)
    runways = tuple(Taxiway(w.ref or f"feature {w.feature}", w.points) for w in af.ways if w.kind not in ROUTE_KINDS)
    holds = tuple((s.ref, s.position) for s in af.spots if s.kind == HOLDING)
    stands = tuple((s.ref, s.position) for s in af.spots if s.kind == STAND)
    margin = 2.0 * max(w.width for w in af.ways)
    bounds = _bounds_of(_all_points(sc, taxi + runways), margin)
    return AirfieldMap(sc.name, sc, taxi, holds, bounds, source, stands, runways, tuple(a.ring for a in af.aprons),
                       af.scale)


def parse_airport(data: dict[str, Any], source: str = "<airport>") -> AirfieldMap:
    f = AIRPORT.parse(data, source)
    sc = scenario_of(f.airport.name, None, f.controller, f.planner, f.intersection, f.route, f.obstacle)
    tw = f.taxiway or tuple(Taxiway(a.id, a.waypoints) for a in sc.aircraft)
    bounds = f.bounds if f.bounds is not None else _bounds_of(_all_points(sc, tw))
    holds = tuple((h.id, h.position) for h in f.holding_point)
    return AirfieldMap(sc.name, sc, tw, holds, bounds, source)


__all__ = ["Taxiway", "HoldingPoint", "AirportFile", "AIRPORT", "AirfieldMap", "load_map", "parse_airport",
           "next_holding_position"]
