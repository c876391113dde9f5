"""What the harness derives from a scenario file: clearances (the SOC's plan,
made with the core) and one companion configuration per aircraft.

Clearances (``method``):

* ``safetaxi``: ``plan_intersections`` (Alg. 1 slots) -> each aircraft's
  timing knots with the resolved delays (``reference.timing_knots``, exactly
  what ``safetaxi_references`` fits its reference through) -> a
  :class:`TaxiClearance` whose waypoints are the scenario's waypoints plus the
  conflict-zone entry and exit points (collinear points: the companion's
  rounded route is unchanged, checked), each with the knots' time at its arc
  length; one slot per intersection ``[T_in, T_out]``.
* ``naive``: the same at each aircraft's own ETA (no conflict resolution).
* ``wait-and-go``: the approach clearance (to rest at the first zone's entry);
  the crossing clearance is made when the zone is granted
  (:func:`crossing_clearance`).

:func:`crossing_clearance` also re-clears an aircraft that lost its clearance
(a restarted companion): the rest of its route from where it stands.

Times in a clearance are seconds after its epoch; scenario time 0 is the
epoch of the first clearances.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from safetaxi.constants import LAB_ORIGIN, SOC_SYSTEM_ID
from safetaxi.files.companion_config import AircraftConfig, ControllerConfig, FailsafeConfig, LogConfig, lab_config
from safetaxi.files.toml_write import dumps
from safetaxi.wire.mavlink.clearance import GeoReference, IntersectionSlot, MapBounds, TaxiClearance, Waypoint
from safetaxi.core.planner import IntersectionPlan, plan_intersections, route_of, route_through, zone_timings
from safetaxi.core.reference import timing_knots
from safetaxi.core.route import Route
from safetaxi.core.scenario import AircraftSpec, Scenario

METHODS = ("safetaxi", "naive", "wait-and-go")
GEO = GeoReference(*LAB_ORIGIN, 1.0)
MAP_MARGIN_M = 5.0


def system_id_of(index: int) -> int:
    """MAVLink system id of the index-th aircraft of a scenario (1, 2, ...)."""
    return index + 1


def hil_signing_key(seed: int, aircraft_id: str) -> bytes:
    """The MAVLink signing key of one aircraft in a HIL run: TEST KEYS, never for deployment.

    Derived from the scenario's seed and the aircraft id (not ``os.urandom``)
    so that a recording (:mod:`hil.recording`), which carries the scenario
    text, also carries what a replay needs to check and re-sign the recorded
    signed packets. Anyone with the scenario file knows these keys; a
    deployment key comes from a key file (:func:`safetaxi.wire.mavlink.signing.load_key`)."""
    return hashlib.sha256(f"SAFE-TAXI HIL test key, never for deployment\0{int(seed)}\0{aircraft_id}".encode()).digest()


def intersection_number(scenario: Scenario, ident: str) -> int:
    return 1 + [i.id for i in scenario.intersections].index(ident)


def initial_state(spec: AircraftSpec) -> tuple[float, float, float, float]:
    wp = np.array(spec.waypoints)
    d = wp[1] - wp[0]
    return float(wp[0, 0]), float(wp[0, 1]), float(math.atan2(d[1], d[0])), 0.0


def map_bounds(scenario: Scenario) -> MapBounds:
    pts = [p for a in scenario.aircraft for p in a.waypoints]
    pts += [o.position for o in scenario.obstacles]
    arr = np.array(pts, float)
    lo, hi = arr.min(axis=0) - MAP_MARGIN_M, arr.max(axis=0) + MAP_MARGIN_M
    return MapBounds(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


def _same_route(a: Route, b: Route, tol: float = 0.01) -> bool:
    if abs(a.length - b.length) > tol:
        return False
    s = np.linspace(0.0, a.length, 200)
    return float(np.max(np.linalg.norm(a.points_at(s) - b.points_at(s), axis=1))) <= tol


def _clearance_from_knots(spec: AircraftSpec, scenario: Scenario, route: Route, s_k: np.ndarray,
                          t_k: np.ndarray, extra_s: list[float], *, aircraft_id: int, clearance_id: int,
                          epoch: float, slots: tuple[IntersectionSlot, ...],
                          first_point: tuple[float, float] | None = None) -> TaxiClearance:
    """Waypoints = the route's own corners' waypoints + points at ``extra_s``, timed by the knots."""
    phi_max = scenario.controller.phi_max
    base = [np.array(first_point if first_point is not None else spec.waypoints[0], float)]
    base += [np.array(p, float) for p in spec.waypoints[1:]]
    pts: list[tuple[float, np.ndarray]] = []
    for p in base:
        pts.append((route.project(p), p))
    pts[0] = (0.0, pts[0][1])
    pts[-1] = (route.length, pts[-1][1])
    for s in extra_s:
        if 0.05 < s < route.length - 0.05:
            pts.append((float(s), route.point_at(s)))
    pts.sort(key=lambda x: x[0])

    def build(points: list[tuple[float, np.ndarray]]) -> tuple[Waypoint, ...]:
        out: list[Waypoint] = []
        for s, p in points:
            t = float(np.interp(s, s_k, t_k))
            if s >= route.length - 1e-9:
                t = float(t_k[-1])
            if out and (t <= out[-1].t + 1e-3 or math.dist((out[-1].east, out[-1].north), p) < 1e-3):
                continue
            out.append(Waypoint(round(float(p[0]), 4), round(float(p[1]), 4), round(t, 3)))
        return tuple(out)

    wps = build(pts)
    c = TaxiClearance(aircraft_id, clearance_id, epoch, wps, slots)
    got = route_through([(w.east, w.north) for w in c.waypoints], spec.length, phi_max)
    if not _same_route(got, route):
        # the extra points changed the corner rounding: the corners' waypoints only
        keep = [x for x in pts if any(np.allclose(x[1], b) for b in base)]
        c = TaxiClearance(aircraft_id, clearance_id, epoch, build(keep), slots)
    return c


@dataclass
class Plan:
    """The SOC's plan for one run."""

    scenario: Scenario
    method: str
    epoch: float
    intersections: list[IntersectionPlan]
    clearances: dict[str, TaxiClearance]  # aircraft id -> first clearance
    system_ids: dict[str, int]
    planned_order: dict[str, list[str]] = field(default_factory=dict)


