"""Holding positions in the coordination: a follower waits at the last holding position on its
route short of the conflict (within reach, none of its conflicts in between), else just short
of the conflict as without one; deadlock freedom and separation kept either way."""
import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safetaxi.core.coordination import Agent, CoordinationParams, Intersection, Unresolvable, coordinate, find_cycle
from safetaxi.core.planner import holding_arcs, route_through
from safetaxi.core.traffic import Member, Traffic

from .plan_checks import assert_references_apart, crossing_corners

PHI = math.pi / 6
PARAMS = CoordinationParams()
SEP = PARAMS.separation_m(0.25, 0.25)


def agent(ident, points, priority=2, holding=(), start=0.0, v0=0.0):
    route = route_through(points, 0.5, PHI)
    return Agent(ident, route, priority, 0.5, 0.5, 0.25, start, v0, holding_arcs(route, holding))


def crossing(holding=(), params=PARAMS, v0=0.0, extra=()):
    """a (W -> E, gives way) and b (S -> N, priority) through the origin; a's holding positions."""
    agents = [agent("a", [(-4, 0), (4, 0)], 2, holding, v0=v0), agent("b", [(0, -4), (0, 4)], 1), *extra]
    return coordinate(agents, params=params)


def first_hold(plan, who, leader):
    return min((h for h in plan.holds[who] if h.leader == leader), key=lambda h: h.s)


def test_the_hold_moves_back_to_a_holding_position_within_reach():
    plain = first_hold(crossing(), "a", "b")
    assert plain.where[0] == pytest.approx(-SEP - PARAMS.hold_margin_m, abs=0.1)  # just short of the conflict
    plan = crossing(holding=[(-2.2, 0.0)])  # 1.2 m short of that: within 2 separations
    h = first_hold(plan, "a", "b")
    assert h.where == pytest.approx((-2.2, 0.0), abs=1e-6) and h.s == pytest.approx(1.8, abs=1e-6)
    assert h.gate == plain.gate and not h.trail  # it waits for the same event
    # the later holds (inside the conflict) are those without the holding position
    rest = lambda p: [(x.s, x.gate) for x in p.holds["a"] if x is not first_hold(p, "a", "b")]
    assert rest(plan) == rest(crossing())
    # planned to reach it gap_s after b passes the gate, and the plan is live
    assert plan.time_at("a", h.s) == pytest.approx(plan.time_at("b", h.gate) + PARAMS.gap_s, abs=0.05)
    assert find_cycle(plan.holds, plan.agents) is None


def test_the_last_holding_position_short_of_the_conflict_is_taken():
    h = first_hold(crossing(holding=[(-3.0, 0.0), (-2.2, 0.0), (1.0, 0.0)]), "a", "b")
    assert h.where == pytest.approx((-2.2, 0.0), abs=1e-6)  # not the earlier one, not the one past the conflict


def test_a_holding_position_out_of_reach_leaves_the_hold_where_it_is():
    plain = crossing()
    far = crossing(holding=[(-3.5, 0.0)])  # 2.6 m short: beyond 2 separations (1.7 m)
    assert far.holds == plain.holds and far.delays == plain.delays
    # the reach is a setting: at 4 separations that one is taken
    wide = crossing(holding=[(-3.5, 0.0)], params=dataclasses.replace(PARAMS, hold_reach_sep=4.0))
    assert first_hold(wide, "a", "b").where == pytest.approx((-3.5, 0.0), abs=1e-6)
    # and 0 turns it off
    off = crossing(holding=[(-2.2, 0.0)], params=dataclasses.replace(PARAMS, hold_reach_sep=0.0))
    assert off.holds == plain.holds


def test_a_holding_position_inside_or_before_another_conflict_is_not_used():
    wide = dataclasses.replace(PARAMS, hold_reach_sep=4.0)
    # c crosses a's route at x = -2.5 (after a's start and before the crossing with b)
    c = agent("c", [(-2.5, -4), (-2.5, 4)], 3)
    base = crossing(params=wide, extra=[c])
    for hp in [(-2.5, 0.0), (-3.5, 0.0)]:  # inside that conflict / short of it: c's between
        plan = crossing(holding=[hp], params=wide, extra=[c])
        assert first_hold(plan, "a", "b").s == first_hold(base, "a", "b").s
    # past that conflict (it ends ~0.85 m after x = -2.5, and one step more), it is used
    plan = crossing(holding=[(-1.45, 0.0)], params=wide, extra=[c])
    assert first_hold(plan, "a", "b").where == pytest.approx((-1.45, 0.0), abs=1e-6)


