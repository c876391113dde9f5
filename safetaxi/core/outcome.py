"""How a run ended and why: one monitor of the bodies' true states, the same for ``simulate``
and the HIL harness.

Fed every step with the true state of every aircraft and obstacle, it decides the outcome:

* ``collision``: some aircraft touched another body (centre distance below the sum of the
  radii) while the aircraft was moving, or two aircraft touched;
* ``deadlock``: for ``deadlock_time`` no aircraft that has started and not arrived moved
  faster than ``PROGRESS_SPEED``, and no moving obstacle was near one of them (an aircraft
  waiting for a cart to pass is not deadlocked; one blocked for good is);
* ``completed``: every aircraft within ``goal_tolerance`` of its goal (they stay there, parked,
  as bodies the others keep clear of);
* ``timeout``: ``max_time`` first.

Every pair's D-CBF value h = ||p_i - o_j||^2 - (r_j + d_safe)^2 is watched: an episode with
h < 0 is an *incident*, reported with the two bodies, the time, where, both speeds and the
worst h and clearance. An incident in which an unplanned obstacle moved into an aircraft that
was at rest is ``struck_while_stopped`` (no command of the aircraft could have avoided it): it
is reported, and kept out of ``min_h`` and of the outcome; every other one counts.

Each aircraft's state of mind (``reasons``: "holding for a3", "safety net: cart1", "solver:
infeasible"...) is kept, so a deadlock names who was stuck where and the last reason.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

PROGRESS_SPEED = 0.02  # m/s: slower than this is "not moving"
AT_REST = 0.02  # m/s: an aircraft at rest for the struck-while-stopped rule
#: a moving obstacle this close (m, beyond both radii and d_safe) to a waiting aircraft means
#: the aircraft may be waiting for it: no deadlock while it moves
OBSTACLE_INFLUENCE_M = 2.0

COLLISION, INCIDENT, STRUCK = "collision", "h_violation", "struck_while_stopped"


@dataclass
class Incident:
    kind: str  # COLLISION | INCIDENT | STRUCK
    bodies: tuple[str, str]  # the aircraft first
    t: float  # s, when it started
    position: tuple[float, float]  # ENU m, the aircraft's
    speeds: tuple[float, float]  # m/s, aircraft and other body at the start
    min_h: float  # m^2, worst D-CBF value over the episode
    min_clearance: float  # m, worst centre distance minus both radii
    t_end: float | None = None


@dataclass
class Stuck:
    aircraft: str
    position: tuple[float, float]
    since: float
    reason: str


@dataclass(frozen=True)
class AircraftInfo:
    radius: float
    goal: tuple[float, float]
    start_time: float = 0.0


@dataclass
class OutcomeMonitor:
    aircraft: Mapping[str, AircraftInfo]
    obstacle_radius: Mapping[str, float]
    d_safe: float
    goal_tolerance: float
    deadlock_time: float
    max_time: float
    intersections: Sequence[tuple[str, tuple[float, float], float]] = ()  # (id, centre, radius)
    outcome: str | None = None
    arrivals: dict[str, float] = field(default_factory=dict)
    entries: dict[str, dict[str, float]] = field(default_factory=dict)  # intersection -> aircraft -> t
    incidents: list[Incident] = field(default_factory=list)
    min_clearance: list[float] = field(default_factory=list)  # per sample
    min_h: list[float] = field(default_factory=list)  # per sample, struck-while-stopped left out
    speeds: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # (t, v) per sample
    reasons: dict[str, str] = field(default_factory=dict)
    stuck: list[Stuck] = field(default_factory=list)
    collided: Incident | None = None

    def __post_init__(self) -> None:
        self._open: dict[tuple[str, str], Incident] = {}
        self._last_progress = 0.0
        self._still_since: dict[str, float] = {}
        for a in self.aircraft:
            self.speeds[a] = []
        for ident, _c, _r in self.intersections:
            self.entries[ident] = {}

    # ------------------------------------------------------------------ the check
    def step(self, t: float, states: Mapping[str, Sequence[float]],
             obstacles: Mapping[str, tuple[Sequence[float], Sequence[float]]],
             reasons: Mapping[str, str] | None = None, sample: bool = True, pending: bool = False) -> str | None:
        """One instant: ``states`` per aircraft [x, y, theta, v]; ``obstacles`` per body
        (position, velocity) (absent: not on the floor). ``sample``: an instant of the metrics'
        grid (the deadlock clock, min h, speeds); ``pending``: someone is yet to start an
        aircraft (an operator's approval): no deadlock meanwhile. Returns the outcome once
        decided."""
        self.reasons = dict(reasons or {})
        clear, hmin = self._pairs(t, states, obstacles)
        if sample:
            self.min_clearance.append(clear)
            self.min_h.append(hmin)
            for a, x in states.items():
                self.speeds[a].append((round(t, 3), float(x[3])))
        if self.collided is not None:
            if not sample:
                self.min_clearance.append(clear)
                self.min_h.append(hmin)
            self.outcome = COLLISION
            return self.outcome
        for a, x in states.items():
            info = self.aircraft[a]
            if a not in self.arrivals and math.hypot(x[0] - info.goal[0], x[1] - info.goal[1]) <= self.goal_tolerance:
                self.arrivals[a] = round(t, 3)
            for ident, c, r in self.intersections:
                if a not in self.entries[ident] and math.hypot(x[0] - c[0], x[1] - c[1]) < r:
                    self.entries[ident][a] = round(t, 3)
        if len(self.arrivals) == len(self.aircraft):
            self.outcome = "completed"
        elif sample and self._deadlocked(t, states, obstacles, pending):
            self.outcome = "deadlock"
        elif t >= self.max_time - 1e-9:
            self.outcome = "timeout"
        return self.outcome

    def _pairs(self, t: float, states: Mapping[str, Sequence[float]],
               obstacles: Mapping[str, tuple[Sequence[float], Sequence[float]]]) -> tuple[float, float]:
        # scalar maths: every pair at every step
        ids = list(states)
        clear, hmin = math.inf, math.inf
        for n, i in enumerate(ids):
            xi = states[i]
            ri = self.aircraft[i].radius
            for j in ids[n + 1:]:
                xj = states[j]
                rj = self.aircraft[j].radius
                d = math.hypot(xi[0] - xj[0], xi[1] - xj[1])
                c = d - ri - rj
                h = min(d * d - (rj + self.d_safe) ** 2, d * d - (ri + self.d_safe) ** 2)
                clear = min(clear, c)
                hmin = min(hmin, h)
                self._episode(t, i, j, xi, float(xj[3]), h, c, struck=False)
            for o, (p, v) in obstacles.items():
                ro = self.obstacle_radius[o]
                d = math.hypot(xi[0] - p[0], xi[1] - p[1])
                c = d - ri - ro
                h = d * d - (ro + self.d_safe) ** 2
                speed_o = math.hypot(v[0], v[1])
                key = (i, o)
                struck = key in self._open and self._open[key].kind == STRUCK or \
                    (key not in self._open and abs(float(xi[3])) < AT_REST and speed_o > AT_REST
                     and (p[0] - xi[0]) * v[0] + (p[1] - xi[1]) * v[1] < 0.0)
                if not struck:
                    clear = min(clear, c)
                    hmin = min(hmin, h)
                self._episode(t, i, o, xi, speed_o, h, c, struck=struck)
        return clear, hmin

    def _episode(self, t: float, a: str, b: str, xa: Sequence[float], vb: float, h: float, c: float,
                 struck: bool) -> None:
        key = (a, b)
        inc = self._open.get(key)
        if h < 0.0:
            if inc is None:
                kind = STRUCK if struck else INCIDENT
                inc = Incident(kind, (a, b), t, (float(xa[0]), float(xa[1])), (float(xa[3]), vb), h, c)
                self._open[key] = inc
                self.incidents.append(inc)
            inc.min_h = min(inc.min_h, h)
            inc.min_clearance = min(inc.min_clearance, c)
            if c < 0.0 and inc.kind != STRUCK:
                inc.kind = COLLISION
                if self.collided is None:
                    self.collided = inc
        elif inc is not None:
            inc.t_end = t
            del self._open[key]

    def _deadlocked(self, t: float, states: Mapping[str, Sequence[float]],
                    obstacles: Mapping[str, tuple[Sequence[float], Sequence[float]]], pending: bool) -> bool:
        waiting = pending or any(t < self.aircraft[a].start_time for a in states)
        active = [a for a in states if a not in self.arrivals and t >= self.aircraft[a].start_time]
        moving = [a for a in active if float(states[a][3]) > PROGRESS_SPEED]
        for a in active:
            if a in moving:
                self._still_since.pop(a, None)
            else:
                self._still_since.setdefault(a, t)
        near_moving_obstacle = False
        for a in active:
            x = states[a]
            for o, (p, v) in obstacles.items():
                if math.hypot(v[0], v[1]) > AT_REST and math.hypot(x[0] - p[0], x[1] - p[1]) <= \
                        self.aircraft[a].radius + self.obstacle_radius[o] + self.d_safe + OBSTACLE_INFLUENCE_M:
                    near_moving_obstacle = True
        if waiting or moving or near_moving_obstacle or not active:
            self._last_progress = t
            return False
        if t - self._last_progress < self.deadlock_time:
            return False
        self.stuck = [Stuck(a, (float(states[a][0]), float(states[a][1])), self._still_since.get(a, t),
                            self.reasons.get(a) or self._idle(a, states, obstacles)) for a in active]
        return True

    def _idle(self, a: str, states: Mapping[str, Sequence[float]],
              obstacles: Mapping[str, tuple[Sequence[float], Sequence[float]]]) -> str:
        """What an aircraft at rest with no reason of its own is next to."""
        x, info = states[a], self.aircraft[a]
        near = [(math.hypot(x[0] - y[0], x[1] - y[1]) - info.radius - self.aircraft[b].radius, b)
                for b, y in states.items() if b != a]
        near += [(math.hypot(x[0] - p[0], x[1] - p[1]) - info.radius - self.obstacle_radius[o], o)
                 for o, (p, _v) in obstacles.items()]
        gap, who = min(near, default=(math.inf, ""))
        goal = math.hypot(x[0] - info.goal[0], x[1] - info.goal[1])
        if gap <= self.d_safe + OBSTACLE_INFLUENCE_M:
            return f"at rest {gap:.2f} m from {who}, {goal:.2f} m from its goal"
        return f"at rest {goal:.2f} m from its goal, nothing near"

    # ------------------------------------------------------------------ metrics
    def acc_var(self, a: str, dt: float) -> float | None:
        """Variance of (v_{k+1} - v_k) / dt from the aircraft's start to its arrival."""
        tr = np.array(self.speeds[a]) if self.speeds[a] else np.zeros((0, 2))
        if len(tr) < 3:
            return None
        end = self.arrivals.get(a, tr[-1, 0])
        acc = np.diff(tr[:, 1]) / dt
        mask = (tr[:-1, 0] >= self.aircraft[a].start_time - 1e-9) & (tr[:-1, 0] < end)
        return float(np.var(acc[mask])) if mask.any() else None

    @property
    def comp_time(self) -> float | None:
        return max(self.arrivals.values()) if self.outcome == "completed" and self.arrivals else None

    def passing_order(self) -> dict[str, list[str]]:
        """Every aircraft that entered each intersection, in the order it entered."""
        return {k: [a for a, _t in sorted(v.items(), key=lambda x: (x[1], x[0]))] for k, v in self.entries.items()}

    @property
    def struck_while_stopped(self) -> list[Incident]:
        return [i for i in self.incidents if i.kind == STRUCK]

    @property
    def violations(self) -> list[Incident]:
        return [i for i in self.incidents if i.kind != STRUCK]


__all__ = ["OutcomeMonitor", "AircraftInfo", "Incident", "Stuck", "PROGRESS_SPEED", "AT_REST",
           "COLLISION", "INCIDENT", "STRUCK", "OBSTACLE_INFLUENCE_M"]
