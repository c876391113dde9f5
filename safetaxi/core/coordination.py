"""Whole-route conflict resolution: who goes first at every conflict, where the other one
holds, and when each aircraft is planned to pass.

The paper resolves one intersection at a time (Alg. 1, its future work being "global
conflict resolution"); here every conflict of every pair of routes is resolved together, so
that shared segments used in both directions, aircraft following each other, starts and goals
near another route and routes through several intersections are resolved before anyone moves,
and what cannot be resolved is refused with the reason.

The model
---------
* The conflicts of two routes are the regions of their coordination space where the two
  aircraft would be closer than their separation (:mod:`safetaxi.core.conflicts`).
* At each conflict one aircraft *leads*: it passes freely. The other *follows*: it may enter
  the region only after the leader has passed a *gate*. A region is cut along the follower's
  route into blocks (``block_len``); for each block the gate is the farthest point of the
  leader's route that is still within the separation of the block, and the follower holds
  short of the block (``hold_margin_m`` before it) until the leader is past that gate. At a
  crossing that is one hold and one gate (the leader clears the crossing, then the follower
  enters); along a shared segment in the same direction the gates advance block by block (the
  follower trails the leader by about a separation: in-trail spacing); along one used in
  opposite directions the first gate is at the far end (one direction at a time). While it
  holds, the follower is outside every block the leader has not passed, and the leader only
  moves forward, so the two are never within their separation.
* Holding positions (``Agent.holding``, arc lengths on the aircraft's route; a scenario on a
  layout gives the layout's holding positions on the route found): the first hold of a
  conflict moves back to the last holding position at most ``hold_reach_sep`` separations
  short of it, as a tower's "hold short" clearance, when the aircraft can still stop there
  (its speed ``v0``) and none of its own conflicts (padded by their sampling step) lies from
  there to the hold. It waits for the same gate; waiting there it is outside every conflict
  of its own (so no one comes within its separation while it waits, however long), and no
  event of its route lies between the two places, so its events keep their order along the
  route; the event graph and the timing below are built with the moved holds. Without one
  within reach the hold stays where it was.
* Who leads: at a conflict inside a declared intersection, the paper's passing order v*
  (Alg. 1 on the ETA slots); elsewhere the higher priority, then the earlier arrival at the
  conflict, then the scenario seed's draw. Some choices are forced: an aircraft that starts
  inside a conflict must lead there (it cannot hold short of where it stands), one whose goal
  lies inside a conflict must follow (parked at its goal it never passes the gate).
* Deadlock freedom: every hold waits for a gate, every gate is an event on the leader's route
  that follows the leader's own earlier holds; the plan is executable iff this event graph is
  acyclic (each aircraft only moves forward). A cyclic choice is repaired by letting the other
  aircraft lead at one conflict of the cycle (never a forced one); if no choice is acyclic the
  scenario is refused, naming the aircraft and places of the cycle.
* Timing (``separation = "geometry"``): each aircraft's ETA law (from its start, at its
  operating speed; :func:`safetaxi.core.route.eta`) is delayed at its holds just enough that it
  reaches each hold ``gap_s`` after its leader reaches the gate, in topological order of the
  event graph; the separation in time comes from the geometry of each conflict (lengths,
  radii, d_safe, speeds), not from one hand-tuned constant. ``separation = "delta_t_safe"``
  keeps the paper's eq. (timeslots) for the intersections instead (slots of consecutive
  aircraft ``delta_t_safe`` apart, :mod:`safetaxi.core.conflict`); the holds and gates then
  still order the aircraft at run time.

The run-time half (who is past which gate, releasing the holds, re-timing a reference that
must hold) is :mod:`safetaxi.core.order_guard`.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from .conflict import resolve
from .conflicts import SAME_DIRECTION, Conflict, route_conflicts, sample_step
from .reference import ZoneTiming, time_on, timing_knots
from .route import Route, eta

GEOMETRY, DELTA_T_SAFE = "geometry", "delta_t_safe"
SEARCH_BUDGET = 4000  # acyclicity checks the deadlock-free search makes before giving up
#: a re-timing that pushes aircraft back this many hops on, or more than this share of them,
#: re-times every aircraft at once (each hop re-times every aircraft pushed so far again)
RETIME_HOPS, RETIME_ALL_SHARE = 3, 0.25
SEPARATION_MODES = (GEOMETRY, DELTA_T_SAFE)


@dataclass(frozen=True)
class Agent:
    """An aircraft as the coordinator sees it: the rest of its route, from where it stands
    (arc length 0) to its goal."""

    id: str
    route: Route
    priority: int
    speed: float  # operating speed, m/s
    accel: float  # ETA-law acceleration, m/s^2
    radius: float  # m
    start_time: float = 0.0  # s: when it may start (re-planning: now)
    v0: float = 0.0  # m/s: its speed there (re-planning a moving aircraft)
    holding: tuple[float, ...] = ()  # m: arc lengths of the holding positions on its route, ascending


@dataclass(frozen=True)
class Intersection:
    id: str
    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class CoordinationParams:
    d_safe: float = 0.35  # m, the D-CBF safety distance
    margin_m: float = 0.25  # m, added to the separation: tracking error (the MPC swerves, the plants lag)
    block_m: float = 0.5  # m, block length along a follower's route (crossings, head-on segments)
    trail_block_m: float = 0.25  # m, the same along a segment shared in the same direction (in-trail)
    hold_margin_m: float = 0.05  # m, a follower holds this far short of a block
    hold_reach_sep: float = 2.0  # separations: a holding position at most this far short of that is where it holds
    hold_decel: float = 0.7  # m/s^2, the deceleration of a stop at a hold (the order guard's)
    react_s: float = 0.2  # s travelled before that stop begins (the guard's trigger margin)
    gap_s: float = 1.0  # s, a follower is planned to reach its hold this long after the gate
    trail_gap_s: float = 0.6  # s, the same in-trail (a late release costs a slow-down, not a crossing)
    separation: str = GEOMETRY
    delta_t_safe: float = 2.5  # s, the paper's eq. (timeslots), mode "delta_t_safe" only
    seed: int = 0

    def separation_m(self, ra: float, rb: float) -> float:
        return max(ra, rb) + self.d_safe + self.margin_m

    def block_len(self, sep: float, trail: bool) -> float:
        """A block's length along a follower's route for a conflict of separation ``sep``:
        ``block_m`` (``trail_block_m`` in-trail), or half (a quarter) of the separation when that
        is longer (full-size aircraft: a hold every few metres, not every 0.5 m)."""
        return max(self.trail_block_m, 0.25 * sep) if trail else max(self.block_m, 0.5 * sep)

    def stop_m(self, v0: float) -> float:
        """How far ahead an aircraft at speed ``v0`` can still hold short of a conflict."""
        return self.hold_margin_m + v0 * v0 / (2.0 * self.hold_decel) + v0 * self.react_s


@dataclass(frozen=True)
class Hold:
    """``aircraft`` may not pass arc length ``s`` of its route before ``leader`` is past arc
    length ``gate`` of its own (the two stay outside their separation while it waits).

    ``trail``: a block after the first of an in-trail conflict. Behind its leader on the same
    path the follower cannot get there first (its D-CBF and safety net keep it back), so such a
    hold may be released as soon as the leader, moving, is about to pass its gate
    (:class:`safetaxi.core.order_guard.Coordinator`): a follower trails a leader that is a
    little late without stopping and going, and still stops smoothly behind one that stops."""

    aircraft: str
    s: float  # m along the follower's route
    leader: str
    gate: float  # m along the leader's route
    conflict: int  # index into CoordinationPlan.conflicts
    where: tuple[float, float]  # ENU of the hold point, m
    trail: bool = False


class Unresolvable(ValueError):
    """A set of routes no order of passing makes safe and live; ``aircraft`` and ``where``
    name what is in the way."""

    def __init__(self, reason: str, aircraft: Sequence[str], where: Sequence[tuple[float, float]] = ()) -> None:
        super().__init__(reason)
        self.reason = reason
        self.aircraft = tuple(aircraft)
        self.where = tuple(where)


@dataclass
class CoordinationPlan:
    agents: dict[str, Agent]
    conflicts: list[Conflict]
    leaders: list[str]  # per conflict: who leads
    holds: dict[str, list[Hold]]  # per follower, by arc length
    delays: dict[str, list[ZoneTiming]]  # per aircraft: the delay added at each of its holds
    passing_order: dict[str, list[str]]  # per intersection: the planned order of every aircraft through it
    forced: list[str] = field(default_factory=list)  # why a conflict's leader was forced, per conflict ("" = chosen)
    crossings: list = field(default_factory=list, repr=False, compare=False)  # per intersection: (agent, (s_in, s_out))
    orders: dict[str, list[str]] = field(default_factory=dict, repr=False, compare=False)  # Alg. 1's v*
    _knots: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False, compare=False)
    _lists: dict[str, tuple[list[float], list[float]]] = field(default_factory=dict, repr=False, compare=False)

    def zones(self, who: str) -> list[ZoneTiming]:
        """``who``'s delays as the reference's timing knots take them."""
        return list(self.delays.get(who, []))

    def knots(self, who: str) -> tuple[np.ndarray, np.ndarray]:
        """The timing knots (s_k, t_k) of ``who``'s planned reference (computed once: a plan's
        agents and delays do not change)."""
        if who not in self._knots:
            a = self.agents[who]
            self._knots[who] = timing_knots(a.route, a.speed, a.accel, a.start_time, self.zones(who), a.v0)
        return self._knots[who]

    def time_at(self, who: str, s: float) -> float:
        """When ``who``'s planned reference reaches arc length ``s``."""
        if who not in self._lists:
            s_k, t_k = self.knots(who)
            self._lists[who] = (s_k.tolist(), t_k.tolist())
        return time_on(*self._lists[who], s)


