"""The traffic's reroute of one of its aircraft (``Traffic.replace``): a new route planned as a
newcomer's, or, when that leaves no safe order, nothing changed."""
from __future__ import annotations

import math

import pytest

from safetaxi.core.coordination import CoordinationParams, Unresolvable
from safetaxi.core.planner import route_through
from safetaxi.core.traffic import Member, Traffic

PHI = math.pi / 6
PARAMS = CoordinationParams()


def member(ident, points):
    return Member(ident, route_through(points, 0.5, PHI), 2, 0.5, 0.5, 0.25)


def traffic():
    # b's route runs through a's start: a leads there (it cannot hold short of where it stands)
    return Traffic([member("a", [(0, 0), (8, 0)]), member("b", [(0, 4), (0, -4)])], [], PARAMS, dt=0.1,
                   replan_tolerance_s=1.0, replan_interval_s=1.0)


def test_a_reroute_is_planned_with_the_others_keeping_theirs():
    t = traffic()
    b_route = t.members["b"].route
    t.replace(member("a", [(0, 0), (-8, 0)]), 1.0, {"a": 0.0, "b": 0.0}, set())
    assert t.members["a"].route.points[-1] == pytest.approx((-8.0, 0.0))
    assert t.members["b"].route is b_route and set(t.flight_plans) == {"a", "b"}
    assert t.flight_plans["a"].reference.states[-1][:2] == pytest.approx((-8.0, 0.0), abs=0.05)


def test_a_reroute_with_no_safe_order_changes_nothing():
    """a's new route runs north through b's start while b's runs south through a's: each
    starts inside the other's conflict, so neither can hold short."""
    t = traffic()
    before = (dict(t.members), dict(t.progress), dict(t.flight_plans), dict(t.acting), list(t.plan.agents))
    with pytest.raises(Unresolvable, match="neither can hold short"):
        t.replace(member("a", [(0, 0), (0, 8)]), 1.0, {"a": 0.0, "b": 0.0}, set())
    assert (dict(t.members), dict(t.progress), dict(t.flight_plans), dict(t.acting), list(t.plan.agents)) == before
    assert t.members["a"].route.points[-1] == pytest.approx((8.0, 0.0))
