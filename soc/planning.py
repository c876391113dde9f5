"""The SOC's planning: the core's traffic (:class:`safetaxi.core.traffic.Traffic`, the one
``simulate`` runs) -> per-aircraft clearances, the releases of their holds and the re-plans,
and the A-SMGCS-style monitoring of what the aircraft then do.

Planning (:class:`TrafficPlanner`)
----------------------------------
One traffic holds every aircraft that holds or awaits a clearance; its time is seconds after
``base`` (Unix). The aircraft whose clearance requests are planned together (a batch) start
at ``epoch + start_delay_s`` (plus their route's own start time), each on the map's route or,
when it asked from somewhere along it (e.g. restarted mid-route), on the rest of it from
there. The first batch makes the traffic; a later one joins it (:meth:`Traffic.admit`): the
orders in force stay, and the aircraft already planned go first at their conflicts with the
newcomers, so no clearance already given changes its order. A batch no order of passing makes
safe is refused with the reason (:class:`safetaxi.core.coordination.Unresolvable`).

Each aircraft's clearance is its flight plan, translated by the shared code
(:func:`safetaxi.wire.mavlink.flight_plan.clearance_of`): the route's corners plus a point at
each hold and conflict-zone entry and exit, timed by the plan's reference; one slot per
intersection; its holds, each with the aircraft it waits for. Every re-plan of the traffic (a
batch joining, an aircraft late or early beyond ``replan_tolerance_s``) makes a new version of
every flight plan: the clearances are then amended (:meth:`amendment`).

Monitoring (:class:`Monitor`), alerts raised once when their condition starts and cleared when
it ends:

* ``off_route``: a taxiing aircraft farther than ``route_tolerance_m`` from
  its cleared (rounded) route;
* ``off_slot``: an aircraft inside an intersection's zone outside its slot by
  more than ``slot_tolerance_s``;
* ``lost_link``: no message from a known aircraft for ``link_timeout_s``;
* ``failsafe``: the aircraft reports its failsafe state (HEARTBEAT
  custom_mode / NAMED_VALUE_FLOAT ``state`` = 6) or a STATUSTEXT of severity
  CRITICAL or worse.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from safetaxi.core.coordination import Unresolvable
from safetaxi.core.planner import coordination_params, holding_arcs, intersections_of, route_through
from safetaxi.core.route import Route, eta
from safetaxi.core.scenario import Scenario
from safetaxi.core.traffic import Member, Traffic, Update
from safetaxi.wire.mavlink.clearance import TaxiClearance
from safetaxi.wire.mavlink.dialect import TaxiState
from safetaxi.wire.mavlink.flight_plan import clearance_of, corners_ahead, time_at

MAX_CLEARANCE_ID = 16_777_215


@dataclass
class PlannedClearance:
    aircraft: str
    system_id: int
    clearance: TaxiClearance
    route: Route  # rounded, as planned (ENU)
    version: int  # the traffic's plan version it was made from

    @property
    def epoch(self) -> float:
        return self.clearance.epoch

    def slot_unix(self, intersection_id: int) -> tuple[float, float] | None:
        for s in self.clearance.slots:
            if s.intersection_id == intersection_id:
                return self.epoch + s.t_in, self.epoch + s.t_out
        return None

    def to_json(self) -> dict[str, Any]:
        c = self.clearance
        return {
            "aircraft": self.aircraft, "system_id": self.system_id, "clearance_id": c.clearance_id,
            "epoch": c.epoch, "amends": c.amends, "version": self.version,
            "waypoints": [[w.east, w.north, w.t] for w in c.waypoints],
            "slots": [[s.intersection_id, s.t_in, s.t_out] for s in c.slots],
            "holds": [[h.index, h.east, h.north, h.t, h.leader] for h in c.holds],
            "route": self.route.points[:: max(1, len(self.route.points) // 100)].round(3).tolist()
            + [self.route.points[-1].round(3).tolist()],
        }


@dataclass
class IntersectionSchedule:
    """One intersection in the plan in force: the aircraft through it, their slots at their own
    ETA and as planned (s after the plan's epoch), the order, the conflicts and who leads."""

    index: int
    id: str
    aircraft: list[str]
    eta_in: list[float]
    eta_out: list[float]
    t_in: list[float]
    t_out: list[float]
    order: list[str]
    conflict_edges: list[tuple[str, str]]
    priority_edges: list[tuple[str, str]]  # (leader, follower)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class PlanResult:
    epoch: float  # Unix: the schedules' time 0
    clearances: dict[str, PlannedClearance]
    schedules: list[IntersectionSchedule]

    def to_json(self) -> dict[str, Any]:
        return {"epoch": self.epoch, "schedules": [s.to_json() for s in self.schedules],
                "clearances": {k: v.to_json() for k, v in self.clearances.items()}}


class TrafficPlanner:
    """The SOC's traffic and the clearances of its flight plans (module text)."""

    def __init__(self, scenario: Scenario, system_ids: dict[str, int], *, start_delay_s: float = 5.0) -> None:
        missing = [a for a in system_ids if a not in {s.id for s in scenario.aircraft}]
        if missing:
            raise ValueError(f"no route in the map for aircraft {', '.join(missing)}")
        self.scenario = scenario
        self.system_ids = dict(system_ids)
        self.start_delay_s = float(start_delay_s)
        self.specs = {s.id: s for s in scenario.aircraft}
        self.traffic: Traffic | None = None
        self.base: float | None = None  # Unix time of the traffic's time 0
        self.corners: dict[str, list[tuple[float, float]]] = {}  # each member's waypoints
        self.done: set[str] = set()  # members not planned for any more (arrived, aborted, ...)
        self.last: PlanResult | None = None

    def t(self, unix: float) -> float:
        assert self.base is not None
        return unix - self.base

    def set_route(self, aircraft: str, waypoints: Sequence[tuple[float, float]],
                  holding_positions: Sequence[tuple[float, float]] = ()) -> None:
        """A new route for an aircraft not in the traffic (a reroute), with the holding positions
        on it (ENU m): it is planned along it when it next asks."""
        if self.traffic is not None and aircraft in self.traffic.members and aircraft not in self.done:
            raise ValueError(f"{aircraft} is planned in the traffic: its clearance must end first")
        self.specs[aircraft] = dataclasses.replace(self.specs[aircraft], waypoints=tuple(map(tuple, waypoints)),
                                                   holding_positions=tuple(map(tuple, holding_positions)))

    def in_traffic(self, aircraft: str) -> bool:
        """Whether the aircraft is planned for (it holds or awaits a clearance of the traffic)."""
        return self.traffic is not None and aircraft in self.traffic.members and aircraft not in self.done

    def reroute(self, aircraft: str, waypoints: Sequence[tuple[float, float]], *, epoch: float,
                clearance_id: int, speeds: Mapping[str, float],
                holding_positions: Sequence[tuple[float, float]] = ()) -> PlannedClearance:
        """A new route for an aircraft in the traffic (an operator's reroute of a cleared
        aircraft; ``waypoints`` start where it stops; the holding positions on it, ENU m): it starts ``start_delay_s`` after
        ``epoch`` from rest (it is held meanwhile) and is planned again as a newcomer, so the
        others keep their routes and orders and go first at its new conflicts, re-timed as a
        re-plan re-times them. Its clearance (a new one: the route changed); the others'
        are amended from the new plan. :class:`Unresolvable` when no safe order exists, and
        ``ValueError`` for a route too short: nothing changes then."""
        assert self.traffic is not None and self.in_traffic(aircraft)
        spec = self.specs[aircraft]
        corners = [(float(e), float(n)) for e, n in waypoints]
        route = route_through(corners, spec.length, self.scenario.controller.phi_max)
        if route.length <= self.scenario.goal_tolerance:
            raise ValueError(f"{aircraft} is at that destination already: nothing to clear")
        epoch = round(float(epoch), 3)
        member = Member(aircraft, route, spec.priority, spec.speed, self.scenario.planner.accel, spec.radius,
                        self.t(epoch) + self.start_delay_s, holding_arcs(route, holding_positions))
        self.traffic.replace(member, self.t(epoch), {**speeds, aircraft: 0.0}, self.done)
        self.specs[aircraft] = dataclasses.replace(spec, waypoints=tuple(corners),
                                                   holding_positions=tuple(map(tuple, holding_positions)))
        self.corners[aircraft] = corners
        pc = self.clearance(aircraft, clearance_id, epoch)
        self.last = PlanResult(self.base, {**(self.last.clearances if self.last else {}), aircraft: pc},
                               self.schedules())
        return pc

    def rest_of_route(self, aircraft: str, position: Sequence[float]) -> list[tuple[float, float]]:
        """The map's route from where an aircraft stands (ENU m; e.g. restarted mid-route): its
        point on the route, then the corners still ahead. ``ValueError`` when less than the goal
        tolerance is left."""
        spec = self.specs[aircraft]
        route = route_through(spec.waypoints, spec.length, self.scenario.controller.phi_max)
        s = float(route.project(np.asarray(position, float)))
        if route.length - s <= self.scenario.goal_tolerance:
            raise ValueError(f"{aircraft} is at its goal: nothing left to clear")
        return corners_ahead(spec.waypoints, route, s)

    def _member(self, aircraft: str, t_start: float, start: Sequence[float] | None) -> Member:
        spec = self.specs[aircraft]
        phi = self.scenario.controller.phi_max
        corners = [tuple(map(float, w)) for w in spec.waypoints] if start is None else self.rest_of_route(aircraft, start)
        self.corners[aircraft] = corners
        route = route_through(corners, spec.length, phi)
        holding = spec.holding_positions
        if start is not None and holding:  # those still ahead of where it asked from
            whole = route_through(spec.waypoints, spec.length, phi)
            s0 = float(whole.project(np.asarray(start, float)))
            holding = tuple(p for p in holding if whole.project(np.asarray(p, float)) > s0)
        return Member(aircraft, route, spec.priority, spec.speed, self.scenario.planner.accel, spec.radius,
                      t_start + (spec.start_time if start is None else 0.0), holding_arcs(route, holding))

    def plan(self, aircraft: Iterable[str], *, epoch: float, first_clearance_id: int,
             starts: Mapping[str, Sequence[float]] | None = None, speeds: Mapping[str, float] | None = None
             ) -> PlanResult:
        """Clearances for a batch of aircraft (ids of the map's routes) planned into the traffic
        (module text); ``starts``: aircraft somewhere along their route, planned from there.
        :class:`Unresolvable` when no safe order exists (nothing changes then)."""
        ids = [a for a in self.specs if a in set(aircraft)]  # map order: deterministic
        if not ids:
            raise ValueError("nothing to plan")
        epoch = round(float(epoch), 3)
        starts = starts or {}
        if self.traffic is None:
            self.base = epoch
        t0 = self.t(epoch) + self.start_delay_s
        for a in ids:  # asking anew (a restart, an abort): planned afresh, from where it is
            if self.traffic is not None and a in self.traffic.members:
                self.traffic.withdraw(a)
        members = [self._member(a, t0, starts.get(a)) for a in ids]
        sc = self.scenario
        # asking again (an aircraft forgotten after a restart): no longer "done" before it is
        # admitted, since the traffic plans no aircraft it is told arrived
        was_done = self.done & set(ids)
        self.done -= set(ids)
        if self.traffic is None:
            self.traffic = Traffic(members, intersections_of(sc), coordination_params(sc), dt=sc.dt,
                                   replan_tolerance_s=sc.planner.replan_tolerance_s,
                                   replan_interval_s=sc.planner.replan_interval_s, instant=False)
        else:
            try:
                self.traffic.admit(members, self.t(epoch), speeds or {}, self.done)
            except Unresolvable:
                self.done |= was_done
                raise
        cid = int(first_clearance_id)
        out = {}
        for a in ids:
            out[a] = self.clearance(a, cid % (MAX_CLEARANCE_ID + 1), epoch)
            cid += 1
        self.last = PlanResult(self.base, out, self.schedules())
        return self.last

    def forget(self, aircraft: str) -> None:
        """An aircraft whose clearance ended (arrived, aborted, denied, failed): not planned for
        any more (it stands where it is); when it asks again it is planned afresh."""
        self.done.add(aircraft)

    def clearance(self, aircraft: str, clearance_id: int, epoch: float, amends: int | None = None) -> PlannedClearance:
        """The clearance of an aircraft's flight plan in the plan in force."""
        assert self.traffic is not None
        spec, member = self.specs[aircraft], self.traffic.members[aircraft]
        fp = self.traffic.flight_plans[aircraft]
        zones = [(k, *c) for k, x in enumerate(self.scenario.intersections)
                 if (c := member.route.zone_crossing(np.array(x.center), x.radius)) is not None]
        c = clearance_of(fp, self.corners[aircraft], member.route, length=spec.length,
                         phi_max=self.scenario.controller.phi_max, aircraft_id=self.system_ids[aircraft],
                         clearance_id=clearance_id, epoch=epoch, t_epoch=self.t(epoch), system_ids=self.system_ids,
                         zones=zones, amends=amends)
        return PlannedClearance(aircraft, self.system_ids[aircraft], c, member.route, fp.version)

    def observe(self, unix: float, positions: Mapping[str, Sequence[float]], speeds: Mapping[str, float],
                waiting: set[str]) -> Update:
        """The traffic at Unix time ``unix``: holds released now, and whether it re-planned
        (then each clearance whose flight plan it changed is to be amended); ``waiting``: aircraft
        not approved yet."""
        assert self.traffic is not None
        known = {a: p for a, p in positions.items() if a in self.traffic.members and p is not None}
        up = self.traffic.observe(self.t(unix), known, speeds, self.done, waiting)
        if up.replanned:
            self.last = PlanResult(self.base, self.last.clearances if self.last else {}, self.schedules())
        return up

    def schedules(self) -> list[IntersectionSchedule]:
        """Each intersection of the plan in force (module text of :class:`IntersectionSchedule`)."""
        assert self.traffic is not None
        plan, out = self.traffic.plan, []
        for k, x in enumerate(self.scenario.intersections):
            order = plan.passing_order.get(x.id, [])
            if not order:
                continue
            eta_in, eta_out, t_in, t_out = [], [], [], []
            for a in order:
                agent, fp = plan.agents[a], self.traffic.flight_plans[a]
                cin, cout = agent.route.zone_crossing(np.array(x.center), x.radius)
                eta_in.append(agent.start_time + float(eta(cin, agent.speed, agent.accel, 0.0, agent.v0)))
                eta_out.append(agent.start_time + float(eta(cout, agent.speed, agent.accel, 0.0, agent.v0)))
                t_in.append(time_at(fp.reference, fp.s0 + cin))
                t_out.append(time_at(fp.reference, fp.s0 + cout))
            inside = [(c, lead) for c, lead in zip(plan.conflicts, plan.leaders)
                      if np.hypot(c.where[0] - x.center[0], c.where[1] - x.center[1]) <= x.radius]
            edges = sorted({tuple(sorted((c.a, c.b))) for c, _l in inside})
            leads = sorted({(lead, c.other(lead)) for c, lead in inside})
            out.append(IntersectionSchedule(k, x.id, order, eta_in, eta_out, t_in, t_out, order,
                                            [tuple(e) for e in edges], leads))
        return out


# ------------------------------------------------------------------ monitor
@dataclass
class Alert:
    kind: str  # off_route | off_slot | stop_bar | conflicting_clearance | lost_link | failsafe | ...
    aircraft: str
    text: str
    since: float
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> tuple[str, str]:
        return self.kind, self.aircraft

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "aircraft": self.aircraft, "text": self.text, "since": self.since,
                "details": self.details}