# ----------------------------------------------------------------------- resolution
def coordinate(agents: Sequence[Agent], intersections: Sequence[Intersection] = (),
               params: CoordinationParams = CoordinationParams(),
               keep: Callable[[Conflict], str | None] | None = None) -> CoordinationPlan:
    """Resolve every conflict of the agents' routes (module text); :class:`Unresolvable` if none
    of the choices is safe and live. ``keep(conflict)``: a leader a re-plan must keep (the
    order the aircraft are already acting on there), or None to choose afresh."""
    if params.separation not in SEPARATION_MODES:
        raise ValueError(f"separation {params.separation!r}: use {' or '.join(SEPARATION_MODES)}")
    by_id = {a.id: a for a in agents}
    if len(by_id) != len(agents):
        raise ValueError("agent ids must be unique")
    conflicts = _conflicts(list(agents), params)
    crossings = _crossings(list(agents), intersections)
    orders = _intersection_orders(intersections, crossings, params)
    tie = np.random.default_rng(params.seed).random(len(agents))
    tie_of = {a.id: float(tie[k]) for k, a in enumerate(agents)}
    leaders, forced = [], []
    for c in conflicts:
        leader, why = _forced_leader(c, by_id, params)
        if leader is None and keep is not None:
            leader = keep(c)
            why = "the order in force" if leader is not None else ""
        if leader is None:
            leader = _default_leader(c, by_id, orders, intersections, tie_of)
        leaders.append(leader)
        forced.append(why)
    blocks = _Blocks(conflicts, by_id, params)
    leaders = _acyclic(conflicts, leaders, forced, by_id, tie_of, blocks)
    holds = blocks.holds(enumerate(leaders))
    knots: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
    if params.separation == DELTA_T_SAFE:
        delays = _slot_delays(by_id, intersections, crossings, params)
    else:
        delays = _delays(by_id, holds, conflicts, params, _ordered(holds, by_id), knots)
    plan = CoordinationPlan(by_id, conflicts, leaders, holds, delays, {}, forced, crossings, orders)
    for a, zs in delays.items():
        # the timing already made the knots of an aircraft's final delays when it asked for its
        # time after its last one: the plan's own (the same call: its delays are in route order)
        if (a, len(zs)) in knots and all(x.s_in <= y.s_in for x, y in zip(zs, zs[1:])):
            plan._knots[a] = knots[(a, len(zs))]
    plan.passing_order = _passing_orders(plan, intersections, crossings, orders)
    return plan


