"""A HIL run's outcome, safety and metrics, on the plant truth (as ``closed_loop.simulate``
judges a simulation):

* ``completed``: every aircraft within ``goal_tolerance`` of its goal;
* ``collision``: a clearance (centre distance minus both radii) < 0;
* ``deadlock``: ``deadlock_time`` without any started, unarrived aircraft faster than
  ``PROGRESS_SPEED`` (while an operator has yet to start an aircraft, it waits);
* ``timeout``: ``max_time``.

Checked every tick from scenario time 0; the traces (speed and state) and the safety
minima are sampled on the 0.1 s grid, as the simulation's steps, and the metrics
(acc-var, the trace hash) come from those samples.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Callable, Mapping, Optional, Protocol

import numpy as np

from safetaxi.core.closed_loop import PROGRESS_SPEED
from safetaxi.core.scenario import AircraftSpec, Scenario

from .bodies import ObstacleBody

SAMPLE_DT_S = 0.1  # the traces' grid: the companions' control period


class PlantView(Protocol):
    """What the monitor reads of an aircraft every tick."""

    spec: AircraftSpec
    state: tuple[float, float, float, float]  # plant truth: px, py (ENU m), theta (rad), v (m/s)


@dataclass
class AircraftTrack:
    goal: tuple[float, float]
    arrival_s: Optional[float] = None
    v_trace: list[tuple[float, float]] = field(default_factory=list)  # (t, v) every 0.1 s
    x_trace: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # (t, *state)


class OutcomeMonitor:
    """The outcome check of a run and what it measures on the way (module text).

    ``operator_started(aircraft)``: when an operator, not the clock, starts the aircraft,
    whether it has started (the deadlock clock waits for that); None otherwise."""

    def __init__(self, scenario: Scenario, aircraft: Mapping[str, PlantView],
                 obstacles: Mapping[str, ObstacleBody],
                 operator_started: Optional[Callable[[str], bool]] = None) -> None:
        self.scenario = scenario
        self.aircraft = aircraft
        self.obstacles = obstacles
        self.operator_started = operator_started
        self.tracks = {aid: AircraftTrack((float(a.spec.waypoints[-1][0]), float(a.spec.waypoints[-1][1])))
                       for aid, a in aircraft.items()}
        self.min_clear: list[float] = []
        self.min_h: list[float] = []
        self.obs_min_clear = {oid: math.inf for oid in obstacles}
        self.entered: dict[str, list[str]] = {i.id: [] for i in scenario.intersections}
        self._last_progress = 0.0

    def safety(self, t: float) -> tuple[float, float]:
        """Smallest clearance (m) and D-CBF value h over every pair at scenario time t."""
        # scalar math, not numpy: every tick, every pair (2-vectors cost more in numpy calls)
        d_safe = self.scenario.controller.d_safe
        ids = list(self.aircraft)
        clear, hmin = math.inf, math.inf
        obstacles = [(oid, ob, ob.position(t)) for oid, ob in self.obstacles.items()]
        for n, i in enumerate(ids):
            ai = self.aircraft[i]
            px, py = ai.state[0], ai.state[1]
            for j in ids[n + 1:]:
                aj = self.aircraft[j]
                dist = math.hypot(px - aj.state[0], py - aj.state[1])
                clear = min(clear, dist - ai.spec.radius - aj.spec.radius)
                hmin = min(hmin, dist ** 2 - (aj.spec.radius + d_safe) ** 2, dist ** 2 - (ai.spec.radius + d_safe) ** 2)
            for oid, ob, q in obstacles:
                if q is None:
                    continue
                dist = math.hypot(px - float(q[0]), py - float(q[1]))
                c = dist - ai.spec.radius - ob.radius
                self.obs_min_clear[oid] = min(self.obs_min_clear[oid], c)
                clear = min(clear, c)
                hmin = min(hmin, dist ** 2 - (ob.radius + d_safe) ** 2)
        return clear, hmin

    def check(self, t: float, sample: bool) -> Optional[str]:
        """The outcome at scenario time t, or None while the run goes on; ``sample``: a tick
        of the 0.1 s grid (traces, safety minima, the deadlock clock)."""
        clear, hmin = self.safety(t)
        if sample:
            self.min_clear.append(clear)
            self.min_h.append(hmin)
            for aid, a in self.aircraft.items():
                self.tracks[aid].v_trace.append((round(t, 3), a.state[3]))
                self.tracks[aid].x_trace.append((round(t, 3), *a.state))
        if clear < 0:
            self.min_clear.append(clear)
            self.min_h.append(hmin)
            return "collision"
        self._arrivals_and_entries(t)
        if all(tr.arrival_s is not None for tr in self.tracks.values()):
            return "completed"
        if sample and self._deadlocked(t):
            return "deadlock"
        if t >= self.scenario.max_time - 1e-9:
            return "timeout"
        return None

    def _arrivals_and_entries(self, t: float) -> None:
        for aid, a in self.aircraft.items():
            px, py = a.state[0], a.state[1]
            tr = self.tracks[aid]
            if tr.arrival_s is None and math.hypot(px - tr.goal[0], py - tr.goal[1]) <= self.scenario.goal_tolerance:
                tr.arrival_s = round(t, 3)
            for inter in self.scenario.intersections:
                if aid not in self.entered[inter.id] and \
                        math.hypot(px - inter.center[0], py - inter.center[1]) < inter.radius:
                    self.entered[inter.id].append(aid)

    def _deadlocked(self, t: float) -> bool:
        active = [aid for aid, a in self.aircraft.items()
                  if self.tracks[aid].arrival_s is None and t >= a.spec.start_time]
        waiting = any(t < a.spec.start_time for a in self.aircraft.values())
        if self.operator_started is not None:
            waiting = waiting or any(not self.operator_started(aid) for aid in active)
        if waiting or any(self.aircraft[aid].state[3] > PROGRESS_SPEED for aid in active):
            self._last_progress = t
            return False
        return t - self._last_progress >= self.scenario.deadlock_time

    # ------------------------------------------------------------ metrics
    def acc_var(self, aid: str) -> Optional[float]:
        """Variance of the aircraft's longitudinal acceleration from its start to its arrival."""
        tr = self.tracks[aid]
        v = np.array(tr.v_trace) if tr.v_trace else np.zeros((0, 2))
        if len(v) < 3:
            return None
        end = tr.arrival_s if tr.arrival_s is not None else v[-1, 0]
        acc = np.diff(v[:, 1]) / SAMPLE_DT_S
        mask = (v[:-1, 0] >= self.aircraft[aid].spec.start_time) & (v[:-1, 0] < end)
        return float(np.var(acc[mask])) if mask.any() else None

    def trace_sha256(self) -> str:
        """Hash of every aircraft's sampled plant state: equal lockstep runs give equal hashes."""
        h = hashlib.sha256()
        for aid, tr in self.tracks.items():
            h.update(aid.encode())
            h.update(np.round(np.array(tr.x_trace, float), 6).tobytes())
        return h.hexdigest()


__all__ = ["OutcomeMonitor", "AircraftTrack", "PlantView", "SAMPLE_DT_S"]
