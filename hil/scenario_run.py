"""What the harness derives from a scenario file: clearances (the SOC's plan,
made with the core) and one companion configuration per aircraft.

Clearances (``method``), each made by the shared translation of a plan into a
clearance (:func:`safetaxi.wire.mavlink.flight_plan.clearance_of`):

* ``safetaxi``: the core's traffic (:class:`safetaxi.core.traffic.Traffic`,
  what ``simulate`` runs): each aircraft's flight plan -- its reference and its
  holds -- as its clearance; in the run, :class:`hil.traffic_soc.TrafficSoc`
  releases the holds and re-plans. A scenario no order of passing makes safe is
  refused before anyone moves (:class:`safetaxi.core.coordination.Unresolvable`).
* ``naive``: each aircraft at its own ETA (no conflict resolution, no holds).
* ``wait-and-go``: the approach clearance (to rest at the first zone's entry);
  the crossing clearance is made when the zone is granted
  (:func:`crossing_clearance`).

:func:`crossing_clearance` also re-clears an aircraft that lost its clearance
(a restarted companion) under ``naive`` and ``wait-and-go``: the rest of its
route from where it stands.

Times in a clearance are seconds after its epoch; scenario time 0 is the
epoch of the first clearances.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from safetaxi.constants import LAB_ORIGIN, SOC_SYSTEM_ID
from safetaxi.files.companion_config import AircraftConfig, ControllerConfig, FailsafeConfig, LogConfig, lab_config
from safetaxi.files.toml_write import dumps
from safetaxi.core.planner import (IntersectionPlan, coordination_params, intersections_of, members_of,
                                   plan_intersections, route_of)
from safetaxi.core.reference import route_reference, timing_knots
from safetaxi.core.route import Route
from safetaxi.core.scenario import AircraftSpec, Scenario
from safetaxi.core.traffic import FlightPlan, Traffic
from safetaxi.wire.mavlink.clearance import GeoReference, MapBounds, TaxiClearance
from safetaxi.wire.mavlink.flight_plan import clearance_of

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
    traffic: Traffic | None = None  # safetaxi: the traffic in the loop


def _zones(scenario: Scenario, route: Route) -> list[tuple[int, float, float]]:
    """(intersection number, entry, exit arc length) of each conflict zone the route crosses."""
    out = []
    for i in scenario.intersections:
        crossing = route.zone_crossing(np.array(i.center), i.radius)
        if crossing is not None:
            out.append((intersection_number(scenario, i.id), float(crossing[0]), float(crossing[1])))
    return out


def _clearance(scenario: Scenario, spec: AircraftSpec, fp: FlightPlan, route: Route, *, epoch: float,
               aircraft_id: int, clearance_id: int, system_ids: dict[str, int], amends: int | None = None,
               slots: bool = True) -> TaxiClearance:
    return clearance_of(fp, spec.waypoints, route, length=spec.length, phi_max=scenario.controller.phi_max,
                        aircraft_id=aircraft_id, clearance_id=clearance_id, epoch=epoch, t_epoch=0.0,
                        system_ids=system_ids, zones=_zones(scenario, route) if slots else (), amends=amends)


def _eta_plan(aircraft: str, route: Route, speed: float, accel: float, t_start: float, dt: float,
              s0: float = 0.0) -> FlightPlan:
    """A flight plan without holds at the ETA law along ``route`` (a part from ``s0`` on)."""
    s_k, t_k = timing_knots(route, speed, accel, t_start, [])
    return FlightPlan(aircraft, 0, s0, route_reference(route, s_k, t_k, dt, s0=s0), ())


def flight_plan_clearance(plan: Plan, aircraft: str, clearance_id: int, amends: int | None = None) -> TaxiClearance:
    """The clearance of an aircraft's flight plan in the traffic (safetaxi)."""
    assert plan.traffic is not None
    sc = plan.scenario
    spec = next(a for a in sc.aircraft if a.id == aircraft)
    return _clearance(sc, spec, plan.traffic.flight_plans[aircraft], plan.traffic.members[aircraft].route,
                      epoch=plan.epoch, aircraft_id=plan.system_ids[aircraft], clearance_id=clearance_id,
                      system_ids=plan.system_ids, amends=amends)