def _conflicts(agents: list[Agent], params: CoordinationParams) -> list[Conflict]:
    sep = np.array([[params.separation_m(a.radius, b.radius) for b in agents] for a in agents])
    return route_conflicts([(a.id, a.route) for a in agents], sep)


def _starts_inside(c: Conflict, who: str, stop_m: float) -> bool:
    """Too close to the conflict (or in it) to hold short of it."""
    lo, _hi = c.range_of(who)
    return lo <= stop_m + 1e-6


def _ends_inside(c: Conflict, who: str, agent: Agent) -> bool:
    _lo, hi = c.range_of(who)
    return hi >= agent.route.length - 1e-6


def _forced_leader(c: Conflict, by_id: Mapping[str, Agent], params: CoordinationParams) -> tuple[str | None, str]:
    """A leader the geometry forces, with why; (None, "") if free. ``Unresolvable`` when both are forced."""
    a, b = by_id[c.a], by_id[c.b]
    must_lead = {x.id for x in (a, b) if _starts_inside(c, x.id, params.stop_m(x.v0))}
    must_follow = {x.id for x in (a, b) if _ends_inside(c, x.id, x)}
    where = [c.where]
    if len(must_lead) == 2:
        raise Unresolvable(f"{a.id} and {b.id} both start within {c.sep:.2f} m of the other's route "
                           f"near ({c.where[0]:.2f}, {c.where[1]:.2f}) (or too close to stop short of it): "
                           "neither can hold short", (a.id, b.id), where)
    if len(must_follow) == 2:
        raise Unresolvable(f"{a.id} and {b.id} both end within {c.sep:.2f} m of the other's route near "
                           f"({c.where[0]:.2f}, {c.where[1]:.2f}): whoever parks first blocks the other",
                           (a.id, b.id), where)
    if must_lead & must_follow:
        x = (must_lead & must_follow).pop()
        raise Unresolvable(f"{x} starts and ends within {c.sep:.2f} m of {c.other(x)}'s route near "
                           f"({c.where[0]:.2f}, {c.where[1]:.2f})", (a.id, b.id), where)
    if must_lead:  # (a follower forced by its goal is then the other one: consistent)
        x = next(iter(must_lead))
        return x, f"{x} starts inside the conflict"
    if must_follow:
        x = next(iter(must_follow))
        return c.other(x), f"{x} ends inside the conflict"
    return None, ""


def _entry_eta(c: Conflict, who: str, agent: Agent) -> float:
    lo, _hi = c.range_of(who)
    return agent.start_time + float(eta(lo, agent.speed, agent.accel, 0.0, agent.v0))


def _default_leader(c: Conflict, by_id: Mapping[str, Agent], orders: Mapping[str, list[str]],
                    intersections: Sequence[Intersection], tie: Mapping[str, float]) -> str:
    a, b = by_id[c.a], by_id[c.b]
    for inter in intersections:
        order = orders.get(inter.id, [])
        if a.id in order and b.id in order and math.dist(c.where, inter.center) <= inter.radius:
            return a.id if order.index(a.id) < order.index(b.id) else b.id
    key = {x.id: (x.priority, _entry_eta(c, x.id, x), tie[x.id]) for x in (a, b)}
    return min(key, key=key.get)


Crossings = list[list[tuple[Agent, tuple[float, float]]]]


def _crossings(agents: list[Agent], intersections: Sequence[Intersection]) -> Crossings:
    """Per intersection (in order), the agents whose route crosses its zone and where (s_in,
    s_out), in agent order: found once for the orders, the slots and the passing orders."""
    out: Crossings = []
    if not agents:
        return [[] for _ in intersections]
    box = np.array([a.route.bounds for a in agents])  # (x_min, y_min, x_max, y_max) per agent
    for inter in intersections:
        center = np.array(inter.center)
        # the zone_crossing's own box reject for every agent at once: most zones reach few routes
        near = np.flatnonzero((center[0] >= box[:, 0] - inter.radius) & (center[0] <= box[:, 2] + inter.radius)
                              & (center[1] >= box[:, 1] - inter.radius) & (center[1] <= box[:, 3] + inter.radius))
        out.append([(agents[k], c) for k in near.tolist()
                    if (c := agents[k].route.zone_crossing(center, inter.radius)) is not None])
    return out


def _intersection_orders(intersections: Sequence[Intersection], crossings: Crossings,
                         params: CoordinationParams) -> dict[str, list[str]]:
    """Alg. 1's passing order v* per intersection, from the ETA slots of the routes crossing it."""
    out: dict[str, list[str]] = {}
    for inter, through in zip(intersections, crossings):
        ids, t_in, t_out, prio = [], [], [], []
        for a, crossing in through:
            ids.append(a.id)
            t_in.append(a.start_time + float(eta(crossing[0], a.speed, a.accel, 0.0, a.v0)))
            t_out.append(a.start_time + float(eta(crossing[1], a.speed, a.accel, 0.0, a.v0)))
            prio.append(a.priority)
        if ids:
            res = resolve(np.array(t_in), np.array(t_out), np.array(prio, float), params.delta_t_safe, params.seed)
            out[inter.id] = [ids[k] for k in res.order]
    return out


