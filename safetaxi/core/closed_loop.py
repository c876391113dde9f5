"""Closed-loop simulation of n aircraft and m obstacles (``safetaxi simulate``): the paper's
Sec. IV-A comparison and the campaigns.

Every aircraft runs its own D-CBF MPC (decentralized): its obstacles are the scenario's
obstacles, predicted with their known dynamics (eq. (2)), and every other aircraft, predicted
at its current velocity, also when parked at its goal; nothing else is shared. Every command
passes the safety net (:mod:`safetaxi.core.safety_net`) before it is applied. The plant is
eq. (1) itself. The methods:

* ``safetaxi``: every conflict of every route resolved before anyone moves
  (:mod:`safetaxi.core.coordination`; a scenario with no safe and live order is *refused*, with
  the reason); each aircraft follows its planned reference; the coordinator releases its holds
  as the leaders pass their gates, and the aircraft's order guard re-times its reference when
  it must wait (:mod:`safetaxi.core.order_guard`); when an aircraft is behind or ahead of its
  plan by more than ``replan_tolerance_s``, the planner re-plans every aircraft from where it
  is -- the same code the SOC runs;
* ``wait-and-go``: stop at each conflict zone's entry, cross one at a time by priority
  (:mod:`safetaxi.core.wait_and_go`);
* ``naive``: every aircraft at its own ETA, no conflict resolution.

How the run ended, and why, is decided by :class:`safetaxi.core.outcome.OutcomeMonitor`.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .controller import MpcController
from .coordination import Unresolvable
from .model import predict_constant_velocity, step
from .order_guard import OrderGuard
from .outcome import AircraftInfo, OutcomeMonitor
from .planner import (IntersectionPlan, coordination_params, eta_references, intersections_of, members_of,
                      plan_intersections, route_of)
from .reference import Reference
from .route import Route
from .safety_net import Body, SafetyNet
from .scenario import Scenario
from .traffic import Traffic
from .wait_and_go import WaitAndGo

METHODS = ("safetaxi", "wait-and-go", "naive")
PARKED = "parked"  # a trace's command source once the aircraft is parked at its goal (no solve)


@dataclass
class AircraftTrace:
    id: str
    t: list[float] = field(default_factory=list)
    x: list[np.ndarray] = field(default_factory=list)
    u: list[np.ndarray] = field(default_factory=list)
    source: list[str] = field(default_factory=list)
    xref: list[np.ndarray] = field(default_factory=list)
    arrival_s: float | None = None


@dataclass
class SimResult:
    scenario: str
    method: str
    outcome: str
    t_end: float
    traces: dict[str, AircraftTrace]
    obstacles: dict[str, np.ndarray]  # id -> (K, 2) positions
    monitor: OutcomeMonitor
    planned_order: dict[str, list[str]]
    plans: list[IntersectionPlan]  # Alg. 1 per intersection (the paper's Fig. 3)
    solve_ms: list[float]
    events: Counter
    dt: float
    start_times: dict[str, float]
    refusal: Unresolvable | None = None  # why a scenario was refused (outcome "refused")
    replans: int = 0
    hold_stops: int = 0  # re-timings to stop at a hold

    @property
    def min_clearance(self) -> list[float]:
        return self.monitor.min_clearance

    @property
    def min_h(self) -> list[float]:
        return self.monitor.min_h

    @property
    def collisions(self) -> int:
        return 1 if self.outcome == "collision" else 0

    @property
    def passing_order(self) -> dict[str, list[str]]:
        return self.monitor.passing_order()

    @property
    def comp_time_s(self) -> float | None:
        return self.monitor.comp_time

    @property
    def acc_vars(self) -> dict[str, float | None]:
        return {i: self.monitor.acc_var(i, self.dt) for i in self.traces}

    @property
    def avg_acc_var(self) -> float | None:
        vals = [v for v in self.acc_vars.values() if v is not None]
        return float(np.mean(vals)) if vals and self.outcome == "completed" else None


def initial_state(spec) -> np.ndarray:
    wp = np.array(spec.waypoints)
    d = wp[1] - wp[0]
    return np.array([wp[0, 0], wp[0, 1], np.arctan2(d[1], d[0]), 0.0])


# ------------------------------------------------------------------------ the methods
class _Fixed:
    """References that never change (naive MPC-CBF)."""

    def __init__(self, refs: dict[str, Reference]) -> None:
        self.refs = refs
        self.replans = self.hold_stops = 0

    def step(self, t: float, x: dict[str, np.ndarray], arrived: set[str]) -> tuple[dict[str, Reference], dict[str, str]]:
        return self.refs, {}


class _WaitAndGo:
    def __init__(self, coordinator: WaitAndGo, refs: dict[str, Reference]) -> None:
        self.coordinator, self.refs = coordinator, refs
        self.replans = self.hold_stops = 0

    def step(self, t: float, x: dict[str, np.ndarray], arrived: set[str]) -> tuple[dict[str, Reference], dict[str, str]]:
        self.refs.update(self.coordinator.update(t, x))
        return self.refs, self.coordinator.reasons()


class _SafeTaxi:
    """Each aircraft's order guard on its flight plan; the traffic's releases and re-plans."""

    def __init__(self, scenario: Scenario, traffic: Traffic, routes: dict[str, Route]) -> None:
        self.scenario, self.traffic, self.routes = scenario, traffic, routes
        self.specs = {s.id: s for s in scenario.aircraft}
        self.guards: dict[str, OrderGuard] = {}
        self._take_plans()

    @property
    def replans(self) -> int:
        return self.traffic.replans

    @property
    def hold_stops(self) -> int:
        return sum(g.stops for g in self.guards.values())

    def _take_plans(self) -> None:
        for a, fp in self.traffic.flight_plans.items():
            self.guards[a] = OrderGuard(self.routes[a], fp.reference, [h.guard_hold for h in fp.holds],
                                        self.specs[a].speed, self.scenario.planner.accel, self.scenario.dt)

    def step(self, t: float, x: dict[str, np.ndarray], arrived: set[str]) -> tuple[dict[str, Reference], dict[str, str]]:
        up = self.traffic.observe(t, {a: x[a][:2] for a in x}, {a: float(x[a][3]) for a in x}, arrived)
        if up.replanned:  # each aircraft re-timed takes the re-plan's holds and re-times (the others keep theirs)
            for a, fp in self.traffic.flight_plans.items():
                if fp.version == self.traffic.version:
                    self.guards[a].retime(t, self.traffic.progress[a], float(x[a][3]), [h.guard_hold for h in fp.holds])
        for a, ks in up.releases.items():
            for k in ks:
                self.guards[a].release(k)
        refs, reasons = {}, {}
        for a, g in self.guards.items():
            refs[a] = g.update(t)
            fp = self.traffic.flight_plans.get(a)
            if g.stopping_for is not None and fp is not None and g.stopping_for < len(fp.holds):
                reasons[a] = f"holding for {fp.holds[g.stopping_for].leader}"
        return refs, reasons


# ------------------------------------------------------------------------ the loop
def simulate(scenario: Scenario, method: str, progress: Callable[[float], None] | None = None) -> SimResult:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    dt = scenario.dt
    n_h = scenario.controller.horizon
    specs = {s.id: s for s in scenario.aircraft}
    ids = list(specs)
    routes = {i: route_of(specs[i], scenario.controller.phi_max) for i in ids}
    plans = plan_intersections(scenario)
    monitor = OutcomeMonitor(
        {i: AircraftInfo(specs[i].radius, tuple(specs[i].waypoints[-1]), specs[i].start_time) for i in ids},
        {o.id: o.radius for o in scenario.obstacles}, scenario.controller.d_safe, scenario.goal_tolerance,
        scenario.deadlock_time, scenario.max_time,
        [(i.id, tuple(i.center), i.radius) for i in scenario.intersections])
    traces = {i: AircraftTrace(i) for i in ids}
    planned = {p.intersection.id: p.passing_order for p in plans}
    if method == "safetaxi":
        try:
            traffic = Traffic(members_of(scenario), intersections_of(scenario), coordination_params(scenario),
                              dt=dt, replan_tolerance_s=scenario.planner.replan_tolerance_s,
                              replan_interval_s=scenario.planner.replan_interval_s)
        except Unresolvable as exc:
            monitor.outcome = "refused"
            return SimResult(scenario.name, method, "refused", 0.0, traces, {}, monitor, planned, plans, [],
                             Counter(), dt, {i: specs[i].start_time for i in ids}, refusal=exc)
        driver = _SafeTaxi(scenario, traffic, routes)
        planned = traffic.passing_order()
    elif method == "naive":
        driver = _Fixed(eta_references(scenario, plans))
    else:
        wag = WaitAndGo(scenario, routes)
        driver = _WaitAndGo(wag, wag.initial_references())
        planned = {}

    ctrl = {i: MpcController(scenario.controller, specs[i].length, capacity=scenario.max_obstacles) for i in ids}
    c = scenario.controller
    horizon_s = c.v_max / c.beta_max + 2 * dt  # the backup can always finish braking inside it
    nets = {i: SafetyNet(length=specs[i].length, d_safe=c.d_safe, dt=dt, beta_max=c.beta_max, horizon_s=horizon_s)
            for i in ids}
    x = {i: initial_state(specs[i]) for i in ids}
    obs_pos = {o.id: np.array(o.position, float) for o in scenario.obstacles}
    obs_vel = {o.id: np.array(o.velocity, float) for o in scenario.obstacles}
    obs_rad = {o.id: o.radius for o in scenario.obstacles}
    obs_hist: dict[str, list[np.ndarray]] = {o: [] for o in obs_pos}
    solve_ms: list[float] = []
    events: Counter = Counter()
    reasons: dict[str, str] = {}
    steps = int(round(scenario.max_time / dt))
    t = 0.0
    for k in range(steps + 1):
        t = k * dt
        for o in obs_pos:
            obs_hist[o].append(obs_pos[o].copy())
        outcome = monitor.step(t, x, {o: (obs_pos[o], obs_vel[o]) for o in obs_pos}, reasons)
        if outcome is not None:
            _record(traces, x, t, None)
            break
        arrived = set(monitor.arrivals)
        refs, reasons = driver.step(t, x, arrived)
        u = {}
        for i in ids:
            tr = traces[i]
            if i in arrived:  # parked at its goal: brakes, stays a body the others keep clear of
                u[i] = nets[i].brake(x[i])
                tr.source.append(PARKED)
                tr.xref.append(x[i].copy())
                continue
            obstacles, radii, bodies = [], [], []
            for o in obs_pos:
                obstacles.append(predict_constant_velocity(obs_pos[o], obs_vel[o], n_h, dt))
                radii.append(obs_rad[o])
                bodies.append(Body(o, obs_pos[o], obs_vel[o], obs_rad[o]))
            for j in ids:
                if j != i:
                    vj = (0.0 if j in arrived else x[j][3]) * np.array([np.cos(x[j][2]), np.sin(x[j][2])])
                    obstacles.append(predict_constant_velocity(x[j][:2], vj, n_h, dt))
                    radii.append(specs[j].radius)
                    bodies.append(Body(j, x[j][:2], vj, specs[j].radius, decel=c.beta_max))
            xref = refs[i].window(t, n_h)
            cmd = ctrl[i].control(x[i], xref, np.array(obstacles).reshape(-1, n_h + 1, 2), np.array(radii))
            solve_ms.append(cmd.result.solve_ms)
            verdict = nets[i].check(x[i], cmd.u, bodies)
            source = cmd.source if verdict.safe else "safety_net"
            if cmd.source != "mpc":
                events[cmd.source] += 1
                events[cmd.result.status.value] += 1
                reasons.setdefault(i, f"solver: {cmd.result.status.value} -> {cmd.source}")
            if not verdict.safe:
                events["safety_net"] += 1
                reasons[i] = (f"giving way to {verdict.body}" if verdict.giving_way
                              else f"safety net: {verdict.body} in {verdict.t_hit:.1f} s")
            u[i] = verdict.u
            tr.source.append(source)
            tr.xref.append(xref[0])
        _record(traces, x, t, u)
        for i in ids:
            x[i] = step(x[i], u[i], dt, specs[i].length)
            x[i][3] = max(x[i][3], 0.0)
        for o in obs_pos:
            obs_pos[o] = obs_pos[o] + dt * obs_vel[o]
        if progress is not None:
            progress(t)
    outcome = monitor.outcome or "timeout"
    for i, tr in traces.items():
        tr.arrival_s = monitor.arrivals.get(i)
    return SimResult(
        scenario=scenario.name, method=method, outcome=outcome, t_end=t, traces=traces,
        obstacles={o: np.array(v) for o, v in obs_hist.items()}, monitor=monitor, planned_order=planned,
        plans=plans, solve_ms=solve_ms, events=events, dt=dt, start_times={i: specs[i].start_time for i in ids},
        replans=driver.replans, hold_stops=driver.hold_stops,
    )


def _record(traces, x, t, u) -> None:
    for i, tr in traces.items():
        tr.t.append(t)
        tr.x.append(x[i].copy())
        tr.u.append(np.zeros(2) if u is None else u[i])
