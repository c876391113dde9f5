"""A HIL run's outcome, safety and metrics on the plant truth, judged by the core's monitor
(:class:`safetaxi.core.outcome.OutcomeMonitor`, the one ``simulate`` uses): collision,
deadlock (who was stuck where, and why), completed, timeout; every h < 0 incident with its
bodies, time, place and speeds; struck-while-stopped apart.

It is fed on the 0.1 s grid of the companions' control steps, as the simulation's steps; a
body's velocity is the one it moves at (scenario obstacles and fault obstacles move at
constant velocity). Each aircraft's last reason is what its companion last told the SOC
(its taxi state and STATUSTEXT). Besides, per obstacle its smallest clearance, and each
aircraft's sampled plant state for the trace hash.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Callable, Mapping, Optional, Protocol

import numpy as np

from safetaxi.core.outcome import AircraftInfo
from safetaxi.core.outcome import OutcomeMonitor as CoreMonitor
from safetaxi.core.scenario import AircraftSpec, Scenario

from .bodies import ObstacleBody

SAMPLE_DT_S = 0.1  # the traces' grid: the companions' control period


class PlantView(Protocol):
    """What the monitor reads of an aircraft every sample."""

    spec: AircraftSpec
    state: tuple[float, float, float, float]  # plant truth: px, py (ENU m), theta (rad), v (m/s)


@dataclass
class AircraftTrack:
    arrival_s: Optional[float] = None
    x_trace: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # (t, *state)


class OutcomeMonitor:
    """The outcome of a run and what it measures on the way (module text).

    ``operator_started(aircraft)``: when an operator, not the clock, starts the aircraft,
    whether it has started (no deadlock while one has not); ``reason(aircraft)``: its
    companion's last word, for a deadlock's report."""

    def __init__(self, scenario: Scenario, aircraft: Mapping[str, PlantView],
                 obstacles: Mapping[str, ObstacleBody],
                 operator_started: Optional[Callable[[str], bool]] = None,
                 reason: Optional[Callable[[str], str]] = None) -> None:
        self.scenario = scenario
        self.aircraft = aircraft
        self.obstacles = obstacles
        self.operator_started = operator_started
        self.reason = reason
        self.core = CoreMonitor(
            {aid: AircraftInfo(a.spec.radius, (float(a.spec.waypoints[-1][0]), float(a.spec.waypoints[-1][1])),
                               a.spec.start_time) for aid, a in aircraft.items()},
            {oid: o.radius for oid, o in obstacles.items()}, scenario.controller.d_safe, scenario.goal_tolerance,
            scenario.deadlock_time, scenario.max_time,
            [(i.id, tuple(i.center), i.radius) for i in scenario.intersections])
        self.tracks = {aid: AircraftTrack() for aid in aircraft}
        self.obs_min_clear = {oid: math.inf for oid in obstacles}

    def check(self, t: float, sample: bool) -> Optional[str]:
        """The outcome at scenario time t, or None while the run goes on; only the samples of
        the 0.1 s grid are judged."""
        if not sample:
            return None
        states = {aid: a.state for aid, a in self.aircraft.items()}
        bodies = {}
        for oid, ob in self.obstacles.items():
            q = ob.position(t)
            if q is None:
                continue
            bodies[oid] = (q, ob.v if t >= ob.t_move else np.zeros(2))
            for aid, a in self.aircraft.items():
                d = math.hypot(a.state[0] - float(q[0]), a.state[1] - float(q[1]))
                self.obs_min_clear[oid] = min(self.obs_min_clear[oid], d - a.spec.radius - ob.radius)
        for aid, a in self.aircraft.items():
            self.tracks[aid].x_trace.append((round(t, 3), *a.state))
        pending = self.operator_started is not None and any(
            not self.operator_started(aid) for aid in self.aircraft if aid not in self.core.arrivals)
        reasons = {aid: self.reason(aid) for aid in self.aircraft} if self.reason is not None else None
        outcome = self.core.step(t, states, bodies, reasons, pending=pending)
        for aid, tr in self.tracks.items():
            tr.arrival_s = self.core.arrivals.get(aid)
        return outcome

    # ------------------------------------------------------------ metrics
    @property
    def min_clear(self) -> list[float]:
        return self.core.min_clearance

    @property
    def min_h(self) -> list[float]:
        return self.core.min_h

    @property
    def entered(self) -> dict[str, list[str]]:
        return self.core.passing_order()

    def v_trace(self, aid: str) -> list[tuple[float, float]]:
        return self.core.speeds[aid]

    def acc_var(self, aid: str) -> Optional[float]:
        """Variance of the aircraft's longitudinal acceleration from its start to its arrival."""
        return self.core.acc_var(aid, SAMPLE_DT_S)

    def trace_sha256(self) -> str:
        """Hash of every aircraft's sampled plant state: equal lockstep runs give equal hashes."""
        h = hashlib.sha256()
        for aid, tr in self.tracks.items():
            h.update(aid.encode())
            h.update(np.round(np.array(tr.x_trace, float), 6).tobytes())
        return h.hexdigest()


__all__ = ["OutcomeMonitor", "AircraftTrack", "PlantView", "SAMPLE_DT_S"]
