"""Closed-loop simulation of n aircraft and m obstacles (the paper's Sec. IV-A comparison).

Every aircraft runs its own D-CBF MPC (decentralized): its obstacles are the
scenario's obstacles, predicted with their known dynamics (eq. (2)), and every
other aircraft, predicted at its current velocity; nothing else is shared.
The plant is eq. (1) itself. Outcomes:

* ``completed``: every aircraft within ``goal_tolerance`` of its goal;
* ``collision``: some clearance (centre distance minus both radii) < 0;
* ``deadlock``: for ``deadlock_time`` no aircraft that has started and not
  arrived moved faster than ``PROGRESS_SPEED``;
* ``timeout``: ``max_time`` reached first.

Metrics (definitions in the README): comp-time = time at which the last
aircraft reaches its goal; acc-var of an aircraft = variance of its
longitudinal acceleration (v_{k+1} - v_k) / dt over the steps from its start
to its arrival; avg-acc-var = mean over aircraft.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .controller import MpcController
from .model import predict_constant_velocity, step
from .planner import IntersectionPlan, eta_references, plan_intersections, safetaxi_references
from .scenario import Scenario
from .wait_and_go import WaitAndGo

METHODS = ("safetaxi", "wait-and-go", "naive")
PROGRESS_SPEED = 0.02  # m/s


@dataclass
class AircraftTrace:
    id: str
    t: list[float] = field(default_factory=list)
    x: list[np.ndarray] = field(default_factory=list)
    u: list[np.ndarray] = field(default_factory=list)
    source: list[str] = field(default_factory=list)
    xref: list[np.ndarray] = field(default_factory=list)
    arrival_s: float | None = None

    def acc_var(self, dt: float, start: float) -> float | None:
        t = np.array(self.t)
        v = np.array(self.x)[:, 3]
        end = self.arrival_s if self.arrival_s is not None else t[-1]
        acc = np.diff(v) / dt
        mask = (t[:-1] >= start) & (t[:-1] < end)
        return float(np.var(acc[mask])) if mask.any() else None


@dataclass
class SimResult:
    scenario: str
    method: str
    outcome: str
    t_end: float
    traces: dict[str, AircraftTrace]
    obstacles: dict[str, np.ndarray]  # id -> (K, 2) positions
    min_clearance: list[float]  # per step
    min_h: list[float]  # per step
    collisions: int
    passing_order: dict[str, list[str]]  # observed zone entry order
    planned_order: dict[str, list[str]]
    plans: list[IntersectionPlan]
    solve_ms: list[float]
    events: Counter
    dt: float
    start_times: dict[str, float]

    @property
    def comp_time_s(self) -> float | None:
        if self.outcome != "completed":
            return None
        return max(tr.arrival_s for tr in self.traces.values())

    @property
    def acc_vars(self) -> dict[str, float | None]:
        return {i: tr.acc_var(self.dt, self.start_times[i]) for i, tr in self.traces.items()}

    @property
    def avg_acc_var(self) -> float | None:
        vals = [v for v in self.acc_vars.values() if v is not None]
        return float(np.mean(vals)) if vals and self.outcome == "completed" else None


def initial_state(spec) -> np.ndarray:
    wp = np.array(spec.waypoints)
    d = wp[1] - wp[0]
    return np.array([wp[0, 0], wp[0, 1], np.arctan2(d[1], d[0]), 0.0])


def simulate(scenario: Scenario, method: str, progress: Callable[[float], None] | None = None) -> SimResult:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    dt = scenario.dt
    n_h = scenario.controller.horizon
    plans = plan_intersections(scenario)
    eta_refs = eta_references(scenario, plans)
    coordinator = None
    if method == "safetaxi":
        refs = safetaxi_references(scenario, plans)
    elif method == "naive":
        refs = eta_refs
    else:
        coordinator = WaitAndGo(scenario, plans[0] if plans else None)
        refs = coordinator.initial_references(eta_refs)

    specs = {s.id: s for s in scenario.aircraft}
    ids = list(specs)
    ctrl = {i: MpcController(scenario.controller, specs[i].length, capacity=scenario.max_obstacles) for i in ids}
    x = {i: initial_state(specs[i]) for i in ids}
    traces = {i: AircraftTrace(i) for i in ids}
    goals = {i: np.array(specs[i].waypoints[-1]) for i in ids}
    obs_pos = {o.id: np.array(o.position, float) for o in scenario.obstacles}
    obs_vel = {o.id: np.array(o.velocity, float) for o in scenario.obstacles}
    obs_rad = {o.id: o.radius for o in scenario.obstacles}
    obs_hist = {o: [] for o in obs_pos}
    d_safe = scenario.controller.d_safe
    entered: dict[str, list[str]] = {p.intersection.id: [] for p in plans}
    solve_ms: list[float] = []
    min_clear: list[float] = []
    min_h: list[float] = []
    events: Counter = Counter()
    collisions = 0
    last_progress = 0.0
    outcome = "timeout"
    steps = int(round(scenario.max_time / dt))
    t = 0.0
    for k in range(steps + 1):
        t = k * dt
        for o in obs_pos:
            obs_hist[o].append(obs_pos[o].copy())
        clear, hmin = _safety(x, specs, obs_pos, obs_rad, d_safe)
        min_clear.append(clear)
        min_h.append(hmin)
        if clear < 0:
            collisions += 1
            outcome = "collision"
            _record(traces, x, t, None)
            break
        for i in ids:
            if traces[i].arrival_s is None and np.linalg.norm(x[i][:2] - goals[i]) <= scenario.goal_tolerance:
                traces[i].arrival_s = t
            for p in plans:
                c = np.array(p.intersection.center)
                if i not in entered[p.intersection.id] and np.linalg.norm(x[i][:2] - c) < p.intersection.radius:
                    entered[p.intersection.id].append(i)
        if all(tr.arrival_s is not None for tr in traces.values()):
            outcome = "completed"
            _record(traces, x, t, None)
            break
        active = [i for i in ids if traces[i].arrival_s is None and t >= specs[i].start_time]
        waiting_to_start = any(t < specs[i].start_time for i in ids)
        if waiting_to_start or any(x[i][3] > PROGRESS_SPEED for i in active):
            last_progress = t
        elif t - last_progress >= scenario.deadlock_time:
            outcome = "deadlock"
            _record(traces, x, t, None)
            break
        if k == steps:
            _record(traces, x, t, None)
            break
        if coordinator is not None:
            refs.update(coordinator.update(t, x))

        u = {}
        for i in ids:
            obstacles, radii = [], []
            for o in obs_pos:
                obstacles.append(predict_constant_velocity(obs_pos[o], obs_vel[o], n_h, dt))
                radii.append(obs_rad[o])
            for j in ids:
                if j != i:
                    vj = x[j][3] * np.array([np.cos(x[j][2]), np.sin(x[j][2])])
                    obstacles.append(predict_constant_velocity(x[j][:2], vj, n_h, dt))
                    radii.append(specs[j].radius)
            xref = refs[i].window(t, n_h)
            cmd = ctrl[i].control(x[i], xref, np.array(obstacles).reshape(-1, n_h + 1, 2), np.array(radii))
            solve_ms.append(cmd.result.solve_ms)
            if cmd.source != "mpc":
                events[cmd.source] += 1
                events[cmd.result.status.value] += 1
            u[i] = cmd.u
            tr = traces[i]
            tr.source.append(cmd.source)
            tr.xref.append(xref[0])
        _record(traces, x, t, u)
        for i in ids:
            x[i] = step(x[i], u[i], dt, specs[i].length)
        for o in obs_pos:
            obs_pos[o] = obs_pos[o] + dt * obs_vel[o]
        if progress is not None:
            progress(t)

    planned = {p.intersection.id: p.passing_order for p in plans}
    if method == "wait-and-go" and plans:
        planned = {plans[0].intersection.id: list(coordinator.grants)}
    return SimResult(
        scenario=scenario.name, method=method, outcome=outcome, t_end=t, traces=traces,
        obstacles={o: np.array(v) for o, v in obs_hist.items()}, min_clearance=min_clear, min_h=min_h,
        collisions=collisions, passing_order=entered, planned_order=planned, plans=plans, solve_ms=solve_ms,
        events=events, dt=dt, start_times={i: specs[i].start_time for i in ids},
    )


def _record(traces, x, t, u) -> None:
    for i, tr in traces.items():
        tr.t.append(t)
        tr.x.append(x[i].copy())
        tr.u.append(np.zeros(2) if u is None else u[i])


def _safety(x, specs, obs_pos, obs_rad, d_safe) -> tuple[float, float]:
    """Minimum clearance (m) and minimum D-CBF value h over all pairs at this instant."""
    ids = list(x)
    clear, hmin = np.inf, np.inf
    for a, i in enumerate(ids):
        p = x[i][:2]
        for j in ids[a + 1:]:
            dist = float(np.linalg.norm(p - x[j][:2]))
            clear = min(clear, dist - specs[i].radius - specs[j].radius)
            hmin = min(hmin, dist**2 - (specs[j].radius + d_safe) ** 2, dist**2 - (specs[i].radius + d_safe) ** 2)
        for o, pos in obs_pos.items():
            dist = float(np.linalg.norm(p - pos))
            clear = min(clear, dist - specs[i].radius - obs_rad[o])
            hmin = min(hmin, dist**2 - (obs_rad[o] + d_safe) ** 2)
    return clear, hmin
