"""Scenario files -> the core's :class:`~safetaxi.core.scenario.Scenario` (the only I/O of scenarios).

Format: ``docs/formats.md``, "Scenario file". The tables are the core's
contract dataclasses (their field metadata bounds each value) plus
:class:`ScenarioTable` and :class:`ControllerTable` here; the controller's and
planner's defaults are those of ``MpcParams`` and ``PlannerParams``. The
cross-field checks (:func:`traffic_problems` and the per-type checks) are
shared with the SOC's airport layout file (``soc.layout``).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Iterator, Mapping

from safetaxi.constants import MAX_AIRCRAFT, MAX_RUN_WORK, ROUTING_MODES
from safetaxi.core.mpc import MpcParams
from safetaxi.core.scenario import AircraftSpec, Intersection, ObstacleSpec, PlannerParams, Scenario

from .scenario_layout import expand_layout
from .toml_schema import Format, FormatError, read_toml
from .toml_write import dumps_toml

_MPC = {f.name: f for f in fields(MpcParams)}
#: MpcParams fields a [controller] table of a scenario (or airport) does not set
CONTROLLER_EXCLUDE = ("dt", "accept_step", "kkt_tol", "feas_tol", "deadline_s")
MAX_ITEMS = 10_000  # intersections, obstacles, taxiways, holding points of one file at most


@dataclass(frozen=True)
class ScenarioTable:
    """``[scenario]``."""

    name: str = field(metadata={"name": True, "doc": "the scenario's name"})
    dt: float = field(default=MpcParams.dt, metadata={**_MPC["dt"].metadata, "doc": "simulation and control step"})
    max_time: float = field(default=60.0, metadata={"gt": 0, "le": 86_400, "unit": "s",
                                                    "doc": "the run ends as timeout after this"})
    seed: int = field(default=0, metadata={"ge": 0, "le": 2**63 - 1, "doc": "random seed (noise, faults)"})
    deadlock_time: float = field(default=5.0, metadata={
        "gt": 0, "le": 3600, "unit": "s", "doc": "this long with no aircraft progressing -> deadlock"})
    goal_tolerance: float = field(default=0.15, metadata={"gt": 0, "le": 100, "unit": "m",
                                                          "doc": "arrived within this of the last waypoint"})
    layout: str | None = field(default=None, metadata={
        "doc": "a GeoJSON airport layout (relative to this file): the aircraft give from / to"})
    routing: str = field(default="shortest", metadata={
        "choices": ROUTING_MODES, "doc": "on a layout: each aircraft's shortest route, or conflict-aware routes"})


@dataclass(frozen=True)
class ControllerTable:
    """``[controller]``: ``MpcParams`` (but ``CONTROLLER_EXCLUDE``) and the obstacle slots."""

    params: MpcParams = field(default_factory=MpcParams, metadata={"toml": "", "exclude": CONTROLLER_EXCLUDE})
    max_obstacles: int = field(default=8, metadata={"ge": 0, "le": 64,
                                                    "doc": "obstacle slots of each aircraft's solver"})


@dataclass(frozen=True)
class ScenarioFile:
    scenario: ScenarioTable = field(metadata={"doc": "the run"})
    controller: ControllerTable = field(default_factory=ControllerTable, metadata={
        "doc": "every aircraft's D-CBF MPC (safetaxi.core.mpc.MpcParams; dt is [scenario] dt)"})
    planner: PlannerParams = field(default_factory=PlannerParams, metadata={"doc": "the SOC's planner"})
    intersection: tuple[Intersection, ...] = field(default=(), metadata={
        "max_len": MAX_ITEMS, "doc": "the conflict zones"})
    aircraft: tuple[AircraftSpec, ...] = field(default=(), metadata={
        "min_len": 1, "max_len": MAX_AIRCRAFT, "doc": "the aircraft and their routes"})
    obstacle: tuple[ObstacleSpec, ...] = field(default=(), metadata={
        "max_len": MAX_ITEMS, "doc": "unplanned obstacles, each at a constant velocity"})


# ---------------------------------------------------------------- cross-field checks
def controller_problems(p: Any) -> Iterator[tuple[str, str]]:
    """MpcParams (a scenario's and a companion's [controller])."""
    if not p.v_min < p.v_max:
        yield "v_max", f"{p.v_max} must be greater than v_min {p.v_min}"


def route_problems(a: Any) -> Iterator[tuple[str, str]]:
    """One aircraft (a scenario's [[aircraft]], an airport's [[route]])."""
    for k in range(1, len(a.waypoints)):
        if math.dist(a.waypoints[k], a.waypoints[k - 1]) < 1e-6:
            yield f"waypoints[{k}]", "repeats the previous waypoint"
    for k, p in enumerate(a.holding_positions):
        off = _off_polyline(p, a.waypoints)
        if off > a.radius:
            yield f"holding_positions[{k}]", f"is {off:.3f} m off the route, more than the aircraft's radius {a.radius}"


def _off_polyline(p: tuple[float, float], points: tuple[tuple[float, float], ...]) -> float:
    """How far ``p`` is from the polyline through ``points`` (m)."""
    best = math.inf
    for (ax, ay), (bx, by) in zip(points[:-1], points[1:]):
        dx, dy = bx - ax, by - ay
        ll = dx * dx + dy * dy
        f = min(1.0, max(0.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / ll)) if ll > 0 else 0.0
        best = min(best, math.hypot(ax + f * dx - p[0], ay + f * dy - p[1]))
    return best


def traffic_problems(params: MpcParams, aircraft: tuple[AircraftSpec, ...], obstacles: tuple[ObstacleSpec, ...],
                     intersections: tuple[Intersection, ...], aircraft_key: str = "aircraft"
                     ) -> Iterator[tuple[str, str]]:
    """What the routes, the obstacles and the controller must agree on."""
    for i, a in enumerate(aircraft):
        if a.speed > params.v_max:
            yield f"{aircraft_key}[{i}].speed", f"{a.speed} exceeds controller.v_max {params.v_max}"
        if params.d_safe <= a.radius:
            yield "controller.d_safe", (f"{params.d_safe} must exceed aircraft '{a.id}' radius {a.radius} "
                                        "(d_safe is measured from the aircraft's reference point)")
    for kind, items in (("intersection", intersections), (aircraft_key, aircraft), ("obstacle", obstacles)):
        seen: set[str] = set()
        for i, item in enumerate(items):
            if item.id in seen:
                yield f"{kind}[{i}].id", f"duplicate id {item.id!r}"
            seen.add(item.id)
    bodies = [(f"aircraft '{a.id}'", a.waypoints[0], a.radius) for a in aircraft]
    bodies += [(f"obstacle '{o.id}'", o.position, o.radius) for o in obstacles]
    for i in range(len(aircraft)):
        for j in range(i + 1, len(bodies)):
            gap = math.dist(bodies[i][1], bodies[j][1]) - bodies[i][2] - bodies[j][2]
            if gap < 0:
                yield (f"{aircraft_key}[{i}].waypoints[0]",
                       f"{bodies[i][0]} starts in collision with {bodies[j][0]} (overlap {-gap:.3f} m)")


def run_work(n_aircraft: int, max_time: float, dt: float, horizon: int) -> int:
    """A run's work: aircraft x control steps x horizon (bounded by MAX_RUN_WORK)."""
    return n_aircraft * math.ceil(max_time / dt) * horizon


