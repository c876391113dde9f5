"""The scenario contract: what a scenario file describes, as the core uses it.

Reading and validating a file is ``safetaxi.files.scenario_file`` (format:
``docs/formats.md``); the field metadata below (plain dicts) bounds each value
there. Units SI, frame ENU, priority 1 = highest.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from safetaxi.constants import COORD_MAX_M as COORD_M

from .coordination import CoordinationParams
from .mpc import MpcParams

if TYPE_CHECKING:  # a scenario on a layout only; the graph's packages stay out of every other import
    from .airfield import Airfield
    from .taxi_routing import TaxiRoute

_POINT = {"point": True, "ge": -COORD_M, "le": COORD_M, "unit": "m"}
_NAME = {"name": True}


@dataclass(frozen=True)
class Intersection:
    id: str = field(metadata={**_NAME, "doc": "the conflict zone's name"})
    center: tuple[float, float] = field(metadata={**_POINT, "doc": "its centre [east, north]"})
    radius: float = field(metadata={"gt": 0, "le": COORD_M, "unit": "m", "doc": "its radius"})


@dataclass(frozen=True)
class AircraftSpec:
    id: str = field(metadata={**_NAME, "doc": "the aircraft's name"})
    priority: int = field(metadata={"ge": 1, "le": 1000, "doc": "1 = highest"})
    speed: float = field(metadata={"gt": 0, "le": 10, "unit": "m/s", "doc": "operating speed (<= controller v_max)"})
    length: float = field(metadata={"gt": 0, "le": 10, "unit": "m", "doc": "L of eq. (1), main gear to tail wheel"})
    radius: float = field(metadata={"gt": 0, "le": 10, "unit": "m", "doc": "collision radius"})
    waypoints: tuple[tuple[float, float], ...] = field(metadata={
        **_POINT, "min_len": 2, "max_len": 10_000, "doc": "the route, [[east, north], ...]; no point twice in a row"})
    start_time: float = field(default=0.0, metadata={"ge": 0, "le": 86_400, "unit": "s",
                                                     "doc": "when it starts, scenario time"})
    holding_positions: tuple[tuple[float, float], ...] = field(default=(), metadata={
        **_POINT, "max_len": 1000,
        "doc": "holding positions on the route, [[east, north], ...]: where it waits when it gives way at a conflict "
               "at most planner.hold_reach_sep beyond one"})
    plant: dict[str, float] = field(default_factory=dict, metadata={
        "ge": -1e6, "le": 1e6, "max_len": 100, "doc": "plant-model parameter overrides (HIL), name = value"})


@dataclass(frozen=True)
class ObstacleSpec:
    id: str = field(metadata={**_NAME, "doc": "the obstacle's name"})
    position: tuple[float, float] = field(metadata={**_POINT, "doc": "where it is at t = 0"})
    velocity: tuple[float, float] = field(default=(0.0, 0.0), kw_only=True, metadata={
        "point": True, "ge": -10, "le": 10, "unit": "m/s", "doc": "its constant velocity"})
    radius: float = field(metadata={"gt": 0, "le": 100, "unit": "m", "doc": "its radius"})


@dataclass(frozen=True)
class PlannerParams:
    delta_t_safe: float = field(default=CoordinationParams.delta_t_safe, metadata={
        "ge": 0, "le": 600, "unit": "s", "doc": "between consecutive entries into a conflict zone"})
    accel: float = field(default=0.5, metadata={"gt": 0, "le": 10, "unit": "m/s^2",
                                                "doc": "assumed when estimating ETAs from rest"})
    separation: str = field(default=CoordinationParams.separation, metadata={
        "choices": ("geometry", "delta_t_safe"),
        "doc": "geometry: each conflict's spacing from its geometry; delta_t_safe: the paper's eq. (timeslots)"})
    margin_m: float = field(default=CoordinationParams.margin_m, metadata={
        "ge": 0, "le": 10, "unit": "m", "doc": "added to max(r_i, r_j) + d_safe: the separation of two routes"})
    gap_s: float = field(default=CoordinationParams.gap_s, metadata={
        "ge": 0, "le": 600, "unit": "s", "doc": "a follower is planned at its hold this long after its leader passed the gate"})
    trail_gap_s: float = field(default=CoordinationParams.trail_gap_s, metadata={
        "ge": 0, "le": 600, "unit": "s", "doc": "the same for a follower in-trail (same direction on a shared segment)"})
    hold_reach_sep: float = field(default=CoordinationParams.hold_reach_sep, metadata={
        "ge": 0, "le": 100, "unit": "separations", "doc": (
            "an aircraft that gives way waits at the last holding position on its route at most this many separations "
            "short of the conflict (none of its conflicts in between); else just short of the conflict")})
    replan_tolerance_s: float = field(default=1.5, metadata={
        "gt": 0, "le": 3600, "unit": "s", "doc": "this far behind or ahead of its plan makes the planner re-plan"})
    replan_interval_s: float = field(default=2.0, metadata={
        "gt": 0, "le": 3600, "unit": "s", "doc": "at least this long between two re-plans"})


@dataclass(frozen=True)
class Scenario:
    name: str
    dt: float
    max_time: float
    seed: int
    deadlock_time: float  # s with no aircraft progressing -> deadlock
    goal_tolerance: float  # m
    controller: MpcParams
    max_obstacles: int
    planner: PlannerParams
    intersections: tuple[Intersection, ...]
    aircraft: tuple[AircraftSpec, ...]
    obstacles: tuple[ObstacleSpec, ...]
    airfield: Airfield | None = None  # the layout the routes were found on (a scenario on a layout)
    taxi_routes: tuple[TaxiRoute, ...] = ()  # those routes, one per aircraft routed on it


__all__ = ["AircraftSpec", "Intersection", "ObstacleSpec", "PlannerParams", "Scenario"]
