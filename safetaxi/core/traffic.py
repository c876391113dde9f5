"""The central half in the loop: one coordination plan for every aircraft that has not
arrived, the releases of its holds as the leaders pass their gates, and the re-plans when an
aircraft falls behind or ahead of its plan. The same code in ``simulate`` and in the SOC (and
the HIL harness's scripted SOC): they feed it positions and speeds and hand out what it says.

Arc lengths here are along each aircraft's *whole* route (from its first waypoint), also
after a re-plan that starts from where it stands; hold indices count within one plan
(``version``). Each aircraft's holds are released from the flight plan it *acts on*: in
``simulate`` every aircraft takes every plan at once (``instant``); in operation an aircraft
takes a plan when its clearance (or amendment) of it was accepted (:meth:`Traffic.take`), and
until then it is released by the holds of the one it has -- an aircraft whose amendment is
late (a slow link) is never left waiting at a hold of a plan it does not know.

Re-plans (:meth:`Traffic.observe`): when some started aircraft is more than
``replan_tolerance_s`` behind or ahead of its plan (a cart made it give way, a hold, a late
approval, a slow plant), at most once every ``replan_interval_s``, those aircraft and every
aircraft their new timing pushes back are timed again from their progress and speed
(:func:`~safetaxi.core.coordination.retime`); the others keep their flight plans (and their
version: only the re-timed ones get an amendment). A re-plan keeps every hold and gate, so who
goes first at every conflict: the aircraft take a new plan one by one (a new clearance each,
over a radio link), and while some still act on the old one, only a plan with the same orders
keeps the two consistent (one that swapped an order would let both of a pair go, or neither).
With the paper's slots (separation "delta_t_safe") a re-plan is a whole coordination from
where every aircraft stands, the orders kept; one that finds no safe timing leaves the plan in
force (its holds keep the order). Newcomers and reroutes are always a whole coordination.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from .coordination import (GEOMETRY, Agent, CoordinationParams, CoordinationPlan, Intersection, Unresolvable,
                           coordinate, retime)
from .order_guard import Coordinator, GuardHold
from .reference import Reference, route_reference
from .route import Route


#: plan versions whose flight plans are kept for :meth:`Traffic.take` (an aircraft whose
#: amendment is on its way still acts on an older one)
KEEP_VERSIONS = 32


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
    holding: tuple[float, ...] = ()  # m: arc lengths of the holding positions on its route, ascending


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
    lateness: dict[str, float] = field(default_factory=dict)  # s, what made it re-plan (when it did)


class Traffic:
    def __init__(self, members: Sequence[Member], intersections: Sequence[Intersection],
                 params: CoordinationParams, *, dt: float, replan_tolerance_s: float,
                 replan_interval_s: float, instant: bool = True) -> None:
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
        self.instant = instant
        self.acting: dict[str, FlightPlan] = {}
        self.flight_plans: dict[str, FlightPlan] = {}
        self._versions: dict[int, dict[str, FlightPlan]] = {}
        agents = [Agent(m.id, m.route, m.priority, m.speed, m.accel, m.radius, m.start_time, holding=m.holding)
                  for m in members]
        self._install(coordinate(agents, self.intersections, params), {a: 0.0 for a in self.members})

    # ------------------------------------------------------------------ the plan in force
    def _install(self, plan: CoordinationPlan, offsets: dict[str, float], changed: set[str] | None = None) -> None:
        """``plan`` in force; the flight plans of the aircraft not ``changed`` (None: all are)
        stay as they are, version included."""
        self.plan, self.offsets = plan, offsets
        self.version += 1
        kept = self.flight_plans if changed is not None else {}
        self.flight_plans = {}
        for a, agent in plan.agents.items():
            if a in kept and a not in changed:
                self.flight_plans[a] = kept[a]
                continue
            off = offsets[a]
            s_k, t_k = plan.knots(a)
            ref = route_reference(agent.route, s_k, t_k, self.dt, v0=agent.v0, s0=off)
            t_plan = np.interp([h.s for h in plan.holds[a]], s_k, t_k).tolist()  # as plan.time_at, at once
            hs = tuple(PlannedHold(k, off + h.s, t_plan[k], h.leader, offsets[h.leader] + h.gate, h.where, h.trail)
                       for k, h in enumerate(plan.holds[a]))
            self.flight_plans[a] = FlightPlan(a, self.version, off, ref, hs)
        self._versions[self.version] = dict(self.flight_plans)
        in_force = {fp.version for fp in self.flight_plans.values()}
        for v in [v for v in self._versions if v <= self.version - KEEP_VERSIONS and v not in in_force]:
            del self._versions[v]
        if self.instant:
            self.acting.update(self.flight_plans)
        self._watch()

    def take(self, aircraft: str, version: int) -> None:
        """``aircraft`` now acts on its flight plan of plan ``version`` (its clearance of it was
        accepted): its holds are released from now on."""
        fp = self._versions.get(version, {}).get(aircraft)
        if fp is None:
            raise KeyError(f"no flight plan of {aircraft} in plan {version} (kept: {sorted(self._versions)})")
        self.acting[aircraft] = fp
        self._watch()

    def _watch(self) -> None:
        """The releases follow the holds each aircraft acts on (the plan it took, maybe older than
        the one in force: gates are arc lengths along whole routes, valid in every version)."""
        for a in [a for a in self.acting if a not in self.members]:
            del self.acting[a]
        holds = {a: [(h.index, h.leader, h.gate, h.trail) for h in fp.holds] for a, fp in self.acting.items()}
        self.coordinator = Coordinator({a: m.route for a, m in self.members.items()}, holds,
                                       progress=dict(self.progress))

    def passing_order(self) -> dict[str, list[str]]:
        return self.plan.passing_order

    # ------------------------------------------------------------------ in the loop
    def observe(self, t: float, positions: Mapping[str, Sequence[float]], speeds: Mapping[str, float],
                arrived: set[str], waiting: set[str] = frozenset()) -> Update:
        """Progress from the positions (ENU m); the holds released now (of the flight plan each
        aircraft acts on); a re-plan if one is due (then ``flight_plans`` hold the new plan)."""
        up = Update(self.coordinator.observe(positions, speeds))
        self.progress = dict(self.coordinator.progress)
        late = self._replan(t, speeds, arrived, waiting)
        if late is not None:
            up = Update(self.coordinator.observe(positions, speeds), replanned=True, lateness=late)
        return up

    def lateness(self, t: float, arrived: set[str], waiting: set[str] = frozenset()) -> dict[str, float]:
        """How far behind (+) or ahead (-) of its plan each started aircraft is, s (one that acts
        on no plan yet -- its clearance still on its way -- or is ``waiting`` for its approval is
        neither: it is planned again when it goes)."""
        out = {}
        for a in self.plan.agents:
            if a in arrived or a in waiting or t < self.members[a].start_time or a not in self.acting:
                continue
            s = self.progress[a] - self.offsets[a]
            out[a] = t - self.plan.time_at(a, s)
        return out

    def released_ahead(self, aircraft: str) -> list[int]:
        """The holds of ``aircraft`` released and not yet passed (what a lost release command
        would leave it waiting at: sent again until it is past)."""
        fp = self.acting.get(aircraft)
        if fp is None:
            return []
        done = self.coordinator.released.get(aircraft, set())
        return [h.index for h in fp.holds if h.index in done and h.s > self.progress[aircraft] - 1e-6]

    def _replan(self, t: float, speeds: Mapping[str, float], arrived: set[str],
                waiting: set[str]) -> dict[str, float] | None:
        """The lateness that made it re-plan, None when it did not."""
        late = self.lateness(t, arrived, waiting)
        off = {a for a, v in late.items() if abs(v) > self.replan_tolerance_s}
        if not off or t - self.last_replan < self.replan_interval_s:
            return None
        return late if self.replan(t, speeds, arrived, off) else None

    def replan(self, t: float, speeds: Mapping[str, float], arrived: set[str], who: set[str] | None = None) -> bool:
        """Time ``who`` (None: every aircraft not arrived) and the aircraft their new timing
        pushes back again now, from their progress and speed, keeping every order (module text);
        False (the plan in force stays) if no timing is safe or none of them is still going."""
        self.last_replan = t
        try:
            if self.params.separation == GEOMETRY:
                if not self._retime(t, speeds, arrived, who):
                    return False
            else:
                self._plan_again(t, speeds, arrived, ())
        except Unresolvable:
            return False  # the plan in force keeps the order with its holds
        self.replans += 1
        return True

    def _retime(self, t: float, speeds: Mapping[str, float], arrived: set[str], who: set[str] | None) -> bool:
        at = {a: (self.progress[a] - self.offsets[a], float(speeds.get(a, 0.0))) for a in self.plan.agents}
        going = [a for a in self.plan.agents
                 if a not in arrived and self.members[a].route.length - self.progress[a] >= 0.05]
        late = going if who is None else [a for a in going if a in who]
        plan, moved = retime(self.plan, late, going, at, t, self.intersections, self.params)
        if not moved:
            return False
        self._install(plan, {**self.offsets, **{a: self.progress[a] for a in moved}}, moved)
        return True

    def admit(self, members: Sequence[Member], t: float, speeds: Mapping[str, float], arrived: set[str]) -> None:
        """New aircraft join: everyone is planned again from now; the orders in force stay and
        at a conflict of a newcomer with an aircraft already planned, the one already planned
        goes first (first come, first served: what it was cleared for does not change).
        :class:`Unresolvable` if that leaves no safe plan (then nothing changes)."""
        known = set(self.members)
        clash = [m.id for m in members if m.id in known]
        if clash:
            raise ValueError(f"already in the traffic: {', '.join(clash)}")
        self.members.update({m.id: m for m in members})
        self.progress.update({m.id: 0.0 for m in members})
        try:
            self._plan_again(t, speeds, arrived, [m.id for m in members])
        except Unresolvable:
            for m in members:
                del self.members[m.id], self.progress[m.id]
            raise

    def replace(self, member: Member, t: float, speeds: Mapping[str, float], arrived: set[str]) -> None:
        """A new route for an aircraft in the traffic (an operator's reroute): it is planned again
        as a newcomer on ``member`` (everyone from now; the orders in force among the others
        stay, at its new conflicts the others go first). :class:`Unresolvable` if that leaves no
        safe plan: then nothing changes (it keeps the flight plan it has)."""
        if member.id not in self.members:
            raise ValueError(f"{member.id} is not in the traffic")
        saved = (dict(self.members), dict(self.progress), dict(self.flight_plans), dict(self.acting),
                 dict(self.plan.agents))
        self.withdraw(member.id)
        try:
            self.admit([member], t, speeds, arrived)
        except Unresolvable:
            self.members, self.progress, self.flight_plans, self.acting, agents = saved
            self.plan.agents.clear()
            self.plan.agents.update(agents)
            raise

    def withdraw(self, aircraft: str) -> None:
        """An aircraft leaves the traffic (it asks afresh from where it stands: :meth:`admit` it
        again); the holds of others on it go with the next plan."""
        self.members.pop(aircraft, None)
        self.progress.pop(aircraft, None)
        self.flight_plans.pop(aircraft, None)
        self.acting.pop(aircraft, None)
        self.plan.agents.pop(aircraft, None)

    def _plan_again(self, t: float, speeds: Mapping[str, float], arrived: set[str], new: Sequence[str]) -> None:
        agents, offsets = [], {}
        for a in [*self.plan.agents, *new]:
            m, s = self.members[a], self.progress[a]
            if a in arrived or m.route.length - s < 0.05:
                continue
            agents.append(Agent(a, m.route.between(s, m.route.length) if s > 0.0 else m.route, m.priority, m.speed,
                                m.accel, m.radius, max(t, m.start_time), max(float(speeds.get(a, 0.0)), 0.0),
                                self._holding_ahead(m, s)))
            offsets[a] = s
        plan = coordinate(agents, self.intersections, self.params, keep=self._in_force(offsets, set(new)))
        self._install(plan, offsets)

    def _holding_ahead(self, m: Member, s: float) -> tuple[float, ...]:
        """``m``'s holding positions from its progress ``s`` on (arc lengths from there); one it
        has stopped just past (within the hold margin) is where it stands."""
        return tuple(max(0.0, h - s) for h in m.holding if h >= s - self.params.hold_margin_m)

    def _in_force(self, offsets: Mapping[str, float], new: set[str]):
        """The leader of each conflict of the plan in force, found again in the re-plan's
        conflicts by the pair and overlapping arc-length ranges: those orders stay; at a
        conflict with a newcomer, the other one leads."""
        old: dict[frozenset[str], list[tuple[dict[str, tuple[float, float]], str]]] = {}  # by pair, in plan order
        for c, lead in zip(self.plan.conflicts, self.plan.leaders):
            ranges = {w: (self.offsets[w] + c.range_of(w)[0], self.offsets[w] + c.range_of(w)[1]) for w in (c.a, c.b)}
            old.setdefault(frozenset((c.a, c.b)), []).append((ranges, lead))

        def keep(c) -> str | None:
            if (c.a in new) != (c.b in new):
                return c.b if c.a in new else c.a
            pair = frozenset((c.a, c.b))
            for ranges, lead in old.get(pair, ()):
                now = {w: (offsets[w] + c.range_of(w)[0], offsets[w] + c.range_of(w)[1]) for w in (c.a, c.b)}
                if all(now[w][0] <= ranges[w][1] + 1e-6 and ranges[w][0] <= now[w][1] + 1e-6 for w in pair):
                    return lead
            return None

        return keep


__all__ = ["Member", "PlannedHold", "FlightPlan", "Update", "Traffic", "KEEP_VERSIONS"]