# ------------------------------------------------------------------ holds and gates
def _blocks(wanted: Sequence[tuple[int, str]], conflicts: list[Conflict],
            params: CoordinationParams) -> list[list[tuple[float, float]]]:
    """Per (conflict, leader): (follower's block entry, leader's gate) pairs along the follower's
    route, gates increasing. A block is ``block_len`` of the follower's route from the
    conflict's first cell; its entry is its first cell, its gate the farthest the leader's route
    reaches in it. Every conflict's blocks are found in one pass over all their cells."""
    cs = [conflicts[k] for k, _leader in wanted]
    cells = np.concatenate([c.cells for c in cs])
    size = [len(c.cells) for c in cs]
    group = np.repeat(np.arange(len(wanted)), size)
    first = np.cumsum([0] + size[:-1])
    follows_b = np.array([leader == c.a for c, (_k, leader) in zip(cs, wanted)])[group]  # the follower's axis is 1
    f_s = np.where(follows_b, cells[:, 1], cells[:, 0])
    l_s = np.where(follows_b, cells[:, 0], cells[:, 1])
    length = np.array([params.block_len(c.sep, c.kind == SAME_DIRECTION) for c in cs])
    k = np.floor((f_s - np.minimum.reduceat(f_s, first)[group]) / length[group]).astype(np.intp)
    count = np.maximum.reduceat(k, first) + 1  # blocks per conflict (some may hold no cell)
    base = np.cumsum(np.r_[0, count[:-1]])
    at = base[group] + k
    entries, gates = np.full(int(count.sum()), math.inf), np.full(int(count.sum()), -math.inf)
    np.minimum.at(entries, at, f_s)
    np.maximum.at(gates, at, l_s)
    entries_l, gates_l = entries.tolist(), gates.tolist()
    out: list[list[tuple[float, float]]] = []
    for b0, n in zip(base.tolist(), count.tolist()):
        pairs: list[tuple[float, float]] = []
        best = -math.inf
        for entry, gate in zip(entries_l[b0:b0 + n], gates_l[b0:b0 + n]):
            if entry == math.inf:  # no cell in this block
                continue
            if gate > best + 1e-9:
                pairs.append((entry, gate))
                best = gate
        out.append(pairs)
    return out


def _conflict_holds(wanted: Sequence[tuple[int, str]], conflicts: list[Conflict], by_id: Mapping[str, Agent],
                    params: CoordinationParams,
                    busy: Mapping[str, Sequence[tuple[float, float, int]]]) -> dict[tuple[int, str], list[Hold]]:
    """The holds of each (conflict, leader), their points found along each follower's route at
    once; ``busy``: per follower with holding positions, the stretches of its conflicts
    (:func:`_holding_spot`)."""
    blocks = dict(zip(wanted, _blocks(wanted, conflicts, params)))
    s = {key: [max(0.0, entry - params.hold_margin_m) for entry, _gate in b] for key, b in blocks.items()}
    for k, leader in wanted:
        # the later blocks' holds lie inside the conflict itself: only the first may move back
        c = conflicts[k]
        follower = c.other(leader)
        s[(k, leader)][0] = _holding_spot(by_id[follower], s[(k, leader)][0], params.hold_reach_sep * c.sep, k,
                                          busy.get(follower, ()), params)
    where: dict[tuple[int, str], list] = {}
    by_follower: dict[str, list[tuple[int, str]]] = {}
    for k, leader in wanted:
        by_follower.setdefault(conflicts[k].other(leader), []).append((k, leader))
    for follower, keys in by_follower.items():
        points = by_id[follower].route.points_on(np.array([x for key in keys for x in s[key]])).tolist()
        at = 0
        for key in keys:
            where[key] = points[at:at + len(s[key])]
            at += len(s[key])
    out = {}
    for k, leader in wanted:
        c, key = conflicts[k], (k, leader)
        follower, trail = c.other(leader), c.kind == SAME_DIRECTION
        out[key] = [Hold(follower, s[key][n], leader, gate, k, (where[key][n][0], where[key][n][1]), trail=n > 0 and trail)
                    for n, (_entry, gate) in enumerate(blocks[key])]
    return out


def _holding_spot(agent: Agent, s: float, reach: float, k: int, busy: Sequence[tuple[float, float, int]],
                  params: CoordinationParams) -> float:
    """Where ``agent`` holds for conflict ``k`` whose hold is due at ``s``: the last of its
    holding positions at most ``reach`` (m) short of ``s``, if it can still stop there (its
    stopping distance at its speed ``v0``) and none of its other conflicts (``busy``: (lo, hi,
    conflict) of each, padded by the conflict's sampling step) lies from there to ``s``; else
    ``s``. Waiting there it is outside every conflict of its own, and no event of its route lies
    between there and ``s``: its events keep the order along the route they have with ``s``."""
    stopping = agent.v0 * agent.v0 / (2.0 * params.hold_decel) + agent.v0 * params.react_s
    p = next((p for p in reversed(agent.holding) if p <= s + 1e-9), None)
    if p is None or p < s - reach - 1e-9 or p < stopping:
        return s
    if any(lo <= s and hi >= p for lo, hi, other in busy if other != k):
        return s  # (an earlier holding position would have that conflict in between too)
    return p