class Monitor:
    """Edge-triggered alert conditions. ``evaluate`` returns (raised, cleared). A ``refused``
    alert (the planner found no safe order for an aircraft's request) and an ``implausible``
    one (values refused from a link) stay until the SOC clears them."""

    LATCHED = ("refused", "implausible")

    def __init__(self, scenario: Scenario, *, route_tolerance_m: float, slot_tolerance_s: float,
                 link_timeout_s: float) -> None:
        self.scenario = scenario
        self.route_tol = route_tolerance_m
        self.slot_tol = slot_tolerance_s
        self.link_timeout = link_timeout_s
        self.active: dict[tuple[str, str], Alert] = {}
        # A-SMGCS-style checks of a scenario on a layout: the stop bar at each cleared limit that
        # is a holding position (its position and the route's direction there)
        self.stop_bars: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
        for r in scenario.taxi_routes:
            self.set_route(r)
        self.radius = {a.id: a.radius for a in scenario.aircraft}

    def set_route(self, r: Any) -> None:
        """The stop bar of an aircraft's cleared route on the layout (a reroute's too): its
        destination, when that is a holding position."""
        self.stop_bars.pop(r.aircraft, None)
        if r.holding_positions and abs(r.holding_positions[-1][1] - r.length) < 1e-6:
            pts = np.asarray(r.points, float)
            d = pts[-1] - pts[-2]
            self.stop_bars[r.aircraft] = (r.holding_positions[-1][0], pts[-1], d / np.linalg.norm(d))

    def _layout_conditions(self, aircraft: Iterable[Any], clearances: dict[str, PlannedClearance],
                           now_unix: float) -> Iterator[Alert]:
        """Stop-bar crossing (a holding position that is the cleared limit passed by more than the
        route tolerance) and conflicting clearances (two cleared limits closer than the two
        aircraft's separation: both would stop there)."""
        for ac in aircraft:
            bar = self.stop_bars.get(ac.id)
            if bar is None or ac.position is None or ac.id not in clearances:
                continue
            name, at, along = bar
            past = float(np.dot(np.asarray(ac.position[:2], float) - at, along))
            if past > self.route_tol:
                yield Alert("stop_bar", ac.id, f"{past:.2f} m past the stop bar at {name}", now_unix,
                            {"holding_position": name, "past_m": past})
        ends = sorted((a, pc.route.points[-1]) for a, pc in clearances.items())
        d_safe = self.scenario.controller.d_safe
        for i, (a, pa) in enumerate(ends):
            for b, pb in ends[i + 1:]:
                gap = float(np.linalg.norm(pa - pb))
                if gap < max(self.radius.get(a, 0.0), self.radius.get(b, 0.0)) + d_safe:
                    for x, y in ((a, b), (b, a)):
                        yield Alert("conflicting_clearance", x, f"cleared to stop {gap:.2f} m from {y}'s cleared limit",
                                    now_unix, {"other": y, "gap_m": gap})

    def conditions(self, aircraft: Iterable[Any], clearances: dict[str, PlannedClearance], now_unix: float,
                   now_mono: float) -> dict[tuple[str, str], Alert]:
        found: dict[tuple[str, str], Alert] = {}
        for ac in aircraft:
            if ac.last_seen is not None and now_mono - ac.last_seen > self.link_timeout:
                found[("lost_link", ac.id)] = Alert("lost_link", ac.id,
                                                    f"no message for {now_mono - ac.last_seen:.1f} s", now_unix)
            if ac.state == TaxiState.FAILSAFE.code or ac.critical_text:
                found[("failsafe", ac.id)] = Alert("failsafe", ac.id, ac.critical_text or "failsafe state", now_unix)
            pc = clearances.get(ac.id)
            if pc is None or ac.position is None:
                continue
            p = np.array(ac.position[:2], float)
            if ac.state == TaxiState.TAXIING.code:
                s = pc.route.project(p)
                d = float(np.linalg.norm(pc.route.point_at(s) - p))
                if d > self.route_tol:
                    found[("off_route", ac.id)] = Alert("off_route", ac.id,
                                                        f"{d:.2f} m off the cleared route", now_unix,
                                                        {"distance_m": d})
            for k, x in enumerate(self.scenario.intersections):
                if float(np.hypot(*(p - np.array(x.center)))) > x.radius:
                    continue
                slot = pc.slot_unix(k)
                if slot is None:
                    continue
                early, late = slot[0] - now_unix, now_unix - slot[1]
                if early > self.slot_tol or late > self.slot_tol:
                    what = f"{early:.1f} s early" if early > 0 else f"{late:.1f} s late"
                    found[("off_slot", ac.id)] = Alert("off_slot", ac.id, f"in zone {x.id} {what}", now_unix,
                                                       {"intersection": x.id, "slot": list(slot)})
        for al in self._layout_conditions(aircraft, clearances, now_unix):
            found.setdefault(al.key, al)
        return found

    def evaluate(self, aircraft: Iterable[Any], clearances: dict[str, PlannedClearance], now_unix: float,
                 now_mono: float, extra: Iterable[Alert] = ()) -> tuple[list[Alert], list[Alert]]:
        found = self.conditions(aircraft, clearances, now_unix, now_mono)
        for a in extra:
            found[a.key] = a
        raised = [a for k, a in found.items() if k not in self.active]
        cleared = [a for k, a in self.active.items() if k not in found and a.kind not in self.LATCHED]
        for a in raised:
            self.active[a.key] = a
        for a in cleared:
            del self.active[a.key]
        return raised, cleared

    def clear(self, kind: str, aircraft: str) -> Alert | None:
        return self.active.pop((kind, aircraft), None)


__all__ = ["PlannedClearance", "IntersectionSchedule", "PlanResult", "TrafficPlanner", "Alert", "Monitor",
           "MAX_CLEARANCE_ID"]
