"""The wait-and-go baseline: stop at every conflict zone's entry, then cross by priority.

Each aircraft tracks a reference that brings it to rest at the entry of the next conflict
zone on its route. Once stopped there (within ``STOP_RADIUS`` of the entry point and slower
than ``STOP_SPEED``) it waits; a zone is granted to one waiting aircraft at a time, when no
granted aircraft is still inside it: highest priority first, ties by the time it stopped, then
by id. The granted aircraft gets a new reference from rest at the entry to rest at the next
zone's entry (or its goal); the zone is free again once it is ``radius`` past the zone's exit.
Same controller and parameters as SAFE-TAXI.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .planner import route_of
from .reference import Reference, route_reference, timing_knots
from .route import Route
from .scenario import AircraftSpec, Scenario

STOP_RADIUS = 0.15  # m
STOP_SPEED = 0.05  # m/s


@dataclass
class _Aircraft:
    spec: AircraftSpec
    route: Route
    zones: list[tuple[str, float, float]]  # (zone id, s_in, s_out) in route order
    next: int = 0  # the next zone to wait at
    waiting_since: float | None = None
    inside: list[tuple[str, float]] = field(default_factory=list)  # granted zones not yet left: (id, s_out)


class WaitAndGo:
    def __init__(self, scenario: Scenario, routes: dict[str, Route] | None = None) -> None:
        self.scenario = scenario
        self.grants: list[str] = []
        self.craft: dict[str, _Aircraft] = {}
        for spec in scenario.aircraft:
            route = routes[spec.id] if routes else route_of(spec, scenario.controller.phi_max)
            zones = []
            for inter in scenario.intersections:
                crossing = route.zone_crossing(np.array(inter.center), inter.radius)
                if crossing is not None:
                    zones.append((inter.id, float(crossing[0]), float(crossing[1])))
            self.craft[spec.id] = _Aircraft(spec, route, sorted(zones, key=lambda z: z[1]))

    def _leg(self, c: _Aircraft, s0: float, t_start: float) -> Reference:
        """From rest at ``s0`` to rest at the next zone's entry (or the goal)."""
        s1 = c.zones[c.next][1] if c.next < len(c.zones) else c.route.length
        part = c.route.between(s0, max(s1, s0 + 1e-3))
        s_k, t_k = timing_knots(part, c.spec.speed, self.scenario.planner.accel, t_start, [])
        return route_reference(part, s_k, t_k, self.scenario.dt, s0=s0)

    def initial_references(self) -> dict[str, Reference]:
        return {a: self._leg(c, 0.0, c.spec.start_time) for a, c in self.craft.items()}

    def reasons(self) -> dict[str, str]:
        return {a: f"waiting at {c.zones[c.next][0]}" for a, c in self.craft.items() if c.waiting_since is not None}

    def update(self, t: float, states: dict[str, np.ndarray]) -> dict[str, Reference]:
        """Advance the stop/grant logic at time t; returns new references for granted aircraft."""
        new: dict[str, Reference] = {}
        for ident, c in self.craft.items():
            x = states[ident]
            s = c.route.project(x[:2])
            c.inside = [(z, s_out) for z, s_out in c.inside if s <= s_out + c.spec.radius]
            if c.waiting_since is None and c.next < len(c.zones):
                entry = c.route.point_at(c.zones[c.next][1])
                if np.linalg.norm(x[:2] - entry) < STOP_RADIUS and abs(x[3]) < STOP_SPEED:
                    c.waiting_since = t
        busy = {z for c in self.craft.values() for z, _ in c.inside}
        for zone in sorted({c.zones[c.next][0] for c in self.craft.values() if c.waiting_since is not None}):
            if zone in busy:
                continue
            waiting = [c for c in self.craft.values() if c.waiting_since is not None and c.zones[c.next][0] == zone]
            c = min(waiting, key=lambda c: (c.spec.priority, c.waiting_since, c.spec.id))
            _z, s_in, s_out = c.zones[c.next]
            c.inside.append((zone, s_out))
            c.waiting_since = None
            c.next += 1
            self.grants.append(c.spec.id)
            busy.add(zone)
            new[c.spec.id] = self._leg(c, s_in, t)
        return new