def test_a_moving_aircraft_does_not_hold_where_it_can_no_longer_stop():
    # re-planned at 0.5 m/s: stopping takes ~0.28 m, so a holding position 0.1 m ahead is no place to hold
    plan = crossing(holding=[(-3.9, 0.0)], v0=0.5, params=dataclasses.replace(PARAMS, hold_reach_sep=4.0))
    assert first_hold(plan, "a", "b").s > 0.5
    plan = crossing(holding=[(-3.5, 0.0)], v0=0.5, params=dataclasses.replace(PARAMS, hold_reach_sep=4.0))
    assert first_hold(plan, "a", "b").s == pytest.approx(0.5, abs=1e-6)


def test_a_replan_keeps_the_holding_position_on_the_whole_route():
    route = route_through([(-4, 0), (4, 0)], 0.5, PHI)
    members = [Member("a", route, 2, 0.5, 0.5, 0.25, 0.0, holding_arcs(route, [(-2.2, 0.0)])),
               Member("b", route_through([(0, -4), (0, 4)], 0.5, PHI), 1, 0.5, 0.5, 0.25)]
    traffic = Traffic(members, [], PARAMS, dt=0.1, replan_tolerance_s=1.0, replan_interval_s=1.0)
    hold = traffic.flight_plans["a"].holds[0]
    assert hold.s == pytest.approx(1.8, abs=1e-6)
    for progress, speed in ((1.0, 0.5), (1.8 + 0.01, 0.0)):  # on the way to it; stopped at it (a touch past)
        traffic.progress.update(a=progress)
        assert traffic.replan(2.0, {"a": speed, "b": 0.0}, set())
        hold = traffic.flight_plans["a"].holds[0]
        assert hold.where == pytest.approx((-2.2 + max(0.0, progress - 1.8), 0.0), abs=1e-6)


@st.composite
def crossings_with_holding(draw):
    """2-5 aircraft through one point from different directions, each with 0-3 holding positions
    on its route."""
    out = []
    for k, pts in enumerate(draw(crossing_corners())):
        along = draw(st.lists(st.floats(0.0, 0.95), max_size=3))
        hps = [(pts[0][0] * (1 - f), pts[0][1] * (1 - f)) for f in along]
        out.append(agent(f"a{k}", pts, draw(st.integers(1, 3)), hps, draw(st.floats(0.0, 3.0))))
    return out


@settings(max_examples=30, deadline=None)
@given(crossings_with_holding())
def test_holds_at_holding_positions_stay_live_and_apart(agents):
    """Whatever the holding positions: the plan is free of deadlock, each hold is at a holding
    position or where it is without one, never later and outside the follower's conflicts,
    and the planned references never bring two aircraft within the D-CBF radius."""
    inter = [Intersection("X", (0.0, 0.0), 1.5)]
    try:
        plan = coordinate(agents, inter)
    except Unresolvable:
        return
    plain = coordinate([dataclasses.replace(a, holding=()) for a in agents], inter)
    assert find_cycle(plan.holds, plan.agents) is None
    if plan.leaders == plain.leaders:
        for who, hs in plan.holds.items():
            was = {(h.conflict, h.gate): h.s for h in plain.holds[who]}
            for h in hs:
                s0 = was[(h.conflict, h.gate)]
                assert h.s == s0 or (h.s < s0 and any(abs(h.s - p) < 1e-9 for p in plan.agents[who].holding))
                for c in plan.conflicts:
                    if who in (c.a, c.b) and h.s != s0:
                        lo, hi = c.range_of(who)
                        assert not (lo <= h.s <= hi)
    assert_references_apart(plan, agents, 0.25 + PARAMS.d_safe)
