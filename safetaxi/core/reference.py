"""Conflict-aware reference trajectories (SAFE-TAXI Sec. III-C).

The reference is split into geometry and timing, the usual way to make a
polynomial reference followable by a car-like vehicle:

* geometry: the route (the global planner's waypoints, corners rounded to a
  radius the aircraft can turn; ``planner.route_of``), parametrised by arc
  length s;
* timing: the along-route position s(t) is a minimum-snap polynomial
  (N_p = 8, r = 4; ``minsnap.min_snap``) through timing knots (s_k, t_k),
  at rest at both ends. The knots are the zone entries and exits, with the
  resolved slot times as boundary conditions, plus one every ``KNOT_SPACING``
  metres (or ``KNOT_SPACING_S`` seconds at the operating speed, if farther) carrying the ETA timing law, so the speed profile stays close to the
  operating speed instead of bulging between sparse knots.

State references [px, py, theta, v] sampled every dt: position on the route
at s(t), heading = route tangent at s(t) (defined even at rest, so no heading
swings at low speed), v = ds/dt. Where a delay stretches the timing, knots
are added so that no two are more than ``KNOT_MAX_DT`` apart (a polynomial
through knots of very different durations rings). The sampled s is kept
monotone (a taxiing aircraft does not reverse) and never ahead of the next
knot before that knot's time: a hold point is a knot, so the reference is
never early at a hold.
"""
from __future__ import annotations

import bisect

from dataclasses import dataclass

import numpy as np

from .minsnap import min_snap
from .route import Route, eta

KNOT_SPACING = 0.5  # m between timing knots along a route, at least
KNOT_SPACING_S = 1.0  # s: ... or as far as the operating speed goes in this long (full-size taxi speeds)
_SAME = 1e-3  # m: a zone's knot this close to another one is the same knot
KNOT_MAX_DT = 1.5  # s: the longest time between two timing knots
RING_TOL_M = 1e-6  # m: a minimum-snap s(t) the clip to its knots moves more than this rings
RING_SPEED = 1.25  # ... as does one faster than this times its fastest knot interval (or start)


@dataclass(frozen=True)
class Reference:
    """State references x_bar sampled at t0 + k dt, held at the ends (at rest), and the arc
    length of each sample along the route it was built on (``s0`` + the sub-route's own)."""

    t0: float
    dt: float
    states: np.ndarray  # (K, 4)
    s: np.ndarray  # (K,) m along the route

    def index(self, t: float) -> int:
        return int(np.clip(round((t - self.t0) / self.dt), 0, len(self.states) - 1))

    def progress(self, t: float) -> tuple[float, float, float]:
        """Arc length, speed and acceleration of the reference at t (held at the ends)."""
        k = self.index(t)
        v = float(self.states[k, 3]) if self.t0 - 1e-9 <= t <= self.t_end + 1e-9 else 0.0
        k1 = min(k + 1, len(self.states) - 1)
        a = (float(self.states[k1, 3]) - float(self.states[k, 3])) / self.dt if k1 > k else 0.0
        return float(self.s[k]), v, a

    @property
    def t_end(self) -> float:
        return self.t0 + (len(self.states) - 1) * self.dt

    def window(self, t: float, steps: int) -> np.ndarray:
        """x_bar at t, t + dt, ..., t + steps dt -> (steps + 1, 4)."""
        k = int(round((t - self.t0) / self.dt)) + np.arange(steps + 1)
        out = self.states[np.clip(k, 0, len(self.states) - 1)].copy()
        out[(k < 0) | (k >= len(self.states)), 3] = 0.0
        return out


@dataclass(frozen=True)
class ZoneTiming:
    """A conflict zone on a route: arc lengths of entry and exit, and the time delay to apply.

    ``ramp_from``: the arc length after which the slow-down for this delay may begin (the
    previous zone's entry if that is later). A plan puts it at the aircraft's last gate before
    the zone: others wait for it to pass there, so it passes on its earlier timing and slows
    down only after."""

    s_in: float
    s_out: float
    delay: float = 0.0
    ramp_from: float = 0.0


def time_on(s_k: list[float], t_k: list[float], s: float) -> float:
    """``np.interp(s, s_k, t_k)`` for one ``s`` on knots given as lists, to the bit (numpy's
    formula and its choice of interval among repeated knots), without numpy's per-call cost:
    the planner's timing passes ask tens of thousands of times."""
    if s > s_k[-1]:
        return t_k[-1]
    if s < s_k[0]:
        return t_k[0]
    j = bisect.bisect_right(s_k, s) - 1  # s_k[j] <= s < s_k[j + 1]
    if j == len(s_k) - 1 or s_k[j] == s:
        return t_k[j]
    slope = (t_k[j + 1] - t_k[j]) / (s_k[j + 1] - s_k[j])
    t = slope * (s - s_k[j]) + t_k[j]
    if t != t:  # nan one way: numpy tries the other, then a flat interval's value
        t = slope * (s - s_k[j + 1]) + t_k[j + 1]
        if t != t and t_k[j] == t_k[j + 1]:
            t = t_k[j]
    return t