def _scenario_problems(f: Any) -> Iterator[tuple[str, str]]:
    yield from traffic_problems(f.controller.params, f.aircraft, f.obstacle, f.intersection)
    steps = math.ceil(f.scenario.max_time / f.scenario.dt)
    work = run_work(len(f.aircraft), f.scenario.max_time, f.scenario.dt, f.controller.params.horizon)
    if work > MAX_RUN_WORK:
        yield "scenario.max_time", (f"the run would be {len(f.aircraft)} aircraft x {steps} steps x horizon "
                                    f"{f.controller.params.horizon} = {work:,} solver steps, more than the "
                                    f"{MAX_RUN_WORK:,} allowed: shorten max_time, or fewer aircraft or a shorter "
                                    "controller.horizon")


@dataclass(frozen=True)
class ScenarioFormat(Format[ScenarioFile]):
    """The scenario schema; a document on a layout is expanded first (``from`` / ``to`` ->
    waypoints, its junctions -> intersections: :mod:`safetaxi.files.scenario_layout`)."""

    def parse(self, doc: Mapping[str, Any], file: str | os.PathLike[str] = "<file>",
              base: str | os.PathLike[str] | None = None) -> ScenarioFile:
        doc, _, _ = expand_layout(doc, str(file), Path(base) if base is not None else Path(file).parent)
        return self.parse_expanded(doc, file, base)

    def parse_expanded(self, doc: Mapping[str, Any], file: str | os.PathLike[str] = "<file>",
                       base: str | os.PathLike[str] | None = None) -> ScenarioFile:
        """A document already expanded (or on no layout)."""
        return super().parse(doc, file, base)


