"""The centralized half of SAFE-TAXI: ETA slots -> conflict resolution -> references.

Runs in the SOC for real operations and in the simulator for the paper's
comparison. Each intersection is resolved on its own, as in the paper
(global, multi-intersection resolution is its future work); an aircraft whose
route crosses several intersections takes the delay of each.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .conflict import Resolution, resolve
from .coordination import CoordinationParams
from .coordination import Intersection as CoordIntersection
from .traffic import Member
from .reference import Reference, ZoneTiming, route_reference, timing_knots
from .route import Route, eta
from .scenario import AircraftSpec, Intersection, Scenario


@dataclass(frozen=True)
class IntersectionPlan:
    intersection: Intersection
    aircraft: tuple[str, ...]  # ids of the aircraft whose route crosses the zone
    s_in: np.ndarray  # arc length of zone entry per aircraft, m
    s_out: np.ndarray  # arc length of zone exit, m
    resolution: Resolution

    @property
    def passing_order(self) -> list[str]:
        return [self.aircraft[i] for i in self.resolution.order]

    def delay(self, aircraft_id: str) -> float:
        i = self.aircraft.index(aircraft_id)
        return float(self.resolution.t_in[i] - self.resolution.eta_in[i])


TURN_RADIUS_FACTOR = 1.5  # corners are rounded to 1.5 x the aircraft's minimum turn radius L / tan(phi_max)


def route_through(points, length: float, phi_max: float) -> Route:
    """The route through waypoints (ENU m), repeated points dropped, corners rounded to
    ``TURN_RADIUS_FACTOR`` x the minimum turn radius ``length / tan(phi_max)``: what the
    planner plans along and what a companion rebuilds from a clearance's waypoints."""
    pts = np.asarray(points, float).reshape(-1, 2)
    keep = [0] + [i for i in range(1, len(pts)) if np.linalg.norm(pts[i] - pts[i - 1]) > 1e-6]
    return Route(pts[keep]).rounded(TURN_RADIUS_FACTOR * length / np.tan(phi_max))


def route_of(spec: AircraftSpec, phi_max: float) -> Route:
    """The route an aircraft is planned along (:func:`route_through` its waypoints)."""
    return route_through(spec.waypoints, spec.length, phi_max)


def plan_intersections(scenario: Scenario) -> list[IntersectionPlan]:
    """ETA slots of every aircraft at every intersection, resolved by Alg. 1."""
    acc = scenario.planner.accel
    plans = []
    for inter in scenario.intersections:
        ids, s_in, s_out, t_in, t_out, prio = [], [], [], [], [], []
        for spec in scenario.aircraft:
            crossing = route_of(spec, scenario.controller.phi_max).zone_crossing(np.array(inter.center), inter.radius)
            if crossing is None:
                continue
            ids.append(spec.id)
            s_in.append(crossing[0])
            s_out.append(crossing[1])
            t_in.append(float(eta(crossing[0], spec.speed, acc, spec.start_time)))
            t_out.append(float(eta(crossing[1], spec.speed, acc, spec.start_time)))
            prio.append(spec.priority)
        if not ids:
            continue
        res = resolve(np.array(t_in), np.array(t_out), np.array(prio), scenario.planner.delta_t_safe, scenario.seed)
        plans.append(IntersectionPlan(inter, tuple(ids), np.array(s_in), np.array(s_out), res))
    return plans


def zone_timings(spec: AircraftSpec, plans: list[IntersectionPlan], resolved: bool) -> list[ZoneTiming]:
    out = []
    for plan in plans:
        if spec.id in plan.aircraft:
            i = plan.aircraft.index(spec.id)
            delay = plan.delay(spec.id) if resolved else 0.0
            out.append(ZoneTiming(float(plan.s_in[i]), float(plan.s_out[i]), delay))
    return out


def reference_for(spec: AircraftSpec, scenario: Scenario, zones: list[ZoneTiming]) -> Reference:
    route = route_of(spec, scenario.controller.phi_max)
    s_knots, t_knots = timing_knots(route, spec.speed, scenario.planner.accel, spec.start_time, zones)
    return route_reference(route, s_knots, t_knots, scenario.dt)


def safetaxi_references(scenario: Scenario, plans: list[IntersectionPlan]) -> dict[str, Reference]:
    """Conflict-aware references: the resolved slot times as boundary conditions."""
    return {s.id: reference_for(s, scenario, zone_timings(s, plans, resolved=True)) for s in scenario.aircraft}


def eta_references(scenario: Scenario, plans: list[IntersectionPlan]) -> dict[str, Reference]:
    """References at each aircraft's own ETA (no conflict resolution): the naive baseline."""
    return {s.id: reference_for(s, scenario, zone_timings(s, plans, resolved=False)) for s in scenario.aircraft}


# ------------------------------------------------------------------ whole-route coordination
def coordination_params(scenario: Scenario) -> CoordinationParams:
    p = scenario.planner
    return CoordinationParams(d_safe=scenario.controller.d_safe, margin_m=p.margin_m, gap_s=p.gap_s,
                              trail_gap_s=p.trail_gap_s, hold_reach_sep=p.hold_reach_sep, separation=p.separation,
                              delta_t_safe=p.delta_t_safe, seed=scenario.seed)


def intersections_of(scenario: Scenario) -> list[CoordIntersection]:
    return [CoordIntersection(i.id, tuple(i.center), i.radius) for i in scenario.intersections]


def holding_arcs(route: Route, positions) -> tuple[float, ...]:
    """Arc lengths along ``route`` (m, ascending) of holding positions on it (ENU m): where the
    coordination may make the aircraft wait (:attr:`safetaxi.core.coordination.Agent.holding`)."""
    return tuple(sorted(float(route.project(np.asarray(p, float))) for p in positions))


def members_of(scenario: Scenario) -> list[Member]:
    """Every aircraft of a scenario as the traffic plans it: its whole route, from its start."""
    phi = scenario.controller.phi_max
    out = []
    for s in scenario.aircraft:
        route = route_of(s, phi)
        out.append(Member(s.id, route, s.priority, s.speed, scenario.planner.accel, s.radius, s.start_time,
                          holding_arcs(route, s.holding_positions)))
    return out
