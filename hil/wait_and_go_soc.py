"""The SOC's side of wait-and-go in a HIL run: the approach clearances are the plan's;
then one crossing clearance at a time, by priority, once the granted aircraft is clear
of the zone (the truth the SOC also sees through mocap).

An aircraft is ``waiting`` once it rests (slower than ``STOP_SPEED``) within
``STOP_RADIUS`` of its zone entry; the waiting one with the highest priority (then the
earliest to stop, then the id) is granted its crossing, which starts 0.5 s later (upload
and approval take ~0.2 s), and is ``clear`` once past its zone exit by its radius.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from safetaxi.core.planner import route_of
from safetaxi.core.scenario import Scenario

from .scenario_run import Plan, crossing_clearance

GRANT_LEAD_S = 0.5


class WaitAndGoSoc:
    """Grants the zone of the plan's first intersection (module text).

    ``aircraft``: by id, each with ``spec``, ``state`` (plant truth), ``system_id`` and
    ``op`` (the scripted SOC link that uploads a clearance: ``set_clearance``)."""

    STOP_RADIUS, STOP_SPEED = 0.15, 0.05

    def __init__(self, scenario: Scenario, plan: Plan, aircraft: Mapping[str, Any]) -> None:
        self.scenario = scenario
        self.epoch = plan.epoch
        self.aircraft = aircraft
        self.plan = plan.intersections[0] if plan.intersections else None
        self.zone = self.plan.intersection.id if self.plan else ""
        self.grants: list[str] = []
        self.state: dict[str, str] = {}
        self.stopped_at: dict[str, float] = {}
        self.routes = {}
        if self.plan is not None:
            for i, aid in enumerate(self.plan.aircraft):
                spec = aircraft[aid].spec
                self.routes[aid] = (route_of(spec, scenario.controller.phi_max),
                                    float(self.plan.s_in[i]), float(self.plan.s_out[i]))
                self.state[aid] = "approach"

    def update(self, t: float) -> None:
        """At scenario time t (the harness calls it on the 0.1 s grid)."""
        if self.plan is None:
            return
        self._advance(t)
        if any(s == "crossing" for s in self.state.values()):
            return
        waiting = [aid for aid, s in self.state.items() if s == "waiting"]
        if waiting:
            self._grant(min(waiting, key=lambda i: (self.aircraft[i].spec.priority, self.stopped_at[i], i)), t)

    def _advance(self, t: float) -> None:
        for aid, st in self.state.items():
            a = self.aircraft[aid]
            route, s_in, s_out = self.routes[aid]
            p = np.array(a.state[:2])
            if st == "approach":
                if np.linalg.norm(p - route.point_at(s_in)) < self.STOP_RADIUS and abs(a.state[3]) < self.STOP_SPEED:
                    self.state[aid], self.stopped_at[aid] = "waiting", t
            elif st == "crossing" and route.project(p) > s_out + a.spec.radius:
                self.state[aid] = "clear"

    def _grant(self, aid: str, t: float) -> None:
        self.state[aid] = "crossing"
        self.grants.append(aid)
        a = self.aircraft[aid]
        _route, s_in, _ = self.routes[aid]
        c = crossing_clearance(self.scenario, a.spec, s_in, t + GRANT_LEAD_S, self.epoch, a.system_id,
                               clearance_id=len(self.grants) + 1)
        a.op.set_clearance(c)


__all__ = ["WaitAndGoSoc"]
