"""The run-time half of the coordination, on each aircraft: never pass a hold before it is
released, and re-time the reference smoothly when it must wait.

The plan (:mod:`safetaxi.core.coordination`) times each aircraft so that it reaches each of
its holds ``gap_s`` after its leader passes the gate, so on schedule the release comes first
and nothing changes. When it has not come by the time the reference is within its stopping
distance of the hold (``v^2 / (2 decel)`` plus a margin), the reference is re-timed to come to
rest exactly at the hold: a minimum-snap segment of the along-route position s(t) from the
reference's current position, speed and acceleration to rest there (as long as needed to keep
the deceleration within ``decel``). When the release comes -- before or after it stopped --
the reference is re-timed again from where it is, at its speed, along the rest of the route
(the ETA law, :func:`safetaxi.core.reference.timing_knots`), no earlier than the plan at each
later hold. The reference is never cut: position, speed and acceleration stay continuous.

Releases come from whoever watches the leaders (:class:`Coordinator`; the SOC in operation,
the same class in ``simulate``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from .coordination import CoordinationParams
from .minsnap import min_snap
from .reference import Reference, ZoneTiming, route_reference, timing_knots
from .route import Route, eta

#: deceleration of a re-timed stop (m/s^2): firm, half the paper's |beta| <= 1; the planner
#: counts on it (CoordinationParams.hold_decel)
HOLD_DECEL = CoordinationParams.hold_decel
#: the stop is triggered this much (m) before the stopping distance would run out
HOLD_MARGIN_M = 0.05
STOP_SEARCH_STEPS = 30  # durations tried for a smooth stop (each 15 % longer)
#: an in-trail hold is released when the moving leader will be past its gate within this (s)
TRAIL_LOOKAHEAD_S = 1.5


@dataclass(frozen=True)
class GuardHold:
    """Hold ``index`` of a plan at arc length ``s``, planned to be reached at ``t_plan``."""

    index: int
    s: float
    t_plan: float


@dataclass
class OrderGuard:
    route: Route
    reference: Reference
    holds: Sequence[GuardHold]
    speed: float
    accel: float
    dt: float
    decel: float = HOLD_DECEL
    released: set[int] = field(default_factory=set)
    stopping_for: int | None = None  # the hold the reference is re-timed to stop at
    stops: int = 0  # re-timings to stop
    goes: int = 0  # re-timings to go on

    def release(self, index: int) -> None:
        self.released.add(int(index))

    def retime(self, t: float, s: float, v: float, holds: Sequence[GuardHold] | None = None) -> Reference:
        """Re-time the reference from the aircraft's own arc length ``s`` and speed ``v`` at t (after
        a stop, a late start, a re-plan), no earlier than planned at each hold ahead; a re-plan's
        ``holds`` replace the plan's (none of them released yet)."""
        if holds is not None:
            self.holds, self.released = list(holds), set()
        self.stopping_for = None
        self._go(t, float(s), max(float(v), 0.0), 0.0)
        return self.update(t)

    def pending(self, s: float) -> GuardHold | None:
        """The first unreleased hold not passed at arc length ``s``."""
        return next((h for h in self.holds if h.index not in self.released and h.s > s - 1e-6), None)

    def update(self, t: float) -> Reference:
        """The reference to track from ``t`` (re-timed when a hold needs it)."""
        s, v, a = self.reference.progress(t)
        if self.stopping_for is not None and self.stopping_for in self.released:
            self._go(t, s, v, a)
            s, v, a = self.reference.progress(t)
        h = self.pending(s)
        if h is not None and self.stopping_for != h.index:
            if h.s - s <= v * v / (2.0 * self.decel) + HOLD_MARGIN_M + v * self.dt:
                self._stop(t, s, v, a, h)
        return self.reference

    # ---------------------------------------------------------------- re-timing
    def _stop(self, t: float, s: float, v: float, a: float, h: GuardHold) -> None:
        self.reference = stop_reference(self.route, t, s, v, a, h.s, self.dt, self.decel)
        self.stopping_for = h.index
        self.stops += 1

    def _go(self, t: float, s: float, v: float, a: float) -> None:
        self.stopping_for = None
        later = [h for h in self.holds if h.s > s + 1e-6]
        self.reference = go_reference(self.route, t, s, v, a, later, self.speed, self.accel, self.dt)
        self.goes += 1


def stop_reference(route: Route, t: float, s: float, v: float, a: float, s_stop: float, dt: float,
                   decel: float) -> Reference:
    """From (s, v, a) at t to rest at ``s_stop``: one minimum-snap segment of s(t), long enough
    to keep the deceleration within ``decel`` and never run past ``s_stop``."""
    gap = max(s_stop - s, 0.0)
    v = max(v, 0.0)
    if gap < 1e-4 and v < 1e-3:
        return _constant(route, t, s, dt)
    duration = max(2.0 * gap / max(v, 1e-3), 4.0 * dt)
    for _ in range(STOP_SEARCH_STEPS):
        poly = min_snap(np.array([[s], [s + gap]]), np.array([t, t + duration]),
                        start_derivatives=np.array([[v], [a], [0.0]]))
        tt = t + np.linspace(0.0, duration, max(8, int(math.ceil(duration / dt)) * 2))
        vel, acc = poly.evaluate(tt, 1)[:, 0], poly.evaluate(tt, 2)[:, 0]
        pos = poly.evaluate(tt)[:, 0]
        if vel.min() >= -1e-6 and acc.min() >= -decel * 1.05 and pos.max() <= s + gap + 1e-6:
            return _sample(route, poly, t, t + duration, dt, s + gap)
        duration *= 1.15
    return _braking(route, t, s, v, s + gap, dt)


