"""The SOC's planning: the core's centralized planner -> per-aircraft clearances,
and the A-SMGCS-style monitoring of what the aircraft then do.

Planning a batch (:meth:`ClearancePlanner.plan`)
------------------------------------------------
The aircraft whose clearance requests are being planned together start at
``epoch + start_delay_s`` (a common start, as in the paper). The core's code
does the rest, unchanged: ``planner.plan_intersections`` (ETA slots, conflict
graph and Alg. 1 resolution per intersection) and ``planner.safetaxi_references``
(minimum-snap references with the resolved slots as boundary conditions).
Each aircraft's :class:`TaxiClearance` then holds

* its route as planned: the map's waypoints (the companion rounds their
  corners exactly as the core's ``route_of`` did) plus each conflict zone's
  entry and exit point, each with the time at which the *reference* reaches
  it (``clearance_points``). Why the zone points: the companion warps its own
  timing law piecewise linearly between waypoint times and does not use the
  slots for timing (``companion.taxi.clearance_reference``); with only the
  map's corners its zone entry came out up to 1.5 s before the resolved slot,
  with the zone points it passes through the slot times. Why not dense points
  every 0.5 m (the first version): each waypoint is a kink in that warp, and
  through the HIL plant they showed as speed ripple (avg-acc-var 0.081 against
  0.073, and a transient solver failsafe). A zone point on an arc, which would
  change the rounding, falls back to the dense sampling;
* one slot per intersection its route crosses: the resolved ``[T_in, T_out]``.

All times are seconds after the clearance epoch (Unix seconds, ms).

Conflicts with earlier clearances: clearances already approved are fixed;
a new clearance whose entry into an intersection is less than
``delta_t_safe`` from a fixed clearance's entry there (the spacing the
core's resolution guarantees within a batch) raises a conflict alert.

Monitoring (:class:`Monitor`), alerts raised once when their condition starts
and cleared when it ends:

* ``conflict`` (above);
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
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from safetaxi.wire.mavlink.clearance import IntersectionSlot, TaxiClearance, Waypoint
from safetaxi.core.planner import (IntersectionPlan, eta_references, plan_intersections, route_through,
                                        route_of, safetaxi_references)
from safetaxi.core.reference import Reference
from safetaxi.core.route import Route
from safetaxi.core.scenario import AircraftSpec, Scenario
from safetaxi.wire.mavlink.dialect import TaxiState

MAX_CLEARANCE_ID = 16_777_215
REST_MIN_SEGMENT_M = 0.3  # a corner closer than this ahead of a re-planned aircraft is dropped
WAYPOINT_SPACING = 0.5  # m between clearance waypoints on straight parts



@dataclass
class PlannedClearance:
    aircraft: str
    system_id: int
    clearance: TaxiClearance
    route: Route  # rounded, as planned (ENU)
    reference: Reference  # times in seconds after the epoch
    s_ref: np.ndarray  # along-route distance of each reference sample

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
        ref = self.reference.states
        step = max(1, len(ref) // 200)
        return {
            "aircraft": self.aircraft, "system_id": self.system_id, "clearance_id": c.clearance_id,
            "epoch": c.epoch,
            "waypoints": [[w.east, w.north, w.t] for w in c.waypoints],
            "slots": [[s.intersection_id, s.t_in, s.t_out] for s in c.slots],
            "route": self.route.points[:: max(1, len(self.route.points) // 100)].round(3).tolist()
            + [self.route.points[-1].round(3).tolist()],
            "reference": {"t0": self.reference.t0, "dt": self.reference.dt * step,
                          "xy": ref[::step, :2].round(3).tolist()},
        }


@dataclass
class IntersectionSchedule:
    """One intersection of a batch: slots before (ETA) and after resolution, graphs."""

    index: int
    id: str
    aircraft: list[str]
    eta_in: list[float]
    eta_out: list[float]
    t_in: list[float]
    t_out: list[float]
    order: list[str]
    conflict_edges: list[tuple[str, str]]
    priority_edges: list[tuple[str, str]]

    @classmethod
    def of(cls, index: int, plan: IntersectionPlan) -> "IntersectionSchedule":
        r = plan.resolution
        ids = list(plan.aircraft)
        n = len(ids)
        ce = [(ids[i], ids[j]) for i in range(n) for j in range(i + 1, n) if r.conflict[i, j]]
        pe = [(ids[i], ids[j]) for i in range(n) for j in range(n) if r.priority_graph[i, j]]
        return cls(index, plan.intersection.id, ids, r.eta_in.tolist(), r.eta_out.tolist(),
                   r.t_in.tolist(), r.t_out.tolist(), plan.passing_order, ce, pe)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class PlanResult:
    epoch: float
    clearances: dict[str, PlannedClearance]
    schedules: list[IntersectionSchedule]
    plans: list[IntersectionPlan]
    conflicts: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"epoch": self.epoch, "schedules": [s.to_json() for s in self.schedules],
                "clearances": {k: v.to_json() for k, v in self.clearances.items()},
                "conflicts": self.conflicts}


def along_route_distance(reference: Reference) -> np.ndarray:
    """Cumulative distance along the reference samples (the reference lies on the route)."""
    xy = reference.states[:, :2]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def dense_points(route: Route, spacing: float = WAYPOINT_SPACING) -> tuple[np.ndarray, np.ndarray]:
    """The route's points plus points every ``spacing`` on longer segments -> (points (K, 2), arc s (K,))."""
    pts, ss = [route.points[0]], [0.0]
    cum = route.arclength
    for i in range(len(route.points) - 1):
        a, b = route.points[i], route.points[i + 1]
        seg = cum[i + 1] - cum[i]
        n = int(np.floor(seg / spacing - 1e-9))
        for k in range(1, n + 1):
            f = k * spacing / seg
            if seg - k * spacing < 0.5 * spacing:
                break
            pts.append(a + f * (b - a))
            ss.append(cum[i] + k * spacing)
        pts.append(b)
        ss.append(cum[i + 1])
    return np.array(pts), np.array(ss)


