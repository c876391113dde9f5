"""The wait-and-go baseline: stop at the conflict-zone entry, then cross by priority.

Each aircraft tracks a reference that brings it to rest at the entry of the
first conflict zone on its route. Once stopped there (within ``STOP_RADIUS``
of the entry point and slower than ``STOP_SPEED``) it waits; the zone is
granted to one waiting aircraft at a time, when no granted aircraft is still
inside it: highest priority first, ties by the time it stopped, then by id.
The granted aircraft gets a new reference from rest at the entry to its goal.
Same controller and parameters as SAFE-TAXI.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .planner import IntersectionPlan, route_of
from .reference import Reference, route_reference, timing_knots
from .route import Route
from .scenario import AircraftSpec, Scenario

STOP_RADIUS = 0.15  # m
STOP_SPEED = 0.05  # m/s


@dataclass
class _Crossing:
    spec: AircraftSpec
    s_in: float
    s_out: float
    state: str = "approach"  # approach -> waiting -> crossing -> clear
    stopped_at: float = np.inf


@dataclass
class WaitAndGo:
    scenario: Scenario
    plan: IntersectionPlan | None
    grants: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._cross: dict[str, _Crossing] = {}
        if self.plan is not None:
            for i, ident in enumerate(self.plan.aircraft):
                spec = next(s for s in self.scenario.aircraft if s.id == ident)
                self._cross[ident] = _Crossing(spec, float(self.plan.s_in[i]), float(self.plan.s_out[i]))

    def initial_references(self, eta_refs: dict[str, Reference]) -> dict[str, Reference]:
        refs = dict(eta_refs)
        for ident, c in self._cross.items():
            approach = route_of(c.spec, self.scenario.controller.phi_max).between(0.0, c.s_in)  # ends at rest at the zone entry
            refs[ident] = self._reference(c.spec, approach, c.spec.start_time)
        return refs

    def _reference(self, spec: AircraftSpec, route: Route, t_start: float) -> Reference:
        s_knots, t_knots = timing_knots(route, spec.speed, self.scenario.planner.accel, t_start, [])
        return route_reference(route, s_knots, t_knots, self.scenario.dt)

    def update(self, t: float, states: dict[str, np.ndarray]) -> dict[str, Reference]:
        """Advance the stop/grant logic at time t; returns new references for granted aircraft."""
        new: dict[str, Reference] = {}
        for ident, c in self._cross.items():
            x = states[ident]
            route = route_of(c.spec, self.scenario.controller.phi_max)
            if c.state == "approach":
                entry = route.point_at(c.s_in)
                if np.linalg.norm(x[:2] - entry) < STOP_RADIUS and abs(x[3]) < STOP_SPEED:
                    c.state, c.stopped_at = "waiting", t
            elif c.state == "crossing" and route.project(x[:2]) > c.s_out + c.spec.radius:
                c.state = "clear"
        busy = any(c.state == "crossing" for c in self._cross.values())
        waiting = [c for c in self._cross.values() if c.state == "waiting"]
        if not busy and waiting:
            c = min(waiting, key=lambda c: (c.spec.priority, c.stopped_at, c.spec.id))
            c.state = "crossing"
            self.grants.append(c.spec.id)
            new[c.spec.id] = self._crossing_reference(c, t)
        return new

    def _crossing_reference(self, c: _Crossing, t: float) -> Reference:
        route = route_of(c.spec, self.scenario.controller.phi_max)
        return self._reference(c.spec, route.between(c.s_in, route.length), t)
