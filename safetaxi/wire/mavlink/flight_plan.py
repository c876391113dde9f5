"""A flight plan of the core's traffic (:class:`safetaxi.core.traffic.FlightPlan`) as a taxi
clearance, and a clearance's holds back on the route the companion follows: one translation
for the SOC, the harness's scripted SOC and the companion.

The clearance's waypoints are the route's corners (the companion rounds them exactly as the
planner did: :func:`safetaxi.core.planner.route_through`) plus a point at each hold, at each
conflict-zone entry and exit, each timed by the plan's reference: the companion warps its
timing law piecewise linearly between waypoint times, so these points are where it meets the
plan exactly. A point that would change the corners' rounding (one on an arc) is left out.
Times are seconds after the clearance epoch; ``t_epoch`` is the traffic's time of the epoch.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from safetaxi.core.order_guard import GuardHold
from safetaxi.core.planner import route_through
from safetaxi.core.reference import Reference
from safetaxi.core.route import Route
from safetaxi.core.traffic import FlightPlan

from .clearance import ClearanceHold, IntersectionSlot, TaxiClearance, Waypoint

#: a corner closer than this ahead of where a plan starts is left out (a stub of a segment)
MIN_SEGMENT_M = 0.3
SAME_ROUTE_M = 0.01  # two routes closer than this everywhere are the same route
_MIN_DT_S = 0.001  # the clearance's time resolution: waypoint times strictly increase by it


def same_route(a: Route, b: Route, tol: float = SAME_ROUTE_M) -> bool:
    if abs(a.length - b.length) > tol:
        return False
    s = np.linspace(0.0, a.length, 200)
    return float(np.max(np.linalg.norm(a.points_at(s) - b.points_at(s), axis=1))) <= tol


def time_at(reference: Reference, s: float) -> float:
    """When the reference first reaches arc length ``s`` (between samples, interpolated)."""
    ss = reference.s
    t = reference.t0 + reference.dt * np.arange(len(ss))
    k = int(np.searchsorted(ss, s - 1e-9, side="left"))
    if k <= 0:
        return float(t[0])
    if k >= len(ss):
        return float(t[-1])
    f = (s - ss[k - 1]) / max(ss[k] - ss[k - 1], 1e-12)
    return float(t[k - 1] + np.clip(f, 0.0, 1.0) * reference.dt)


def corners_ahead(corners: Sequence[Sequence[float]], route: Route, s0: float) -> list[tuple[float, float]]:
    """The waypoints of the rest of the route from arc length ``s0``: the point there, then the
    corners still ahead (the goal always)."""
    here = route.point_at(s0)
    ahead = [(float(c[0]), float(c[1])) for c in corners[1:-1] if route.project(np.asarray(c, float)) > s0 + MIN_SEGMENT_M]
    return [(float(here[0]), float(here[1])), *ahead, (float(corners[-1][0]), float(corners[-1][1]))]


def clearance_of(fp: FlightPlan, corners: Sequence[Sequence[float]], route: Route, *, length: float,
                 phi_max: float, aircraft_id: int, clearance_id: int, epoch: float, t_epoch: float,
                 system_ids: Mapping[str, int], zones: Sequence[tuple[int, float, float]] = (),
                 amends: int | None = None) -> TaxiClearance:
    """The clearance of a flight plan. ``corners``: the waypoints of the whole route (ENU m),
    ``route`` its rounded route (arc lengths as in the plan); ``zones``: (intersection number,
    entry, exit arc length) of the route's conflict zones, for the slots; ``epoch``: Unix time
    of the clearance's time 0, which is ``t_epoch`` in the traffic's time."""
    s0, ref = fp.s0, fp.reference
    base = corners_ahead(corners, route, s0) if s0 > 0.0 else [(float(c[0]), float(c[1])) for c in corners]
    points = [(s0 if k == 0 else route.length if k == len(base) - 1 else route.project(np.asarray(p)), p)
              for k, p in enumerate(base)]
    rounded = route_through(base, length, phi_max)
    extras = sorted({float(h.s) for h in fp.holds} | {float(x) for _i, a, b in zones for x in (a, b)})
    for s in extras:
        if s0 + 0.05 < s < route.length - 0.05:
            trial = sorted(points + [(s, tuple(route.point_at(s)))], key=lambda x: x[0])
            if same_route(route_through([p for _s, p in trial], length, phi_max), rounded):
                points = trial
    waypoints: list[Waypoint] = []
    for s, p in points:
        t = time_at(ref, s) - t_epoch if s < route.length - 1e-9 else ref.t_end - t_epoch
        if waypoints:
            t = max(t, waypoints[-1].t + _MIN_DT_S)
        waypoints.append(Waypoint(round(float(p[0]), 4), round(float(p[1]), 4), round(max(t, 0.0), 3)))
    # a zone the plan starts inside is occupied from the epoch on (its entry is behind)
    slots = tuple(IntersectionSlot(number, round(max(time_at(ref, a) - t_epoch, 0.0), 3),
                                   round(max(time_at(ref, b), time_at(ref, a) + 0.01, t_epoch + 0.01) - t_epoch, 3))
                  for number, a, b in zones if b > s0)
    holds = tuple(ClearanceHold(h.index, round(h.where[0], 4), round(h.where[1], 4),
                                round(max(h.t_plan - t_epoch, 0.0), 2), system_ids[h.leader]) for h in fp.holds)
    return TaxiClearance(aircraft_id, clearance_id, round(epoch, 3), tuple(waypoints), slots, holds, amends)


def guard_holds(clearance: TaxiClearance, route: Route, clock_offset: float, s_from: float = 0.0) -> list[GuardHold]:
    """A clearance's holds on the route it is followed along (arc lengths from ``s_from`` on,
    in the clearance's order, each searched ahead of the one before so that a route passing
    near itself is not mistaken); planned times on the clock (Unix time - ``clock_offset``)."""
    out, s = [], s_from
    for h in clearance.holds:
        window = route.between(s, route.length) if s > 0.0 else route
        s = s + window.project(np.array([h.east, h.north]))
        out.append(GuardHold(h.index, s, clearance.epoch + h.t - clock_offset))
    return out


__all__ = ["clearance_of", "guard_holds", "same_route", "time_at", "corners_ahead", "MIN_SEGMENT_M"]