def timing_knots(
    route: Route, speed: float, accel: float, t_start: float, zones: list[ZoneTiming], v0: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Knots (s_k, t_k) of the timing law along a route.

    Times are the ETAs (``route.eta``, plus the time to stop at the goal)
    pushed back by each zone's delay: knots at or after a zone's entry take the
    full delay, knots before it a share that grows with their arc length since
    the previous zone (or the zone's ``ramp_from``) along a smoothstep
    (3f^2 - 2f^3; from the route's start an ease-out, f (2 - f)), so the aircraft slows
    down smoothly instead of hurrying and waiting and is back at its operating
    speed when it enters the zone. ``v0``: the speed at the route's start (0: at rest; a
    re-timed reference starts where the aircraft is, at its speed).
    """
    spacing = max(KNOT_SPACING, KNOT_SPACING_S * speed)
    accepted = sorted([0.0, route.length])
    # the zones' own knots are kept (a hold is reached at its time); the law's spacing knots
    # give way to them. A candidate is kept when it is farther than its gap from every knot
    # kept so far: the nearest are its neighbours in the sorted list.
    own = [x for z in zones for x in (z.s_in, z.s_out, z.ramp_from) if 0.0 < x < route.length]
    for s in own:
        k = bisect.bisect_left(accepted, s)
        near = min(abs(s - accepted[j]) for j in (k - 1, k) if 0 <= j < len(accepted))
        if near > _SAME:
            accepted.insert(k, s)
    # the law's knots are a spacing apart, never within half of it of each other: each is kept
    # by its distance to the zones' knots and the ends alone
    law = np.arange(spacing, route.length, spacing)
    kept = np.array(accepted)
    k = np.searchsorted(kept, law)  # 0 < k < len(kept): the ends bracket every law knot
    near = np.minimum(np.abs(law - kept[k - 1]), np.abs(law - kept[np.minimum(k, len(kept) - 1)]))
    s_all = np.sort(np.concatenate([kept, law[near > 0.5 * spacing]]))
    zones = sorted(zones, key=lambda z: z.s_in)
    times = _law(s_all, route.length, speed, accel, t_start, zones, v0)
    # where a delay stretches a knot interval, more knots: a polynomial through knots of very
    # different durations rings (runs ahead of the law, then back)
    long = np.flatnonzero(np.diff(times) > KNOT_MAX_DT)
    if len(long):
        # each long interval cut into ceil(duration / KNOT_MAX_DT) equal parts (as np.linspace
        # spaces them, all at once); the law is pointwise, so only the new knots are timed
        parts = np.ceil((times[long + 1] - times[long]) / KNOT_MAX_DT).astype(np.intp)
        inner = parts - 1
        j = np.arange(int(inner.sum())) - np.repeat(np.cumsum(inner) - inner, inner) + 1
        step = (s_all[long + 1] - s_all[long]) / parts
        extra = j * np.repeat(step, inner) + np.repeat(s_all[long], inner)
        order = np.argsort(np.concatenate([s_all, extra]), kind="stable")
        s_all = np.concatenate([s_all, extra])[order]
        times = np.concatenate([times, _law(extra, route.length, speed, accel, t_start, zones, v0)])[order]
    return s_all, times


def _law(s: np.ndarray, length: float, speed: float, accel: float, t_start: float,
         zones: list[ZoneTiming], v0: float) -> np.ndarray:
    """The timing law at arc lengths ``s``: the ETA, braking at ``accel`` to rest at the goal,
    plus the zones' delays."""
    both = eta(np.append(s, length), speed, accel, t_start, v0)  # pointwise: at s and at the goal at once
    times, t_goal = both[:-1], float(both[-1]) + speed / (2 * accel)
    stop = speed * speed / (2 * accel)
    braking = s > length - stop
    times[braking] = t_goal - np.sqrt(2.0 * np.maximum(length - s[braking], 0.0) / accel)
    shift = np.zeros_like(s)
    anchor_s, anchor_d = 0.0, 0.0
    for z in zones:
        total = anchor_d + z.delay
        anchor_s = min(max(anchor_s, z.ramp_from), z.s_in)
        span = max(z.s_in - anchor_s, 1e-9)
        ramp = (s > anchor_s) & (s < z.s_in)
        f = (s[ramp] - anchor_s) / span
        # from the route's start (at rest, or where a re-timed reference starts) the slow-down
        # begins at once (ease-out, f (2 - f)), as smooth into the zone as a smoothstep and never
        # earlier than one; elsewhere the aircraft leaves its last gate on the earlier timing
        ease = f * (2.0 - f) if anchor_s <= 0.0 else f * f * (3.0 - 2.0 * f)
        shift[ramp] = anchor_d + z.delay * ease
        shift[s >= z.s_in - 1e-9] = total
        anchor_s, anchor_d = z.s_in, total
    return times + shift


def _monotone(s_k: np.ndarray, t_k: np.ndarray, v0: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """s(t) and its speed at ``t`` on the monotone cubic Hermite curve through the knots (the
    Fritsch-Carlson / PCHIP slopes: never backwards, never past a knot's arc length early, a
    speed at most three secants), from speed ``v0``, at rest at the last knot."""
    h = np.diff(t_k)
    sec = np.diff(s_k) / h
    m = np.zeros(len(s_k))  # 0 at a knot where it stands on either side
    both = np.flatnonzero((sec[:-1] > 0.0) & (sec[1:] > 0.0))  # interior knots, moving both ways
    w1, w2 = 2.0 * h[both + 1] + h[both], h[both + 1] + 2.0 * h[both]
    m[both + 1] = (w1 + w2) / (w1 / sec[both] + w2 / sec[both + 1])
    m[0] = min(v0, 3.0 * sec[0])  # its speed, as far as a monotone curve can start with it
    j = np.clip(np.searchsorted(t_k, t, side="right") - 1, 0, len(h) - 1)
    u = (t - t_k[j]) / h[j]
    h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
    s = h00 * s_k[j] + h10 * h[j] * m[j] + h01 * s_k[j + 1] + h11 * h[j] * m[j + 1]
    d00, d10, d01, d11 = 6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1, -6 * u**2 + 6 * u, 3 * u**2 - 2 * u
    v = (d00 * s_k[j] + d01 * s_k[j + 1]) / h[j] + d10 * m[j] + d11 * m[j + 1]
    return np.maximum.accumulate(s), np.maximum(v, 0.0)


def route_reference(route: Route, s_knots: np.ndarray, t_knots: np.ndarray, dt: float,
                    v0: float = 0.0, a0: float = 0.0, s0: float = 0.0) -> Reference:
    """Minimum-snap timing through the knots, sampled every dt on the route: starting at speed
    ``v0`` and acceleration ``a0`` (default: at rest), at rest at the goal. ``s0``: where the
    route starts along a longer one (a re-timed reference's sub-route), for ``Reference.s``."""
    start = np.array([[v0], [a0], [0.0]])
    s_knots, t_knots = np.asarray(s_knots, float), np.asarray(t_knots, float)
    poly = min_snap(s_knots[:, None], t_knots, start_derivatives=start)
    n = int(np.ceil((t_knots[-1] - t_knots[0]) / dt - 1e-9)) + 1
    t = np.minimum(t_knots[0] + dt * np.arange(n), t_knots[-1])  # the last sample is the goal, at rest
    raw = poly.evaluate(t)[:, 0]
    # never ahead of the next knot before its time (a hold point is a knot: never early there)
    # and never backwards
    upper = s_knots[np.clip(np.searchsorted(t_knots, t - 1e-9), 0, len(s_knots) - 1)]
    s = np.maximum.accumulate(np.clip(np.minimum(raw, upper), 0.0, route.length))
    v = np.maximum(poly.evaluate(t, order=1)[:, 0], 0.0)
    fastest = max(float(v0), float(np.max(np.diff(s_knots) / np.diff(t_knots))))
    if np.any(np.abs(s[:-1] - raw[:-1]) > RING_TOL_M) or np.max(v) > RING_SPEED * fastest:
        # the polynomial rings (knots of very different durations: a delay, a stop, a start
        # from speed next to a hold): it runs back or ahead of a knot, and what the clip leaves
        # of it stands, then leaps; or it races between knots. A monotone cubic through the
        # same knots instead.
        s, v = _monotone(s_knots, t_knots, max(float(v0), 0.0), t)
        s = np.clip(s, 0.0, route.length)
    v[-1] = 0.0
    states = np.column_stack([route.points_at(s), route.headings_at(s), v])
    return Reference(float(t_knots[0]), dt, states, s + s0)