class _Blocks:
    """The holds of each conflict under each choice of its leader, made once (with their rows
    for :meth:`acyclic`): the search for a deadlock-free choice and the plan ask for the same
    ones again and again."""

    def __init__(self, conflicts: list[Conflict], by_id: Mapping[str, Agent], params: CoordinationParams) -> None:
        self.conflicts, self.by_id, self.params = conflicts, by_id, params
        self._made: dict[tuple[int, str], list[Hold]] = {}
        # per aircraft with holding positions: the stretches of its route in its conflicts
        self._busy: dict[str, list[tuple[float, float, int]]] = {a: [] for a, x in by_id.items() if x.holding}
        for k, c in enumerate(conflicts):
            pad = max(sample_step(c.sep), params.hold_margin_m)
            for who in (c.a, c.b):
                if who in self._busy:
                    lo, hi = c.range_of(who)
                    self._busy[who].append((lo - pad, hi + pad, k))
        self._index = {a: i for i, a in enumerate(by_id)}
        self._arrays: dict[tuple[int, str], np.ndarray] = {}  # per choice: its holds' (follower, s, leader, gate)

    def _make(self, key: Sequence[tuple[int, str]]) -> None:
        """The holds of the choices not made yet, all at once (their points in one lookup)."""
        missing = [x for x in dict.fromkeys(key) if x not in self._made]
        if missing:
            self._made.update(_conflict_holds(missing, self.conflicts, self.by_id, self.params, self._busy))

    def holds(self, assign: Iterable[tuple[int, str]]) -> dict[str, list[Hold]]:
        """Per aircraft, by arc length, the holds of the (conflict, leader) choices."""
        key = tuple(assign)
        self._make(key)
        out: dict[str, list[Hold]] = {a: [] for a in self.by_id}
        for k, leader in key:
            for h in self._made[(k, leader)]:
                out[h.aircraft].append(h)
        for v in out.values():
            v.sort(key=lambda h: (h.s, h.gate))
        return out

    def acyclic(self, assign: Iterable[tuple[int, str]]) -> bool:
        """No deadlock under the (conflict, leader) choices: the event graph of their holds
        (:func:`_event_graph`'s nodes and edges, built in arrays) has no strongly connected
        component of more than one event. The search asks this of hundreds of choices, so it
        is built without the holds' objects."""
        key = tuple(assign)
        self._make(key)
        for x in key:
            if x not in self._arrays:
                hs = self._made[x]
                self._arrays[x] = np.array([(self._index[h.aircraft], h.s, self._index[h.leader], h.gate) for h in hs],
                                           dtype=float).reshape(len(hs), 4)
        rows = np.concatenate([self._arrays[x] for x in key]) if key else np.empty((0, 4))
        n = len(rows)
        if n == 0:
            return True
        # the events: each hold (its follower at s, kind 0) and each gate (its leader at gate, kind 1)
        who = np.concatenate([rows[:, 0], rows[:, 2]])
        at = np.concatenate([rows[:, 1], rows[:, 3]])
        kind = np.repeat([0.0, 1.0], n)
        order = np.lexsort((kind, at, who))
        w, a, k = who[order], at[order], kind[order]
        new = np.ones(2 * n, dtype=bool)
        new[1:] = (w[1:] != w[:-1]) | (a[1:] != a[:-1]) | (k[1:] != k[:-1])
        node_of_sorted = np.cumsum(new) - 1
        node = np.empty(2 * n, dtype=np.int64)
        node[order] = node_of_sorted
        first = np.flatnonzero(new)
        nodes = len(first)
        same = w[first[1:]] == w[first[:-1]]  # consecutive events of one route: route order
        src = np.concatenate([np.flatnonzero(same), node[n:]])
        dst = np.concatenate([np.flatnonzero(same) + 1, node[:n]])
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import connected_components

        graph = csr_matrix((np.ones(len(src), dtype=np.int8), (src, dst)), shape=(nodes, nodes))
        components, _labels = connected_components(graph, directed=True, connection="strong")
        return int(components) == nodes


# ------------------------------------------------------------------ deadlock freedom
def _event_graph(holds: Mapping[str, list[Hold]], by_id: Mapping[str, Agent]):
    """Nodes (aircraft, s, kind) in route order; edges route-order and gate -> hold."""
    events: dict[str, set[tuple[float, int]]] = {a: set() for a in by_id}
    for hs in holds.values():
        for h in hs:
            events[h.aircraft].add((h.s, 0))  # 0: a hold (comes before a gate at the same s)
            events[h.leader].add((h.gate, 1))
    nodes: list[tuple[str, float, int]] = []
    index: dict[tuple[str, float, int], int] = {}
    succ: list[list[tuple[int, Hold | None]]] = []
    for a in by_id:
        prev = None
        for s, kind in sorted(events[a]):
            node = (a, s, kind)
            index[node] = len(nodes)
            nodes.append(node)
            succ.append([])
            if prev is not None:
                succ[prev].append((index[node], None))
            prev = index[node]
    for hs in holds.values():
        for h in hs:
            succ[index[(h.leader, h.gate, 1)]].append((index[(h.aircraft, h.s, 0)], h))
    return nodes, succ


def find_cycle(holds: Mapping[str, list[Hold]], by_id: Mapping[str, Agent]) -> list[Hold] | None:
    """The holds on a cycle of the event graph (a deadlock), or None if it is acyclic."""
    nodes, succ = _event_graph(holds, by_id)
    colour = [0] * len(nodes)  # 0 new, 1 on the stack, 2 done
    parent: dict[int, tuple[int, Hold | None]] = {}
    for root in range(len(nodes)):
        if colour[root]:
            continue
        stack = [(root, iter(succ[root]))]
        colour[root] = 1
        while stack:
            v, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                colour[v] = 2
                stack.pop()
                continue
            w, hold = nxt
            if colour[w] == 0:
                colour[w] = 1
                parent[w] = (v, hold)
                stack.append((w, iter(succ[w])))
            elif colour[w] == 1:  # back edge: the cycle w -> ... -> v -> w
                cycle = [hold] if hold is not None else []
                x = v
                while x != w:
                    px, h = parent[x]
                    if h is not None:
                        cycle.append(h)
                    x = px
                return [h for h in cycle if h is not None]
    return None