def make_plan(scenario: Scenario, method: str, epoch: float) -> Plan:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    plans = plan_intersections(scenario)
    sysids = {s.id: system_id_of(i) for i, s in enumerate(scenario.aircraft)}
    out: dict[str, TaxiClearance] = {}
    for spec in scenario.aircraft:
        route = route_of(spec, scenario.controller.phi_max)
        if method == "wait-and-go":
            out[spec.id] = approach_clearance(scenario, spec, plans, epoch, sysids[spec.id])
            continue
        zones = zone_timings(spec, plans, resolved=(method == "safetaxi"))
        s_k, t_k = timing_knots(route, spec.speed, scenario.planner.accel, spec.start_time, zones)
        slots = []
        for p in plans:
            if spec.id in p.aircraft:
                i = p.aircraft.index(spec.id)
                if method == "safetaxi":
                    t_in, t_out = float(p.resolution.t_in[i]), float(p.resolution.t_out[i])
                else:
                    t_in, t_out = float(p.resolution.eta_in[i]), float(p.resolution.eta_out[i])
                slots.append(IntersectionSlot(intersection_number(scenario, p.intersection.id),
                                              round(t_in, 3), round(max(t_out, t_in + 0.01), 3)))
        extra = [z.s_in for z in zones] + [z.s_out for z in zones]
        out[spec.id] = _clearance_from_knots(spec, scenario, route, s_k, t_k, extra,
                                             aircraft_id=sysids[spec.id], clearance_id=1,
                                             epoch=epoch, slots=tuple(slots))
    order = {p.intersection.id: p.passing_order for p in plans} if method == "safetaxi" else {}
    return Plan(scenario, method, epoch, plans, out, sysids, order)


def approach_clearance(scenario: Scenario, spec: AircraftSpec, plans: list[IntersectionPlan],
                       epoch: float, aircraft_id: int) -> TaxiClearance:
    """Wait-and-go: to rest at the entry of the first zone on the route (or the whole route)."""
    route = route_of(spec, scenario.controller.phi_max)
    plan = plans[0] if plans else None
    if plan is None or spec.id not in plan.aircraft:
        s_k, t_k = timing_knots(route, spec.speed, scenario.planner.accel, spec.start_time, [])
        return _clearance_from_knots(spec, scenario, route, s_k, t_k, [], aircraft_id=aircraft_id,
                                     clearance_id=1, epoch=epoch, slots=())
    s_in = float(plan.s_in[plan.aircraft.index(spec.id)])
    part = route.between(0.0, s_in)
    s_k, t_k = timing_knots(part, spec.speed, scenario.planner.accel, spec.start_time, [])
    entry = part.points[-1]
    wps = (Waypoint(float(spec.waypoints[0][0]), float(spec.waypoints[0][1]), round(float(t_k[0]), 3)),
           Waypoint(round(float(entry[0]), 4), round(float(entry[1]), 4), round(float(t_k[-1]), 3)))
    return TaxiClearance(aircraft_id, 1, epoch, wps, ())


