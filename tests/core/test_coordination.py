"""Whole-route coordination: conflicts, who leads, holds and gates, deadlock freedom, refusals,
and the plan's timing kept apart by the geometry."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safetaxi.core.conflicts import CROSSING, OPPOSITE, SAME_DIRECTION, pair_conflicts
from safetaxi.core.coordination import (Agent, CoordinationParams, Hold, Intersection, Unresolvable,
                                        coordinate, find_cycle)
from safetaxi.core.planner import route_through

from .plan_checks import assert_references_apart, crossing_corners

PHI = math.pi / 6
PARAMS = CoordinationParams()


def agent(ident, points, priority=2, start=0.0, speed=0.5, radius=0.25):
    return Agent(ident, route_through(points, 0.5, PHI), priority, speed, 0.5, radius, start)


def test_conflict_kinds_and_places():
    a = route_through([(-4, 0), (4, 0)], 0.5, PHI)
    assert [c.kind for c in pair_conflicts("a", a, "b", route_through([(0, -4), (0, 4)], 0.5, PHI), 0.75)] == [CROSSING]
    (c,) = pair_conflicts("a", a, "b", route_through([(0, -4), (0, 4)], 0.5, PHI), 0.75)
    assert math.hypot(*c.where) < 0.1 and c.a_range[0] == pytest.approx(4 - 0.75, abs=0.06)
    (c,) = pair_conflicts("a", a, "b", route_through([(-6, 0.2), (2, 0.2)], 0.5, PHI), 0.75)
    assert c.kind == SAME_DIRECTION
    (c,) = pair_conflicts("a", a, "b", route_through([(3, 0.3), (-3, 0.3)], 0.5, PHI), 0.75)
    assert c.kind == OPPOSITE
    assert pair_conflicts("a", a, "b", route_through([(-4, 1.0), (4, 1.0)], 0.5, PHI), 0.75) == []


def test_crossing_follower_holds_short_until_the_leader_is_clear():
    plan = coordinate([agent("a", [(-4, 0), (4, 0)], priority=1), agent("b", [(0, -4), (0, 4)], priority=2)])
    assert plan.leaders == ["a"] and plan.holds["a"] == []
    holds = plan.holds["b"]
    sep = PARAMS.separation_m(0.25, 0.25)
    # b first holds outside the separation of a's route; a's last gate is where it leaves b's
    assert abs(holds[0].where[1]) >= sep - 0.06
    assert plan.agents["a"].route.point_at(holds[-1].gate)[0] == pytest.approx(sep, abs=0.06)
    # each later hold lets b a little further while a gets clear (never closer than sep)
    for h in holds:
        pb = plan.agents["b"].route.point_at(h.s)
        pa = plan.agents["a"].route.point_at(h.gate)
        assert np.linalg.norm(pa - pb) >= sep - 0.06
    # and it is planned to arrive at its first hold gap_s after a passes that gate
    h = holds[0]
    assert plan.time_at("b", h.s) == pytest.approx(plan.time_at("a", h.gate) + PARAMS.gap_s, abs=0.05)


def test_in_trail_follower_gets_a_gate_per_block():
    plan = coordinate([agent("lead", [(0, 0), (10, 0)]), agent("follow", [(-2, 0), (6, 0)])])
    holds = plan.holds["follow"]
    assert plan.leaders == ["lead"] and len(holds) > 5  # it trails block by block
    gates = [h.gate for h in holds]
    assert gates == sorted(gates)
    # trailing by about a separation, never closer
    for h in holds:
        gap = (plan.agents["lead"].route.point_at(h.gate)[0]) - plan.agents["follow"].route.point_at(h.s)[0]
        assert gap >= PARAMS.separation_m(0.25, 0.25) - 0.06


@pytest.mark.parametrize("routes,who,words", [
    ([[(-4, 0), (0, 0), (0, 3)], [(0, -4), (0, 0), (0, 3)]], {"a", "b"}, "end within"),  # the same goal
    ([[(-4, 0), (4, 0)], [(4, 0.2), (-4, 0.2)]], {"a", "b"}, "start within"),  # swap on one lane
])
def test_unresolvable_is_refused_with_the_reason(routes, who, words):
    with pytest.raises(Unresolvable) as e:
        coordinate([agent("a", routes[0]), agent("b", routes[1])])
    assert set(e.value.aircraft) == who and words in e.value.reason and e.value.where


def test_a_rotation_no_order_can_untie_is_refused():
    # each leaves by the arm the next one waits on, beyond it: through one centre, no order works
    arms = {"W": (-1, 0), "N": (0, 1), "E": (1, 0)}

    def route(frm, to):
        return [(4.5 * arms[frm][0], 4.5 * arms[frm][1]), (0, 0), (6.0 * arms[to][0], 6.0 * arms[to][1])]

    with pytest.raises(Unresolvable) as e:
        coordinate([agent("a", route("E", "W")), agent("b", route("W", "N")), agent("c", route("N", "E"))])
    assert set(e.value.aircraft) == {"a", "b", "c"}


def test_find_cycle_finds_a_deadlock_and_only_one():
    a = {x: agent(x, [(0, 0), (5, 0)]) for x in "ab"}
    ok = {"a": [], "b": [Hold("b", 1.0, "a", 2.0, 0, (0, 0))]}
    assert find_cycle(ok, a) is None
    bad = {"a": [Hold("a", 1.0, "b", 3.0, 0, (0, 0))], "b": [Hold("b", 1.0, "a", 3.0, 1, (0, 0))]}
    assert {h.aircraft for h in find_cycle(bad, a)} == {"a", "b"}


def test_paper_passing_order_inside_an_intersection():
    # four aircraft through one zone: the leaders follow Alg. 1's v* (priority, then arrival)
    routes = {"nv1": [(-4.0, 0), (0, 0), (2.12, 2.12)], "nv2": [(0, -4.3), (0, 0), (-2.12, 2.12)],
              "nv3": [(4.6, 0), (0, 0), (-2.12, -2.12)], "nv4": [(0, 4.9), (0, 0), (2.12, -2.12)]}
    prio = {"nv1": 2, "nv2": 1, "nv3": 2, "nv4": 3}
    plan = coordinate([agent(k, v, prio[k]) for k, v in routes.items()], [Intersection("X1", (0.0, 0.0), 1.5)])
    assert plan.passing_order["X1"] == ["nv2", "nv1", "nv3", "nv4"]
    order = plan.passing_order["X1"]
    for c, lead in zip(plan.conflicts, plan.leaders):
        assert order.index(lead) < order.index(c.other(lead))


@st.composite
def crossings(draw):
    """2-5 aircraft through one point from different directions at random starts."""
    return [agent(f"a{k}", pts, draw(st.integers(1, 3)), draw(st.floats(0.0, 3.0)))
            for k, pts in enumerate(draw(crossing_corners()))]


@settings(max_examples=25, deadline=None)
@given(crossings())
def test_planned_references_keep_every_pair_apart(agents):
    """Followed exactly, the planned references never bring two aircraft within the D-CBF
    radius of each other (the plan's spacing comes from the geometry, not a constant)."""
    try:
        plan = coordinate(agents, [Intersection("X", (0.0, 0.0), 1.5)])
    except Unresolvable:
        return
    assert_references_apart(plan, agents, 0.25 + PARAMS.d_safe)


def _grid_traffic(mode):
    """The bench's 50 aircraft on its 30-junction grid, routed and resolved as the bench does:
    (agents by id, the junctions, the parameters, the plan)."""
    from safetaxi.bench import layout as bench
    from safetaxi.core.taxiway_graph import TaxiwayGraph

    params = CoordinationParams(d_safe=bench.D_SAFE)
    junctions, agents, plan, _route_ms, _resolve_ms = bench._route_and_resolve(
        TaxiwayGraph(bench.grid_layout()), bench.requests(), params, mode)
    return {a.id: a for a in agents}, junctions, params, plan


def test_the_array_acyclicity_check_agrees_with_find_cycle():
    from safetaxi.core.coordination import _Blocks

    by_id, _junctions, params, plan = _grid_traffic("shortest")
    conflicts = plan.conflicts
    blocks = _Blocks(conflicts, by_id, params)
    rng = np.random.default_rng(7)
    verdicts = []
    for trial in range(40):
        # from one conflict to all of them, each leader drawn: most choices of many have a cycle
        ks = rng.choice(len(conflicts), size=int(rng.integers(1, len(conflicts) + 1)), replace=False)
        choice = [(int(k), conflicts[k].a if rng.random() < 0.5 else conflicts[k].b) for k in ks]
        verdicts.append(blocks.acyclic(choice))
        assert verdicts[-1] == (find_cycle(blocks.holds(choice), by_id) is None), trial
    assert 5 < sum(verdicts) < 35  # both answers are exercised


def test_the_deadlock_free_search_is_the_depth_first_one_level_by_level(monkeypatch):
    from safetaxi.core import coordination as co

    calls, checks = [], []
    search, check = co._acyclic, co._Blocks.acyclic

    def recorded(*args):
        calls.append(args)
        return search(*args)

    def counted(self, assign):
        checks.append(1)
        return check(self, assign)

    monkeypatch.setattr(co, "_acyclic", recorded)
    monkeypatch.setattr(co._Blocks, "acyclic", counted)
    by_id, _junctions, _params, plan = _grid_traffic("conflict_aware")
    conflicts, leaders, forced, _by_id, _tie, blocks = calls[0]
    assert not check(blocks, enumerate(leaders))  # this traffic's own choices deadlock: the search runs
    free = sorted((k for k in range(len(conflicts)) if not forced[k]),
                  key=lambda k: min(co._entry_eta(conflicts[k], w, by_id[w]) for w in (conflicts[k].a, conflicts[k].b)))

    def one_level_at_a_time(assign, at):  # the oracle: in order of arrival, each its own choice first
        if at == len(free):
            return assign
        k = free[at]
        for lead in (leaders[k], conflicts[k].other(leaders[k])):
            trial = {**assign, k: lead}
            if check(blocks, trial.items()):
                out = one_level_at_a_time(trial, at + 1)
                if out is not None:
                    return out
        return None

    expected = one_level_at_a_time({k: leaders[k] for k in range(len(conflicts)) if forced[k]}, 0)
    assert plan.leaders == [expected[k] for k in range(len(conflicts))]
    assert sum(x != y for x, y in zip(plan.leaders, leaders)) >= 5
    assert len(checks) < len(free)  # one level at a time asks at least once per choice