def _acyclic(conflicts: list[Conflict], leaders: list[str], forced: list[str], by_id: Mapping[str, Agent],
             tie: Mapping[str, float], blocks: _Blocks) -> list[str]:
    """Leaders whose event graph is acyclic: the per-conflict choice if it is; else the nearest
    acyclic one a bounded depth-first search finds (free conflicts in order of arrival, each
    trying its own choice first; a partial choice with a cycle is abandoned, since adding holds
    never breaks a cycle); else one total order of the aircraft for every free conflict (no
    cycle can come from one: the first aircraft never waits, and so on down the order), made
    consistent with the forced ones. ``Unresolvable`` if none is."""
    def holds_of(assign: Mapping[int, str]) -> dict[str, list[Hold]]:
        return blocks.holds(assign.items())

    full = dict(enumerate(leaders))
    if blocks.acyclic(full.items()):
        return leaders
    first_cycle = find_cycle(holds_of(full), by_id)
    fixed = {k: leaders[k] for k in range(len(conflicts)) if forced[k]}
    if blocks.acyclic(fixed.items()):
        free = sorted((k for k in range(len(conflicts)) if not forced[k]),
                      key=lambda k: min(_entry_eta(conflicts[k], w, by_id[w]) for w in (conflicts[k].a, conflicts[k].b)))
        budget = [SEARCH_BUDGET]

        def acyclic(trial: dict[int, str]) -> bool:
            budget[0] -= 1
            return budget[0] >= 0 and blocks.acyclic(trial.items())

        def with_own(assign: dict[int, str], ks: Sequence[int]) -> dict[int, str]:
            return {**assign, **{k: leaders[k] for k in ks}}

        def search(assign: dict[int, str], rest: list[int]) -> dict[int, str] | None:
            # depth first, each conflict its own choice first; the run of own choices that stays
            # acyclic is found by bisection (a prefix with a cycle keeps it however it grows),
            # then the search backs up from where that run ends, as one level at a time would
            if not rest:
                return assign
            lo, hi = 0, len(rest)
            whole = with_own(assign, rest)
            if acyclic(whole):
                return whole
            while hi - lo > 1:  # the first lo own choices are acyclic, the first hi are not
                mid = (lo + hi) // 2
                if acyclic(with_own(assign, rest[:mid])):
                    lo = mid
                else:
                    hi = mid
                if budget[0] < 0:
                    return None
            for i in range(lo, -1, -1):
                k = rest[i]
                trial = {**with_own(assign, rest[:i]), k: conflicts[k].other(leaders[k])}
                if acyclic(trial):
                    found = search(trial, rest[i + 1:])
                    if found is not None:
                        return found
                if budget[0] < 0:
                    return None
            return None

        found = search(fixed, free)
        if found is not None:
            return [found[k] for k in range(len(conflicts))]
        rank = _total_order(conflicts, forced, leaders, by_id, tie)
        if rank is not None:
            ordered = [lead if forced[k] else min((c.a, c.b), key=rank.__getitem__)
                       for k, (c, lead) in enumerate(zip(conflicts, leaders))]
            if blocks.acyclic(enumerate(ordered)):
                return ordered
    else:
        first_cycle = find_cycle(holds_of(fixed), by_id)
    cycle = first_cycle or []
    who = sorted({h.aircraft for h in cycle} | {h.leader for h in cycle})
    where = [h.where for h in cycle]
    places = ", ".join(f"{h.aircraft} holding at ({h.where[0]:.2f}, {h.where[1]:.2f}) for {h.leader}" for h in cycle)
    raise Unresolvable(f"no order of passing is free of deadlock: {places}", who, where)


def _total_order(conflicts: list[Conflict], forced: list[str], leaders: list[str], by_id: Mapping[str, Agent],
                 tie: Mapping[str, float]) -> dict[str, int] | None:
    """Rank of each aircraft in one order of passing: priority, then the earliest arrival at
    any of its conflicts, then the seed's draw, subject to the forced leaders (a topological
    order of "forced leader before follower"); None if the forced ones contradict each other."""
    first: dict[str, float] = {}
    for c in conflicts:
        for who in (c.a, c.b):
            first[who] = min(first.get(who, math.inf), _entry_eta(c, who, by_id[who]))
    key = {a: (by_id[a].priority, first.get(a, math.inf), tie[a]) for a in by_id}
    before: dict[str, set[str]] = {a: set() for a in by_id}  # aircraft that must come before
    for k, c in enumerate(conflicts):
        if forced[k]:
            before[c.other(leaders[k])].add(leaders[k])
    order: list[str] = []
    left = set(by_id)
    while left:
        free = [a for a in left if not (before[a] & left)]
        if not free:
            return None
        a = min(free, key=key.__getitem__)
        order.append(a)
        left.discard(a)
    return {a: k for k, a in enumerate(order)}


# ------------------------------------------------------------------ timing
def _delays(by_id: Mapping[str, Agent], holds: Mapping[str, list[Hold]], conflicts: list[Conflict],
            params: CoordinationParams, ordered: tuple, knots: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]],
            also_gates: Iterable[Hold] = ()) -> dict[str, list[ZoneTiming]]:
    """Delays per aircraft (separation "geometry"): the least that make each aircraft reach each
    hold ``gap_s`` after its leader passes the gate.

    One pass over the event graph (``ordered``: nodes, successors, topological order) is exact:
    a delay slows the reference down only after the aircraft's last gate before that hold
    (``ZoneTiming.ramp_from``), so the time at a gate depends only on the delays of the holds
    before it, which the order has already fixed. ``knots``: filled with the timing knots made,
    by (aircraft, number of its delays then); given ones are taken as they are (a leader whose
    timing stays). ``also_gates``: holds not timed here whose gates the aircraft timed must still
    pass undelayed (their followers keep their timing)."""
    nodes, _succ, order = ordered
    gaps = [_gap(c, params) for c in conflicts]
    gates: dict[str, list[float]] = {a: [] for a in by_id}
    for h in [h for hs in holds.values() for h in hs] + [h for h in also_gates if h.leader in gates]:
        gates[h.leader].append(h.gate)
    for g in gates.values():
        g.sort()
    hold_s = {a: [h.s for h in hs] for a, hs in holds.items()}  # sorted: holds are by arc length
    delays: dict[str, list[ZoneTiming]] = {a: [] for a in by_id}
    as_lists: dict[tuple[str, int], tuple[list[float], list[float]]] = {}

    def time_at(who: str, s: float) -> float:
        key = (who, len(delays[who]))  # an aircraft's delays only grow: their count names them
        if key not in as_lists:
            if key not in knots:
                a = by_id[who]
                knots[key] = timing_knots(a.route, a.speed, a.accel, a.start_time,
                                          sorted(delays[who], key=lambda z: z.s_in), a.v0)
            as_lists[key] = (knots[key][0].tolist(), knots[key][1].tolist())
        return time_on(*as_lists[key], s)

    for v in order:
        who, s, kind = nodes[v]
        if kind != 0:
            continue
        # the holds at this s (math.isclose's default tolerance, relative 1e-9, within the window)
        window = 2e-9 * abs(s) + 1e-12
        here = holds[who][bisect.bisect_left(hold_s[who], s - window):bisect.bisect_right(hold_s[who], s + window)]
        need = max(time_at(h.leader, h.gate) + gaps[h.conflict] for h in here if math.isclose(h.s, s, abs_tol=1e-12))
        late = need - time_at(who, s)
        if late > 1e-3:
            before = bisect.bisect_left(gates[who], s - 1e-12)  # the last gate before s
            ramp_from = gates[who][before - 1] if before else 0.0
            delays[who].append(ZoneTiming(s, s, late, ramp_from))
    return delays


