"""The central half in the loop: one coordination plan for every aircraft that has not
arrived, the releases of its holds as the leaders pass their gates, and the re-plans when an
aircraft falls behind or ahead of its plan. The same code in ``simulate`` and in the SOC (and
the HIL harness's scripted SOC): they feed it positions and speeds and hand out what it says.

Arc lengths here are along each aircraft's *whole* route (from its first waypoint), also
after a re-plan that starts from where it stands; hold indices count within one plan
(``version``): a release names the version and the index.

Re-plans (:meth:`Traffic.observe`): when some started aircraft is more than
``replan_tolerance_s`` behind or ahead of its plan (a cart made it give way, a hold, a late
approval, a slow plant), at most once every ``replan_interval_s``, every aircraft not arrived
is planned again from its progress and speed. A re-plan re-times; it keeps who goes first at
every conflict: the aircraft take a new plan one by one (a new clearance each, over a radio
link), and while some still act on the old one, only a plan with the same orders keeps the
two consistent (one that swapped an order would let both of a pair go, or neither). A re-plan
that finds no safe timing leaves the plan in force (its holds keep the order).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from .coordination import Agent, CoordinationParams, CoordinationPlan, Intersection, Unresolvable, coordinate
from .order_guard import Coordinator, GuardHold
from .reference import Reference, route_reference
from .route import Route


@dataclass(frozen=True)
class Member:
    """An aircraft in the traffic: its whole route and how it is planned."""

    id: str
    route: Route
    priority: int
    speed: float  # m/s
    accel: float  # m/s^2
    radius: float  # m
    start_time: float = 0.0  # s


@dataclass(frozen=True)
class PlannedHold:
    """Hold ``index`` of plan ``version``: the aircraft holds at arc length ``s`` (planned to get
    there at ``t_plan``) until ``leader`` is past ``gate`` of its own route."""

    index: int
    s: float
    t_plan: float
    leader: str
    gate: float
    where: tuple[float, float]  # ENU m
    trail: bool = False  # in-trail: released when the moving leader is about to pass the gate

    @property
    def guard_hold(self) -> GuardHold:
        return GuardHold(self.index, self.s, self.t_plan)


@dataclass(frozen=True)
class FlightPlan:
    """What one aircraft is to do under plan ``version``: its planned reference (arc lengths
    along the whole route, from ``s0``) and its holds."""

    aircraft: str
    version: int
    s0: float
    reference: Reference
    holds: tuple[PlannedHold, ...]


@dataclass
class Update:
    releases: dict[str, list[int]] = field(default_factory=dict)  # aircraft -> hold indices released now
    replanned: bool = False


class Traffic:
    def __init__(self, members: Sequence[Member], intersections: Sequence[Intersection],
                 params: CoordinationParams, *, dt: float, replan_tolerance_s: float,
                 replan_interval_s: float) -> None:
        self.members = {m.id: m for m in members}
        self.intersections = list(intersections)
        self.params = params
        self.dt = dt
        self.replan_tolerance_s = replan_tolerance_s
        self.replan_interval_s = replan_interval_s
        self.version = 0
        self.replans = 0
        self.last_replan = -math.inf
        self.progress = {a: 0.0 for a in self.members}
        agents = [Agent(m.id, m.route, m.priority, m.speed, m.accel, m.radius, m.start_time) for m in members]
        self._install(coordinate(agents, self.intersections, params), {a: 0.0 for a in self.members})

    # ------------------------------------------------------------------ the plan in force
    def _install(self, plan: CoordinationPlan, offsets: dict[str, float]) -> None:
        self.plan, self.offsets = plan, offsets
        self.version += 1
        self.flight_plans: dict[str, FlightPlan] = {}
        holds: dict[str, list[tuple[int, str, float]]] = {}
        for a, agent in plan.agents.items():
            off = offsets[a]
            s_k, t_k = plan.knots(a)
            ref = route_reference(agent.route, s_k, t_k, self.dt, v0=agent.v0, s0=off)
            hs = tuple(PlannedHold(k, off + h.s, plan.time_at(a, h.s), h.leader, offsets[h.leader] + h.gate, h.where,
                                   h.trail) for k, h in enumerate(plan.holds[a]))
            self.flight_plans[a] = FlightPlan(a, self.version, off, ref, hs)
            holds[a] = [(h.index, h.leader, h.gate, h.trail) for h in hs]
        self.coordinator = Coordinator({a: m.route for a, m in self.members.items()}, holds,
                                       progress=dict(self.progress))

    def passing_order(self) -> dict[str, list[str]]:
        return self.plan.passing_order

    # ------------------------------------------------------------------ in the loop
    def observe(self, t: float, positions: Mapping[str, Sequence[float]], speeds: Mapping[str, float],
                arrived: set[str]) -> Update:
        """Progress from the positions (ENU m); the holds released now; a re-plan if one is due
        (then ``flight_plans`` hold the new plan, and releases refer to it)."""
        up = Update(self.coordinator.observe(positions, speeds))
        self.progress = dict(self.coordinator.progress)
        if self._replan(t, speeds, arrived):
            up = Update(self.coordinator.observe(positions, speeds), replanned=True)
        return up

    def lateness(self, t: float, arrived: set[str]) -> dict[str, float]:
        """How far behind (+) or ahead (-) of its plan each started aircraft is, s."""
        out = {}
        for a in self.plan.agents:
            if a in arrived or t < self.members[a].start_time:
                continue
            s = self.progress[a] - self.offsets[a]
            out[a] = t - self.plan.time_at(a, s)
        return out

    def released_ahead(self, aircraft: str) -> list[int]:
        """The holds of ``aircraft`` released and not yet passed (what a lost release command
        would leave it waiting at: sent again until it is past)."""
        fp = self.flight_plans.get(aircraft)
        if fp is None:
            return []
        done = self.coordinator.released.get(aircraft, set())
        return [h.index for h in fp.holds if h.index in done and h.s > self.progress[aircraft] - 1e-6]

    def _replan(self, t: float, speeds: Mapping[str, float], arrived: set[str]) -> bool:
        late = self.lateness(t, arrived)
        if not late or max(abs(v) for v in late.values()) <= self.replan_tolerance_s:
            return False
        if t - self.last_replan < self.replan_interval_s:
            return False
        return self.replan(t, speeds, arrived)

    def replan(self, t: float, speeds: Mapping[str, float], arrived: set[str]) -> bool:
        """Plan every aircraft not arrived again now, from its progress and speed, keeping every
        order (module text); False (the plan in force stays) if no timing is safe."""
        self.last_replan = t
        agents, offsets = [], {}
        for a in self.plan.agents:
            m, s = self.members[a], self.progress[a]
            if a in arrived or m.route.length - s < 0.05:
                continue
            agents.append(Agent(a, m.route.between(s, m.route.length), m.priority, m.speed, m.accel, m.radius,
                                max(t, m.start_time), max(float(speeds.get(a, 0.0)), 0.0)))
            offsets[a] = s
        try:
            plan = coordinate(agents, self.intersections, self.params, keep=self._in_force(offsets))
        except Unresolvable:
            return False  # the plan in force keeps the order with its holds
        self.replans += 1
        self._install(plan, offsets)
        return True

    def _in_force(self, offsets: Mapping[str, float]):
        """The leader of each conflict of the plan in force, found again in the re-plan's
        conflicts by the pair and overlapping arc-length ranges: those orders stay."""
        old = []
        for c, lead in zip(self.plan.conflicts, self.plan.leaders):
            ranges = {w: (self.offsets[w] + c.range_of(w)[0], self.offsets[w] + c.range_of(w)[1]) for w in (c.a, c.b)}
            old.append((frozenset((c.a, c.b)), ranges, lead))

        def keep(c) -> str | None:
            for pair, ranges, lead in old:
                if pair != frozenset((c.a, c.b)):
                    continue
                new = {w: (offsets[w] + c.range_of(w)[0], offsets[w] + c.range_of(w)[1]) for w in (c.a, c.b)}
                if all(new[w][0] <= ranges[w][1] + 1e-6 and ranges[w][0] <= new[w][1] + 1e-6 for w in pair):
                    return lead
            return None

        return keep


__all__ = ["Member", "PlannedHold", "FlightPlan", "Update", "Traffic"]