def crossing_clearance(scenario: Scenario, spec: AircraftSpec, s_in: float, t_grant: float,
                       epoch: float, aircraft_id: int, clearance_id: int) -> TaxiClearance:
    """From rest at arc length ``s_in`` of the route (start at scenario time ``t_grant``) to the
    goal, without a slot: wait-and-go's crossing from the zone entry, and the re-clearance of an
    aircraft whose clearance was lost, from where it stands."""
    route = route_of(spec, scenario.controller.phi_max)
    part = route.between(s_in, route.length)
    s_k, t_k = timing_knots(part, spec.speed, scenario.planner.accel, t_grant, [])
    entry = part.points[0]
    # waypoints: entry, then the scenario waypoints beyond the entry
    beyond = [p for p in spec.waypoints[1:] if route.project(np.array(p, float)) > s_in + 0.05]
    fake = AircraftSpec(spec.id, spec.priority, spec.speed, spec.length, spec.radius,
                        (tuple(entry), *beyond))
    return _clearance_from_knots(fake, scenario, part, s_k, t_k, [], aircraft_id=aircraft_id,
                                 clearance_id=clearance_id, epoch=epoch, slots=(),
                                 first_point=(float(entry[0]), float(entry[1])))


# ------------------------------------------------------------------ config
@dataclass
class CompanionSetup:
    """Where one companion's links point (ports of the harness's emulators)."""

    aircraft: AircraftSpec
    system_id: int
    fc_port: int
    soc_port: int
    qtm_port: int
    ppm_device: str
    lockstep_port: int
    dir: Path
    key_file: Path
    lockstep: bool = True
    #: bodies the scenario does not plan for (fault obstacles) -> radius, m: a lab's
    #: companion config lists every rigid body its QTM project can track
    extra_obstacles: dict[str, float] = field(default_factory=dict)


def companion_config(scenario: Scenario, s: CompanionSetup) -> str:
    """The TOML a deployment would use, with the harness's links and clock."""
    spec = s.aircraft
    others = {a.id: a.radius for a in scenario.aircraft if a.id != spec.id}
    others.update({o.id: o.radius for o in scenario.obstacles})
    others.update(s.extra_obstacles)
    aircraft = AircraftConfig(id=spec.id, system_id=s.system_id, length=spec.length, radius=spec.radius,
                              speed=spec.speed, accel=scenario.planner.accel, goal_tolerance=scenario.goal_tolerance,
                              # the other aircraft report themselves; only obstacles go out as ADSB_VEHICLE
                              peers=tuple(a.id for a in scenario.aircraft if a.id != spec.id))
    cfg = lab_config(
        aircraft=aircraft, fc_port=s.fc_port, soc_port=s.soc_port, qtm_port=s.qtm_port, ppm_device=s.ppm_device,
        clock=f"lockstep://127.0.0.1:{s.lockstep_port}" if s.lockstep else "monotonic", key_file=s.key_file,
        obstacles=others, geo=GEO, map=map_bounds(scenario),
        # lockstep: no wall-clock budget may decide anything (deadline misses are
        # measured from the flight log against the deployment budget instead)
        controller=ControllerConfig(scenario.controller, capacity=max(scenario.max_obstacles, len(others)),
                                    deadline_s=10.0 if s.lockstep else 0.05),
        failsafe=FailsafeConfig(step_deadline_s=10.0 if s.lockstep else 0.1),
        log=LogConfig(dir=Path("log"), level="warning"))
    return dumps(cfg, header=f"generated by the SAFE-TAXI HIL harness for scenario {scenario.name!r}, "
                                       f"aircraft {spec.id!r}")


__all__ = ["METHODS", "SOC_SYSTEM_ID", "GEO", "hil_signing_key", "Plan", "make_plan", "approach_clearance", "crossing_clearance",
           "CompanionSetup", "companion_config", "initial_state", "system_id_of", "map_bounds"]