def _topological(nodes: list, succ: list[list[tuple[int, Hold | None]]]) -> list[int]:
    indeg = [0] * len(nodes)
    for v in range(len(nodes)):
        for w, _h in succ[v]:
            indeg[w] += 1
    ready = sorted((v for v in range(len(nodes)) if indeg[v] == 0), reverse=True)
    out = []
    while ready:
        v = ready.pop()
        out.append(v)
        for w, _h in succ[v]:
            indeg[w] -= 1
            if indeg[w] == 0:
                ready.append(w)
    return out


def _slot_delays(by_id: Mapping[str, Agent], intersections: Sequence[Intersection], crossings: Crossings,
                 params: CoordinationParams) -> dict[str, list[ZoneTiming]]:
    """The paper's eq. (timeslots): per intersection, each aircraft's zone entry at least
    ``delta_t_safe`` after the previous one's in the passing order v*; the delay is applied at
    the zone entry (incremental along the route)."""
    out: dict[str, list[ZoneTiming]] = {a: [] for a in by_id}
    total: dict[str, float] = {a: 0.0 for a in by_id}
    for n in sorted(range(len(intersections)), key=lambda n: intersections[n].id):
        ids, s_in, t_in, t_out, prio = [], [], [], [], []
        for a, crossing in crossings[n]:
            ids.append(a.id)
            s_in.append(crossing[0])
            t0 = a.start_time + total[a.id]
            t_in.append(t0 + float(eta(crossing[0], a.speed, a.accel, 0.0, a.v0)))
            t_out.append(t0 + float(eta(crossing[1], a.speed, a.accel, 0.0, a.v0)))
            prio.append(a.priority)
        if not ids:
            continue
        res = resolve(np.array(t_in), np.array(t_out), np.array(prio, float), params.delta_t_safe, params.seed)
        for k, who in enumerate(ids):
            d = float(res.t_in[k] - res.eta_in[k])
            if d > 1e-6:
                out[who].append(ZoneTiming(float(s_in[k]), float(s_in[k]), d))
                total[who] += d
    for v in out.values():
        v.sort(key=lambda z: z.s_in)
    return out


# ------------------------------------------------------------------ re-timing
def retime(plan: CoordinationPlan, late: Iterable[str], going: Iterable[str], at: Mapping[str, tuple[float, float]],
           t: float, intersections: Sequence[Intersection],
           params: CoordinationParams) -> tuple[CoordinationPlan, set[str]]:
    """``plan`` with the ``late`` aircraft, and every aircraft their new timing pushes back, timed
    again from now (``t``); every other aircraft keeps its timing. ``going``: the aircraft that
    may be re-timed (not arrived; ``late`` among them); ``at``: each aircraft's arc length on its
    route of ``plan`` and its speed (m, m/s).

    Every conflict, leader, hold and gate stays (only holds a re-timed aircraft has passed are
    dropped), so the event graph is the plan's, acyclic, and the holds keep the aircraft apart
    as they did. An aircraft is pushed back when it would now reach a hold ahead of it less than
    the gap after a re-timed leader passes the gate (one not passed yet); it is re-timed too, and
    so on, until no one is: then every hold ahead is reached at least the gap after its gate, as
    :func:`coordinate` plans it. A re-timed aircraft's route starts where it stands (arc lengths
    from there, as a new plan's); the new plan's ``agents``, ``conflicts``, ``holds`` and
    ``delays`` are in those arc lengths. Its delays are found as :func:`coordinate` finds them,
    its leaders' times at their gates from their own timing, kept or new. Separation "geometry"
    only. The new plan and the aircraft re-timed."""
    if params.separation != GEOMETRY:
        raise ValueError("re-timing keeps the geometry's holds: separation must be \"geometry\"")
    going = set(going)
    # the holds on an aircraft that left the plan (no longer an agent) go with this re-timing,
    # and their followers are re-timed without them
    gone = {a for a, hs in plan.holds.items() if a in plan.agents and any(h.leader not in plan.agents for h in hs)}
    if gone:
        plan = replace(plan, holds={a: [h for h in hs if h.leader in plan.agents] for a, hs in plan.holds.items()
                                    if a in plan.agents})
    on: dict[str, list[Hold]] = {}  # per leader, the holds waiting on its gates
    for hs in plan.holds.values():
        for h in hs:
            on.setdefault(h.leader, []).append(h)
    # per leader: the holds ahead of a going aircraft, waiting on a gate of it ahead
    waits_on = {leader: [h for h in hs if h.aircraft in going and at[leader][0] < h.gate - 1e-6
                         and h.s >= at[h.aircraft][0] - params.hold_margin_m - 1e-9] for leader, hs in on.items()}
    moved, hops = (set(late) | gone) & going, 0
    while True:
        timed = _timing(plan, moved, on, at, t, params)
        pushed = {h.aircraft for a in moved for h in waits_on.get(a, ()) if h.aircraft not in moved
                  and timed.time_at(a, h.gate) + _gap(plan.conflicts[h.conflict], params)
                  > plan.time_at(h.aircraft, h.s) + 1e-3}
        if not pushed:
            break
        hops += 1
        if hops >= RETIME_HOPS or len(moved | pushed) > RETIME_ALL_SHARE * len(going):
            moved = going  # pushing on hop by hop would cost more than one pass over all
        else:
            moved |= pushed
    shift = timed.shift
    agents = {**plan.agents, **timed.agents}
    holds = {a: timed.holds[a] if a in moved else [_shifted(h, shift) if h.leader in moved else h for h in hs]
             for a, hs in plan.holds.items()}
    conflicts = [c if c.a not in moved and c.b not in moved else
                 Conflict(c.a, c.b, c.sep, c.cells - np.array([shift.get(c.a, 0.0), shift.get(c.b, 0.0)]), c.where,
                          c.kind) for c in plan.conflicts]
    crossings = [[(agents[x.id], (max(0.0, c[0] - shift[x.id]), c[1] - shift[x.id])) if x.id in moved else (x, c)
                  for x, c in through if x.id not in moved or c[1] > shift[x.id]] for through in plan.crossings]
    out = CoordinationPlan(agents, conflicts, plan.leaders, holds, {**plan.delays, **timed.delays}, {}, plan.forced,
                           crossings, plan.orders)
    out._knots = {**{a: k for a, k in plan._knots.items() if a not in moved}, **timed.knots}
    out.passing_order = _passing_orders(out, intersections, crossings, plan.orders)
    return out, moved