def make_plan(scenario: Scenario, method: str, epoch: float) -> Plan:
    """The first clearances; :class:`Unresolvable` when SAFE-TAXI refuses the scenario."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    plans = plan_intersections(scenario)
    sysids = {s.id: system_id_of(i) for i, s in enumerate(scenario.aircraft)}
    out: dict[str, TaxiClearance] = {}
    if method == "safetaxi":
        traffic = Traffic(members_of(scenario), intersections_of(scenario), coordination_params(scenario),
                          dt=scenario.dt, replan_tolerance_s=scenario.planner.replan_tolerance_s,
                          replan_interval_s=scenario.planner.replan_interval_s, instant=False)
        plan = Plan(scenario, method, epoch, plans, out, sysids, traffic.passing_order(), traffic)
        for spec in scenario.aircraft:
            out[spec.id] = flight_plan_clearance(plan, spec.id, 1)
        return plan
    for spec in scenario.aircraft:
        if method == "wait-and-go":
            out[spec.id] = approach_clearance(scenario, spec, plans, epoch, sysids[spec.id])
            continue
        route = route_of(spec, scenario.controller.phi_max)
        fp = _eta_plan(spec.id, route, spec.speed, scenario.planner.accel, spec.start_time, scenario.dt)
        out[spec.id] = _clearance(scenario, spec, fp, route, epoch=epoch, aircraft_id=sysids[spec.id],
                                  clearance_id=1, system_ids=sysids)
    return Plan(scenario, method, epoch, plans, out, sysids)


def approach_clearance(scenario: Scenario, spec: AircraftSpec, plans: list[IntersectionPlan],
                       epoch: float, aircraft_id: int) -> TaxiClearance:
    """Wait-and-go: to rest at the entry of the first zone on the route (or the whole route)."""
    route = route_of(spec, scenario.controller.phi_max)
    plan = plans[0] if plans else None
    accel, dt = scenario.planner.accel, scenario.dt
    if plan is None or spec.id not in plan.aircraft:
        fp = _eta_plan(spec.id, route, spec.speed, accel, spec.start_time, dt)
        return _clearance(scenario, spec, fp, route, epoch=epoch, aircraft_id=aircraft_id, clearance_id=1,
                          system_ids={}, slots=False)
    part = route.between(0.0, float(plan.s_in[plan.aircraft.index(spec.id)]))
    entry = part.points[-1]
    approach = replace(spec, waypoints=(tuple(spec.waypoints[0]), (float(entry[0]), float(entry[1]))))
    fp = _eta_plan(spec.id, part, spec.speed, accel, spec.start_time, dt)
    return _clearance(scenario, approach, fp, part, epoch=epoch, aircraft_id=aircraft_id, clearance_id=1,
                      system_ids={}, slots=False)


def crossing_clearance(scenario: Scenario, spec: AircraftSpec, s_in: float, t_grant: float,
                       epoch: float, aircraft_id: int, clearance_id: int) -> TaxiClearance:
    """From rest at arc length ``s_in`` of the route (start at scenario time ``t_grant``) to the
    goal, without a slot: wait-and-go's crossing from the zone entry, and the re-clearance of an
    aircraft whose clearance was lost, from where it stands."""
    route = route_of(spec, scenario.controller.phi_max)
    fp = _eta_plan(spec.id, route.between(s_in, route.length), spec.speed, scenario.planner.accel, t_grant,
                   scenario.dt, s0=s_in)
    return _clearance(scenario, spec, fp, route, epoch=epoch, aircraft_id=aircraft_id, clearance_id=clearance_id,
                      system_ids={}, slots=False)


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


__all__ = ["METHODS", "SOC_SYSTEM_ID", "GEO", "hil_signing_key", "Plan", "make_plan", "flight_plan_clearance",
           "approach_clearance", "crossing_clearance",
           "CompanionSetup", "companion_config", "initial_state", "system_id_of", "map_bounds"]
