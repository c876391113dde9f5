"""Scenario files: the TOML contract other tools write (see README, "Scenario files").

Parsing and validation are pure (a dict in, a ``Scenario`` out); reading the
file is ``safetaxi.files.scenario_file.load_scenario``. Every problem raises
``ScenarioError`` naming the source, the key and the problem.

Units SI, frame ENU, priority 1 = highest.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .mpc import MpcParams


class ScenarioError(ValueError):
    def __init__(self, source: str, key: str, problem: str) -> None:
        super().__init__(f"{source}: {key}: {problem}")
        self.source, self.key, self.problem = source, key, problem


@dataclass(frozen=True)
class Intersection:
    id: str
    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class AircraftSpec:
    id: str
    priority: int
    speed: float  # operating speed, m/s
    length: float  # L of eq. (1), m
    radius: float  # collision radius, m
    waypoints: tuple[tuple[float, float], ...]
    start_time: float = 0.0
    plant: dict[str, float] = field(default_factory=dict)  # plant-model overrides (HIL)


@dataclass(frozen=True)
class ObstacleSpec:
    id: str
    position: tuple[float, float]
    velocity: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class PlannerParams:
    delta_t_safe: float = 2.5  # s between consecutive entries into a conflict zone (separation "delta_t_safe")
    accel: float = 0.5  # m/s^2 assumed when estimating ETAs from rest
    separation: str = "geometry"  # "geometry" (from each conflict's geometry) or "delta_t_safe" (the paper's eq.)
    margin_m: float = 0.15  # m added to max(r_i, r_j) + d_safe: the separation of two routes
    gap_s: float = 1.0  # s a follower is planned to reach its hold after its leader passed the gate
    trail_gap_s: float = 0.6  # s the same for a follower in-trail (same direction on a shared segment)
    replan_tolerance_s: float = 1.5  # s behind or ahead of its plan that makes the planner re-plan
    replan_interval_s: float = 2.0  # s at least between two re-plans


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


# -- field readers ----------------------------------------------------------

class _Table:
    """Reads keys from one TOML table, tracking which were used to reject unknown ones."""

    def __init__(self, data: Any, source: str, where: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(source, where, f"must be a table, got {type(data).__name__}")
        self.data, self.source, self.where = data, source, where
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def _get(self, name, required, default):
        self.used.add(name)
        if name not in self.data:
            if required:
                raise ScenarioError(self.source, self.key(name), "missing")
            return default, False
        return self.data[name], True

    def number(self, name, default=None, required=False, positive=False, nonneg=False) -> float:
        value, present = self._get(name, required, default)
        if not present:
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(self.source, self.key(name), f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(self.source, self.key(name), "must be finite")
        if positive and value <= 0:
            raise ScenarioError(self.source, self.key(name), f"must be > 0, got {value}")
        if nonneg and value < 0:
            raise ScenarioError(self.source, self.key(name), f"must be >= 0, got {value}")
        return value

    def integer(self, name, default=None, required=False, minimum=None) -> int:
        value, present = self._get(name, required, default)
        if not present:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(self.source, self.key(name), f"must be an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise ScenarioError(self.source, self.key(name), f"must be >= {minimum}, got {value}")
        return value

    def string(self, name, default=None, required=False) -> str:
        value, present = self._get(name, required, default)
        if not present:
            return value
        if isinstance(value, bool) or not isinstance(value, (str, int)):
            raise ScenarioError(self.source, self.key(name), f"must be a string, got {value!r}")
        value = str(value)
        if not value.strip():
            raise ScenarioError(self.source, self.key(name), "must not be empty")
        return value

    def vector(self, name, size, default=None, required=False, positive=False) -> tuple[float, ...]:
        value, present = self._get(name, required, default)
        if not present:
            return value
        if not isinstance(value, list) or len(value) != size:
            raise ScenarioError(self.source, self.key(name), f"must be a list of {size} numbers, got {value!r}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ScenarioError(self.source, self.key(name), f"must hold finite numbers, got {v!r}")
            if positive and v <= 0:
                raise ScenarioError(self.source, self.key(name), f"entries must be > 0, got {v}")
            out.append(float(v))
        return tuple(out)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ScenarioError(self.source, self.key(unknown[0]), "unknown key")


def _tables(data: dict, name: str, source: str) -> list[Any]:
    value = data.get(name, [])
    if not isinstance(value, list):
        raise ScenarioError(source, name, "must be an array of tables ([[%s]])" % name)
    return value


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    top = _Table(data, source, "")
    for name in ("scenario", "controller", "planner", "intersection", "aircraft", "obstacle"):
        top.used.add(name)
    top.done()
    if "scenario" not in data:
        raise ScenarioError(source, "scenario", "missing")

    sc = _Table(data["scenario"], source, "scenario")
    name = sc.string("name", required=True)
    dt = sc.number("dt", 0.1, positive=True)
    max_time = sc.number("max_time", 60.0, positive=True)
    seed = sc.integer("seed", 0)
    deadlock_time = sc.number("deadlock_time", 5.0, positive=True)
    goal_tolerance = sc.number("goal_tolerance", 0.15, positive=True)
    sc.done()

    defaults = MpcParams()
    ct = _Table(data.get("controller", {}), source, "controller")
    controller = MpcParams(
        dt=dt,
        horizon=ct.integer("horizon", defaults.horizon, minimum=1),
        gamma=ct.number("gamma", defaults.gamma, positive=True),
        d_safe=ct.number("d_safe", defaults.d_safe, nonneg=True),
        q=ct.vector("q", 4, defaults.q),
        r=ct.vector("r", 2, defaults.r, positive=True),
        p=ct.vector("p", 4, defaults.p),
        phi_max=ct.number("phi_max", defaults.phi_max, positive=True),
        beta_max=ct.number("beta_max", defaults.beta_max, positive=True),
        v_min=ct.number("v_min", defaults.v_min),
        v_max=ct.number("v_max", defaults.v_max, positive=True),
        max_iter=ct.integer("max_iter", defaults.max_iter, minimum=1),
        tol=ct.number("tol", defaults.tol, positive=True),
    )
    max_obstacles = ct.integer("max_obstacles", 8, minimum=0)
    ct.done()
    if controller.gamma > 1:
        raise ScenarioError(source, "controller.gamma", f"must be in (0, 1], got {controller.gamma}")
    if controller.phi_max >= math.pi / 2:
        raise ScenarioError(source, "controller.phi_max", "must be below pi/2")
    if controller.v_min > controller.v_max:
        raise ScenarioError(source, "controller.v_min", "must not exceed controller.v_max")
    if any(w < 0 for w in controller.q) or (controller.p and any(w < 0 for w in controller.p)):
        raise ScenarioError(source, "controller.q", "weights must be >= 0")

    pt = _Table(data.get("planner", {}), source, "planner")
    planner = PlannerParams(
        delta_t_safe=pt.number("delta_t_safe", PlannerParams.delta_t_safe, nonneg=True),
        accel=pt.number("accel", PlannerParams.accel, positive=True),
        separation=pt.string("separation", PlannerParams.separation),
        margin_m=pt.number("margin_m", PlannerParams.margin_m, nonneg=True),
        gap_s=pt.number("gap_s", PlannerParams.gap_s, nonneg=True),
        trail_gap_s=pt.number("trail_gap_s", PlannerParams.trail_gap_s, nonneg=True),
        replan_tolerance_s=pt.number("replan_tolerance_s", PlannerParams.replan_tolerance_s, positive=True),
        replan_interval_s=pt.number("replan_interval_s", PlannerParams.replan_interval_s, positive=True),
    )
    if planner.separation not in ("geometry", "delta_t_safe"):
        raise ScenarioError(source, "planner.separation", f"{planner.separation!r}: use \"geometry\" or \"delta_t_safe\"")
    pt.done()

    intersections = []
    for i, raw in enumerate(_tables(data, "intersection", source)):
        t = _Table(raw, source, f"intersection[{i}]")
        intersections.append(Intersection(t.string("id", required=True), t.vector("center", 2, required=True), t.number("radius", required=True, positive=True)))
        t.done()

    aircraft = []
    raw_aircraft = _tables(data, "aircraft", source)
    if not raw_aircraft:
        raise ScenarioError(source, "aircraft", "at least one [[aircraft]] is required")
    for i, raw in enumerate(raw_aircraft):
        t = _Table(raw, source, f"aircraft[{i}]")
        ident = t.string("id", required=True)
        wps = _waypoints(t, source)
        plant = _plant(t, source)
        spec = AircraftSpec(
            id=ident,
            priority=t.integer("priority", required=True, minimum=1),
            speed=t.number("speed", required=True, positive=True),
            length=t.number("length", required=True, positive=True),
            radius=t.number("radius", required=True, positive=True),
            waypoints=wps,
            start_time=t.number("start_time", 0.0, nonneg=True),
            plant=plant,
        )
        t.done()
        if spec.speed > controller.v_max:
            raise ScenarioError(source, f"aircraft[{i}].speed", f"{spec.speed} exceeds controller.v_max {controller.v_max}")
        if controller.d_safe <= spec.radius:
            raise ScenarioError(
                source, "controller.d_safe",
                f"{controller.d_safe} must exceed aircraft '{ident}' radius {spec.radius} "
                "(d_safe is measured from the aircraft's reference point)",
            )
        aircraft.append(spec)

    obstacles = []
    for i, raw in enumerate(_tables(data, "obstacle", source)):
        t = _Table(raw, source, f"obstacle[{i}]")
        obstacles.append(ObstacleSpec(t.string("id", required=True), t.vector("position", 2, required=True), t.vector("velocity", 2, (0.0, 0.0)), t.number("radius", required=True, positive=True)))
        t.done()

    for kind, items in (("intersection", intersections), ("aircraft", aircraft), ("obstacle", obstacles)):
        seen = set()
        for i, item in enumerate(items):
            if item.id in seen:
                raise ScenarioError(source, f"{kind}[{i}].id", f"duplicate id {item.id!r}")
            seen.add(item.id)
    _check_start_clear(aircraft, obstacles, source)
    return Scenario(name, dt, max_time, seed, deadlock_time, goal_tolerance, controller, max_obstacles, planner,
                    tuple(intersections), tuple(aircraft), tuple(obstacles))


def _waypoints(t: _Table, source: str) -> tuple[tuple[float, float], ...]:
    value, _ = t._get("waypoints", True, None)
    key = t.key("waypoints")
    if not isinstance(value, list) or len(value) < 2:
        raise ScenarioError(source, key, "needs at least two [x, y] waypoints")
    out = []
    for k, wp in enumerate(value):
        if not (isinstance(wp, list) and len(wp) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in wp)):
            raise ScenarioError(source, f"{key}[{k}]", f"must be [x, y] with finite numbers, got {wp!r}")
        out.append((float(wp[0]), float(wp[1])))
    for k in range(1, len(out)):
        if math.dist(out[k], out[k - 1]) < 1e-6:
            raise ScenarioError(source, f"{key}[{k}]", "repeats the previous waypoint")
    return tuple(out)


def _plant(t: _Table, source: str) -> dict[str, float]:
    value, present = t._get("plant", False, {})
    if not present:
        return {}
    if not isinstance(value, dict):
        raise ScenarioError(source, t.key("plant"), "must be a table of numbers")
    for k, v in value.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ScenarioError(source, f"{t.key('plant')}.{k}", f"must be a finite number, got {v!r}")
    return {k: float(v) for k, v in value.items()}


def _check_start_clear(aircraft, obstacles, source) -> None:
    bodies = [(f"aircraft '{a.id}'", np.array(a.waypoints[0]), a.radius) for a in aircraft]
    bodies += [(f"obstacle '{o.id}'", np.array(o.position), o.radius) for o in obstacles]
    for i in range(len(aircraft)):
        for j in range(i + 1, len(bodies)):
            gap = float(np.linalg.norm(bodies[i][1] - bodies[j][1])) - bodies[i][2] - bodies[j][2]
            if gap < 0:
                raise ScenarioError(source, f"aircraft[{i}].waypoints[0]",
                                    f"{bodies[i][0]} starts in collision with {bodies[j][0]} (overlap {-gap:.3f} m)")


__all__ = [
    "AircraftSpec", "Intersection", "ObstacleSpec", "PlannerParams", "Scenario", "ScenarioError", "parse_scenario",
]