@dataclass
class _Timing:
    """The new timing of the aircraft re-timed (:func:`retime`), in their routes from where they
    stand (``shift``: where that is on the plan's route)."""

    agents: dict[str, Agent]
    holds: dict[str, list[Hold]]  # the holds ahead of each
    delays: dict[str, list[ZoneTiming]]
    knots: dict[str, tuple[np.ndarray, np.ndarray]]
    shift: dict[str, float]
    _lists: dict[str, tuple[list[float], list[float]]] = field(default_factory=dict)

    def time_at(self, who: str, gate: float) -> float:
        """When re-timed ``who`` reaches ``gate`` (arc length on its route of the plan in force)."""
        if who not in self._lists:
            self._lists[who] = (self.knots[who][0].tolist(), self.knots[who][1].tolist())
        return time_on(*self._lists[who], gate - self.shift[who])


def _timing(plan: CoordinationPlan, moved: set[str], on: Mapping[str, list[Hold]],
            at: Mapping[str, tuple[float, float]], t: float, params: CoordinationParams) -> _Timing:
    """The ``moved`` aircraft timed again from where they stand; ``on``: per leader, the holds
    waiting on its gates."""
    order = [a for a in plan.agents if a in moved]  # the plan's order, not the set's (it varies with the hash seed)
    shift = {a: at[a][0] for a in order}
    agents, holds, timing = {}, {}, {}  # timing: the holds it is timed at, their gates not passed
    for a in order:
        x, cut = plan.agents[a], shift[a]
        agents[a] = Agent(a, x.route.between(cut, x.route.length) if cut > 0.0 else x.route, x.priority, x.speed,
                          x.accel, x.radius, max(t, x.start_time), max(at[a][1], 0.0),
                          tuple(max(0.0, h - cut) for h in x.holding if h >= cut - params.hold_margin_m))
        # a hold it stopped a touch past (within the margin) is where it stands
        here = agents[a].route.point_at(0.0)
        ahead = [h for h in plan.holds[a] if h.s - cut >= -params.hold_margin_m - 1e-9]
        holds[a] = [_shifted(h, shift, (float(here[0]), float(here[1]))) for h in ahead]
        timing[a] = [x for h, x in zip(ahead, holds[a]) if at[h.leader][0] < h.gate - 1e-6]
    # the leaders that keep their timing: their times at their gates, from the plan's knots
    by_id = dict(agents)
    knots: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
    for hs in timing.values():
        for h in hs:
            if h.leader not in by_id:
                by_id[h.leader] = plan.agents[h.leader]
                knots[(h.leader, 0)] = plan.knots(h.leader)
    # the gates ahead of a re-timed aircraft whose followers keep their timing
    kept = [x for a in order for h in on.get(a, ()) if h.aircraft not in moved
            for x in (_shifted(h, shift),) if x.gate > 1e-6]
    delays = _delays(by_id, timing, plan.conflicts, params, _ordered(timing, by_id), knots, kept)
    final = {}
    for a in order:
        final[a] = knots.get((a, len(delays[a])))
        if final[a] is None:  # (the timing asked for no time of it after its last delay)
            x = agents[a]
            final[a] = timing_knots(x.route, x.speed, x.accel, x.start_time, sorted(delays[a], key=lambda z: z.s_in),
                                    x.v0)
    return _Timing(agents, holds, {a: delays[a] for a in order}, final, shift)


def _gap(c: Conflict, params: CoordinationParams) -> float:
    return params.trail_gap_s if c.kind == SAME_DIRECTION else params.gap_s


def _shifted(h: Hold, shift: Mapping[str, float], here: tuple[float, float] | None = None) -> Hold:
    """``h`` in the arc lengths of re-timed routes (``shift``: where each one now starts); one its
    aircraft is past is at its start (``here``, ENU m)."""
    s = h.s - shift.get(h.aircraft, 0.0)
    return Hold(h.aircraft, max(0.0, s), h.leader, h.gate - shift.get(h.leader, 0.0), h.conflict,
                h.where if s >= 0.0 or here is None else here, h.trail)


def _ordered(holds: Mapping[str, list[Hold]], by_id: Mapping[str, Agent]) -> tuple:
    """The event graph of ``holds`` (nodes, successors) and its topological order (every node
    when it is acyclic)."""
    nodes, succ = _event_graph(holds, by_id)
    return nodes, succ, _topological(nodes, succ)


def _passing_orders(plan: CoordinationPlan, intersections: Sequence[Intersection], crossings: Crossings,
                    orders: Mapping[str, list[str]]) -> dict[str, list[str]]:
    """Every aircraft of every intersection, in the order they are planned to enter it."""
    out: dict[str, list[str]] = {}
    for inter, through in zip(intersections, crossings):
        entries = []
        for a, crossing in through:
            entries.append((plan.time_at(a.id, crossing[0]), orders.get(inter.id, []).index(a.id)
                            if a.id in orders.get(inter.id, []) else 0, a.id))
        out[inter.id] = [who for _t, _k, who in sorted(entries)]
    return out


__all__ = ["Agent", "Intersection", "CoordinationParams", "CoordinationPlan", "Hold", "Unresolvable",
           "coordinate", "retime", "find_cycle", "GEOMETRY", "DELTA_T_SAFE", "SEPARATION_MODES"]