def clearance_points(spec: Any, route: Route, zones: list[tuple[float, float]], *,
                     phi_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The clearance's waypoints -> (points (K, 2), arc s (K,)): the map's own
    waypoints (the companion rounds their corners as ``route_of`` did) plus each
    conflict zone's entry and exit point, so the companion's timing passes
    through the resolved slot times exactly. Zone points that would change the
    rounding (on an arc) fall back to the dense sampling (``dense_points``)."""
    wps = np.array(spec.waypoints, float)
    items = [(0.0, wps[0])] + [(route.project(w), w) for w in wps[1:-1]] + [(route.length, wps[-1])]
    for s_in, s_out in zones:
        for z in (s_in, s_out):
            if 0.05 < z < route.length - 0.05:
                items.append((z, route.point_at(z)))
    items.sort(key=lambda x: x[0])
    pts = np.array([p for _s, p in items])
    ss = np.array([s for s, _p in items])
    c = TaxiClearance(1, 0, 0.0, tuple(Waypoint(float(p[0]), float(p[1]), float(i)) for i, p in enumerate(pts)), ())
    got = route_through([(w.east, w.north) for w in c.waypoints], spec.length, phi_max)
    probe = np.linspace(0.0, route.length, 200)
    if abs(got.length - route.length) > 0.01 or \
            float(np.max(np.linalg.norm(got.points_at(probe) - route.points_at(probe), axis=1))) > 0.01:
        return dense_points(route)
    return pts, ss


def times_at(s_points: np.ndarray, reference: Reference, s_ref: np.ndarray) -> list[float]:
    """When the reference first reaches each arc length (strictly increasing, ms steps)."""
    t = reference.t0 + reference.dt * np.arange(len(s_ref))
    out = []
    for i, s in enumerate(s_points):
        if i == 0:
            out.append(float(t[0]))
            continue
        k = min(int(np.searchsorted(s_ref, min(float(s), float(s_ref[-1])) - 1e-6, side="left")), len(s_ref) - 1)
        if i == len(s_points) - 1:
            k = len(s_ref) - 1
        # interpolate between samples for sub-dt precision
        if 0 < k < len(s_ref) and s_ref[k] > s_ref[k - 1] and i != len(s_points) - 1:
            f = (float(s) - s_ref[k - 1]) / (s_ref[k] - s_ref[k - 1])
            out.append(float(t[k - 1] + np.clip(f, 0.0, 1.0) * reference.dt))
        else:
            out.append(float(t[k]))
    for i in range(1, len(out)):
        out[i] = max(out[i], out[i - 1] + 0.001)
    return out


class ClearancePlanner:
    def __init__(self, scenario: Scenario, system_ids: dict[str, int], *, start_delay_s: float = 5.0) -> None:
        missing = [a for a in system_ids if a not in {s.id for s in scenario.aircraft}]
        if missing:
            raise ValueError(f"no route in the map for aircraft {', '.join(missing)}")
        self.scenario = scenario
        self.system_ids = dict(system_ids)
        self.start_delay_s = float(start_delay_s)
        self.specs = {s.id: s for s in scenario.aircraft}

    def batch_scenario(self, aircraft: Iterable[str], starts: Mapping[str, Sequence[float]] | None = None) -> Scenario:
        ids = list(aircraft)
        starts = starts or {}
        # a route's own start_time (a scenario map's staggered starts) counts from the batch's start
        specs = tuple(self.rest_of_route(a, starts[a]) if a in starts else
                      dataclasses.replace(self.specs[a], start_time=self.start_delay_s + self.specs[a].start_time)
                      for a in ids)
        return dataclasses.replace(self.scenario, aircraft=specs)

    def rest_of_route(self, aircraft: str, position: Sequence[float]) -> AircraftSpec:
        """The map's route from where an aircraft stands (ENU m; e.g. restarted mid-route):
        its point on the route, then the route's corners still ahead, starting at the batch's
        start. ``ValueError`` when less than the goal tolerance is left."""
        spec = self.specs[aircraft]
        route = route_of(spec, self.scenario.controller.phi_max)
        s = float(route.project(np.asarray(position, float)))
        if route.length - s <= self.scenario.goal_tolerance:
            raise ValueError(f"{aircraft} is at its goal: nothing left to clear")
        here = route.point_at(s)
        ahead = [tuple(w) for w in spec.waypoints[1:] if route.project(np.asarray(w, float)) > s + REST_MIN_SEGMENT_M]
        if not ahead:
            ahead = [tuple(spec.waypoints[-1])]
        return dataclasses.replace(spec, waypoints=((float(here[0]), float(here[1])), *ahead),
                                   start_time=self.start_delay_s)

    def plan(self, aircraft: Iterable[str], *, epoch: float, first_clearance_id: int,
             fixed: Iterable[PlannedClearance] = (), starts: Mapping[str, Sequence[float]] | None = None) -> PlanResult:
        """Clearances for a batch of aircraft (ids of the map's routes); ``starts``: aircraft that
        are somewhere along their route, planned from there (:meth:`rest_of_route`)."""
        ids = [a for a in self.specs if a in set(aircraft)]  # map order: deterministic
        if not ids:
            raise ValueError("nothing to plan")
        epoch = round(float(epoch), 3)
        sc = self.batch_scenario(ids, starts)
        plans = plan_intersections(sc)
        refs = safetaxi_references(sc, plans)
        index = {x.id: k for k, x in enumerate(self.scenario.intersections)}
        out: dict[str, PlannedClearance] = {}
        cid = int(first_clearance_id)
        for spec in sc.aircraft:
            route = route_of(spec, sc.controller.phi_max)
            ref = refs[spec.id]
            s_ref = along_route_distance(ref)
            pts, s_pts = clearance_points(spec, route, [(float(p.s_in[p.aircraft.index(spec.id)]),
                                                         float(p.s_out[p.aircraft.index(spec.id)]))
                                                        for p in plans if spec.id in p.aircraft],
                                          phi_max=sc.controller.phi_max)
            times = times_at(s_pts, ref, s_ref)
            wps = tuple(Waypoint(round(float(p[0]), 4), round(float(p[1]), 4), t) for p, t in zip(pts, times))
            slots = []
            for p in plans:
                if spec.id in p.aircraft:
                    i = p.aircraft.index(spec.id)
                    slots.append(IntersectionSlot(index[p.intersection.id], float(p.resolution.t_in[i]),
                                                  float(p.resolution.t_out[i])))
            c = TaxiClearance(self.system_ids[spec.id], cid % (MAX_CLEARANCE_ID + 1), epoch, wps, tuple(slots))
            cid += 1
            out[spec.id] = PlannedClearance(spec.id, self.system_ids[spec.id], c, route, ref, s_ref)
        schedules = [IntersectionSchedule.of(index[p.intersection.id], p) for p in plans]
        result = PlanResult(epoch, out, schedules, plans)
        result.conflicts = self.conflicts(out.values(), fixed)
        return result

    def conflicts(self, new: Iterable[PlannedClearance], fixed: Iterable[PlannedClearance]) -> list[dict[str, Any]]:
        dts = self.scenario.planner.delta_t_safe
        out = []
        fixed = [f for f in fixed]
        for c in new:
            for s in c.clearance.slots:
                a_in = c.epoch + s.t_in
                for f in fixed:
                    if f.aircraft == c.aircraft:
                        continue
                    other = f.slot_unix(s.intersection_id)
                    if other is None:
                        continue
                    if abs(a_in - other[0]) < dts - 1e-6:
                        out.append({"aircraft": c.aircraft, "with": f.aircraft,
                                    "intersection": self.scenario.intersections[s.intersection_id].id,
                                    "t_in": a_in, "other_t_in": other[0], "delta_t_safe": dts,
                                    "separation_s": abs(a_in - other[0])})
        return out

    # convenience for tests and the console
    def eta_references(self, aircraft: Iterable[str]) -> dict[str, Reference]:
        sc = self.batch_scenario(aircraft)
        return eta_references(sc, plan_intersections(sc))


# ------------------------------------------------------------------ monitor
@dataclass
class Alert:
    kind: str  # conflict | off_route | off_slot | lost_link | failsafe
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
    """Edge-triggered alert conditions. ``evaluate`` returns (raised, cleared)."""

    def __init__(self, scenario: Scenario, *, route_tolerance_m: float, slot_tolerance_s: float,
                 link_timeout_s: float) -> None:
        self.scenario = scenario
        self.route_tol = route_tolerance_m
        self.slot_tol = slot_tolerance_s
        self.link_timeout = link_timeout_s
        self.active: dict[tuple[str, str], Alert] = {}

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
        return found

    def evaluate(self, aircraft: Iterable[Any], clearances: dict[str, PlannedClearance], now_unix: float,
                 now_mono: float, extra: Iterable[Alert] = ()) -> tuple[list[Alert], list[Alert]]:
        found = self.conditions(aircraft, clearances, now_unix, now_mono)
        for a in extra:
            found[a.key] = a
        raised = [a for k, a in found.items() if k not in self.active]
        cleared = [a for k, a in self.active.items() if k not in found and a.kind != "conflict"]
        for a in raised:
            self.active[a.key] = a
        for a in cleared:
            del self.active[a.key]
        return raised, cleared

    def clear(self, kind: str, aircraft: str) -> Alert | None:
        return self.active.pop((kind, aircraft), None)


__all__ = ["PlannedClearance", "IntersectionSchedule", "PlanResult", "ClearancePlanner", "Alert", "Monitor",
           "dense_points", "times_at", "along_route_distance", "MAX_CLEARANCE_ID"]