def go_reference(route: Route, t: float, s: float, v: float, a: float, later: Sequence[GuardHold],
                 speed: float, accel: float, dt: float) -> Reference:
    """From (s, v, a) at t along the rest of the route at the ETA law, no earlier than planned
    at each later hold (a delay there when the new law would be early)."""
    if route.length - s < 1e-3:
        return _constant(route, t, route.length, dt)
    rest = route.between(s, route.length)
    zones: list[ZoneTiming] = []
    shift = 0.0
    for h in sorted(later, key=lambda h: h.s):
        early = h.t_plan - (t + float(eta(h.s - s, speed, accel, 0.0, v)) + shift)
        if early > 1e-3:
            zones.append(ZoneTiming(h.s - s, h.s - s, early))
            shift += early
    v = max(v, 0.0)
    s_k, t_k = timing_knots(rest, speed, accel, t, zones, v)
    return route_reference(rest, s_k, t_k, dt, v0=v, a0=a if v > 0.05 else 0.0, s0=s)


def _braking(route: Route, t: float, s: float, v: float, s_stop: float, dt: float) -> Reference:
    """Too close for a smooth stop: constant deceleration to rest at ``s_stop`` (the
    stopping distance it has left; the controller and the safety net brake harder if they
    must)."""
    gap = max(s_stop - s, 1e-4)
    d = v * v / (2.0 * gap)
    n = max(2, int(math.ceil(v / max(d, 1e-6) / dt)) + 1)
    tau = np.minimum(dt * np.arange(n), v / max(d, 1e-6))
    ss = np.minimum(s + v * tau - 0.5 * d * tau * tau, s_stop)
    vv = np.maximum(v - d * tau, 0.0)
    vv[-1] = 0.0
    states = np.column_stack([route.points_at(ss), route.headings_at(ss), vv])
    return Reference(t, dt, states, ss)


def _constant(route: Route, t: float, s: float, dt: float) -> Reference:
    p = route.point_at(s)
    th = float(route.headings_at(np.array([s]))[0])
    return Reference(t, dt, np.array([[p[0], p[1], th, 0.0]]), np.array([s]))


def _sample(route: Route, poly, t0: float, t1: float, dt: float, s_max: float) -> Reference:
    n = int(math.ceil((t1 - t0) / dt - 1e-9)) + 1
    tt = np.minimum(t0 + dt * np.arange(n), t1)
    s = np.maximum.accumulate(np.clip(poly.evaluate(tt)[:, 0], 0.0, s_max))
    v = np.maximum(poly.evaluate(tt, 1)[:, 0], 0.0)
    v[-1] = 0.0
    states = np.column_stack([route.points_at(s), route.headings_at(s), v])
    return Reference(t0, dt, states, s)


# ------------------------------------------------------------------- the releases
@dataclass
class Coordinator:
    """Watches every aircraft's progress along its route and releases the holds whose leader
    is past its gate; measures how far each aircraft is behind (or ahead of) its plan.

    ``routes``: each aircraft's route; ``holds``: per follower, (hold index, leader, gate,
    trail). Progress only grows: the projection of the aircraft's position onto its route,
    searched near the last progress so that a route passing near itself is not mistaken. An
    in-trail hold (``trail``) is released already when the leader, moving, will be past the
    gate within ``TRAIL_LOOKAHEAD_S`` at its speed (the follower cannot overtake it)."""

    routes: Mapping[str, Route]
    holds: Mapping[str, Sequence[tuple[int, str, float, bool]]]
    progress: dict[str, float] = field(default_factory=dict)
    released: dict[str, set[int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for a in self.routes:
            self.progress.setdefault(a, 0.0)
            self.released.setdefault(a, set())

    def observe(self, positions: Mapping[str, Sequence[float]],
                speeds: Mapping[str, float] | None = None) -> dict[str, list[int]]:
        """Update progress from positions (ENU m) and speeds (m/s); return the holds newly
        released, per follower."""
        for a, p in positions.items():
            if a in self.routes and p is not None and all(math.isfinite(float(x)) for x in p):
                self.progress[a] = max(self.progress[a], project_near(self.routes[a], np.asarray(p, float),
                                                                       self.progress[a]))
        out: dict[str, list[int]] = {}
        speeds = speeds or {}
        for f, hs in self.holds.items():
            for index, leader, gate, trail in hs:
                ahead = TRAIL_LOOKAHEAD_S * max(float(speeds.get(leader, 0.0)), 0.0) if trail else 0.0
                if index not in self.released[f] and self.progress.get(leader, 0.0) + ahead >= gate - 1e-6:
                    self.released[f].add(index)
                    out.setdefault(f, []).append(index)
        return out


def project_near(route: Route, p: np.ndarray, s_hint: float, window_m: float = 3.0) -> float:
    """Arc length of the point of the route nearest ``p`` within ``window_m`` ahead of (or a
    little behind) ``s_hint``."""
    lo, hi = max(0.0, s_hint - 0.5), min(route.length, s_hint + window_m)
    if hi - lo < 1e-6:
        return s_hint
    s = np.linspace(lo, hi, max(8, int((hi - lo) / 0.02)))
    d = np.linalg.norm(route.points_at(s) - p[None, :], axis=1)
    return float(s[int(np.argmin(d))])


__all__ = ["GuardHold", "OrderGuard", "Coordinator", "stop_reference", "go_reference", "project_near",
           "HOLD_DECEL", "HOLD_MARGIN_M"]