#: the per-type checks of every file holding routes (scenario and airport files)
ROUTE_CHECKS = {MpcParams: controller_problems, AircraftSpec: route_problems}
SCENARIO = ScenarioFormat(ScenarioFile, {**ROUTE_CHECKS, ScenarioFile: _scenario_problems})


def scenario_of(name: str, table: ScenarioTable | None, controller: ControllerTable, planner: PlannerParams,
                intersections: tuple[Intersection, ...], aircraft: tuple[AircraftSpec, ...],
                obstacles: tuple[ObstacleSpec, ...]) -> Scenario:
    """The core's Scenario from a file's tables (``table`` None: the [scenario] defaults)."""
    t = table if table is not None else ScenarioTable(name)
    return Scenario(name, t.dt, t.max_time, t.seed, t.deadlock_time, t.goal_tolerance,
                    replace(controller.params, dt=t.dt), controller.max_obstacles, planner,
                    intersections, aircraft, obstacles)


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>", base: Path | None = None) -> Scenario:
    """A scenario document (a dict) -> Scenario; :class:`FormatError` naming source, key and problem.
    ``base``: the directory a ``[scenario] layout`` path is relative to (default: the source's)."""
    data, airfield, routes = expand_layout(data, source, base if base is not None else Path(source).parent)
    f = SCENARIO.parse_expanded(data, source)
    sc = scenario_of(f.scenario.name, f.scenario, f.controller, f.planner, f.intersection, f.aircraft, f.obstacle)
    return replace(sc, airfield=airfield, taxi_routes=routes) if airfield is not None else sc


def load_scenario(path: str | Path) -> Scenario:
    return parse_scenario(read_toml(path), str(path))


def self_contained_text(path: str | Path) -> str:
    """The scenario file's text; for a scenario on a layout, the same scenario with the routes
    found written as waypoints and the zones as intersections (a recording of a run then replays
    without the layout file)."""
    text = Path(path).read_text(encoding="utf-8")
    data = read_toml(path)
    if not isinstance(data.get("scenario"), dict) or "layout" not in data["scenario"]:
        return text
    doc, _, _ = expand_layout(data, str(path), Path(path).parent)
    doc = dict(doc)
    doc["scenario"] = {k: v for k, v in doc["scenario"].items() if k not in ("layout", "routing")}
    return dumps_toml(doc, header=f"{Path(path).name} with the routes found on {data['scenario']['layout']}")


__all__ = ["ScenarioTable", "ControllerTable", "ScenarioFile", "ScenarioFormat", "SCENARIO", "CONTROLLER_EXCLUDE", "ROUTE_CHECKS",
           "controller_problems", "route_problems", "traffic_problems", "run_work", "scenario_of", "parse_scenario",
           "load_scenario", "self_contained_text", "read_toml", "FormatError"]
