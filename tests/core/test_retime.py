"""A re-plan re-times (``coordination.retime`` through ``Traffic.replan``): the late aircraft and
every aircraft their new timing pushes back get new flight plans, timed from where they
stand; every hold and gate stays; the others keep their flight plans, version included."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safetaxi.core.conflicts import SAME_DIRECTION
from safetaxi.core.coordination import CoordinationParams, Unresolvable
from safetaxi.core.planner import route_through
from safetaxi.core.taxi_routing import junctions_used, plan_routes
from safetaxi.core.taxiway_graph import TaxiwayGraph
from safetaxi.core.traffic import KEEP_VERSIONS, Member, Traffic

from .plan_checks import crossing_corners

PHI = math.pi / 6
PARAMS = CoordinationParams()


def _traffic(corners, priorities):
    members = [Member(f"a{k}", route_through(c, 0.5, PHI), p, 0.5, 0.5, 0.25) for k, (c, p) in
               enumerate(zip(corners, priorities))]
    return Traffic(members, [], PARAMS, dt=0.1, replan_tolerance_s=1.0, replan_interval_s=1.0)


def _on_plan(traffic, t, late=None, behind_s=0.0):
    """Every aircraft where its plan has it at ``t`` (``late`` ``behind_s`` behind), and its speed."""
    speeds = {}
    for a in traffic.plan.agents:
        s_k, t_k = traffic.plan.knots(a)
        when = t - (behind_s if a == late else 0.0)
        traffic.progress[a] = traffic.offsets[a] + float(np.interp(when, t_k, s_k))
        i = min(max(int(np.searchsorted(t_k, when)), 1), len(t_k) - 1)
        speeds[a] = float((s_k[i] - s_k[i - 1]) / max(t_k[i] - t_k[i - 1], 1e-9))
    return speeds


def _whole(fp):
    """A flight plan's holds in whole-route arc lengths: what the aircraft acts on."""
    return [(h.s, h.leader, h.gate, h.where, h.trail) for h in fp.holds]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crossing_corners(), st.data())
def test_a_replan_re_times_the_late_one_and_those_it_pushes_back_and_keeps_every_hold(corners, data):
    try:
        traffic = _traffic(corners, data.draw(st.lists(st.integers(1, 3), min_size=len(corners),
                                                       max_size=len(corners))))
    except Unresolvable:
        return
    late = data.draw(st.sampled_from(list(traffic.plan.agents)))
    t = data.draw(st.floats(0.5, 6.0))
    _check_retime(traffic, t, late, data.draw(st.floats(1.5, 4.0)))


def test_a_late_aircraft_on_an_airport_pushes_back_hop_by_hop():
    """The 50 aircraft of ``bench layout``: a late one that pushes back a few, not everyone."""
    from safetaxi.bench import layout

    params = CoordinationParams(d_safe=layout.D_SAFE)
    graph = TaxiwayGraph(layout.grid_layout())
    reqs = layout.requests()
    routes = plan_routes(graph, reqs, layout.MODE)
    zones = graph.zones(junctions_used(list(routes.values())), layout.RADIUS,
                        params.separation_m(layout.RADIUS, layout.RADIUS))
    members = [Member(a.id, a.route, a.priority, a.speed, a.accel, a.radius) for a in layout._agents(routes, reqs)]
    sizes = []
    for late in ("a2", "a3", "a13", "a14"):
        traffic = Traffic(members, zones, params, dt=0.1, replan_tolerance_s=1.5, replan_interval_s=2.0)
        sizes.append(len(_check_retime(traffic, 3.0, late, 3.0, params)))
    assert sizes[0] == 1 and any(1 < n < len(members) for n in sizes), sizes


def _check_retime(traffic, t, late, behind_s, params=PARAMS) -> set[str]:
    """``late`` ``behind_s`` behind its plan at ``t``, everyone else on theirs: the re-plan's
    flight plans and timing (module text); the aircraft re-timed."""
    ids = list(traffic.plan.agents)
    speeds = _on_plan(traffic, t, late, behind_s)
    before = dict(traffic.flight_plans)
    plan_before = traffic.plan
    slack_before = _slack(traffic, params)
    assert traffic.replan(t, speeds, set(), {late})
    after = traffic.flight_plans
    moved = {a for a, fp in after.items() if fp.version == traffic.version}
    assert late in moved
    for a in ids:
        if a not in moved:
            assert after[a] is before[a]  # the same flight plan, version and all
            continue
        # the holds it has not passed, where they were (whole-route arc lengths, leaders, gates)
        ahead = [h for h in _whole(before[a]) if h[0] >= traffic.progress[a] - params.hold_margin_m - 1e-9]
        now = _whole(after[a])
        assert [(h[1], h[4]) for h in now] == [(h[1], h[4]) for h in ahead]
        assert [h[2] for h in now] == pytest.approx([h[2] for h in ahead], abs=1e-9)
        assert [h[0] for h in now] == pytest.approx([max(h[0], traffic.progress[a]) for h in ahead], abs=1e-9)
        assert after[a].s0 == traffic.progress[a] and after[a].reference.t0 >= t - 1e-9
    # the timing: every aircraft reaches every hold ahead of it no earlier than the leader passes
    # the gate (one not passed), plus the gap, as the plan before had it: a re-timed one as
    # planned, one that kept its timing because the new times do not push it back
    for key, slack in _slack(traffic, params).items():
        assert slack >= min(slack_before[key], 0.0) - 2e-3, (key, slack, slack_before[key], key[0] in moved)
    assert traffic.plan.leaders == plan_before.leaders and len(traffic.plan.conflicts) == len(plan_before.conflicts)
    return moved


def _slack(traffic, params) -> dict[tuple, float]:
    """Per hold ahead whose gate is not passed (by follower, leader and whole-route gate): how
    much later than its leader's time at the gate plus the gap the follower is planned there, s."""
    plan, out = traffic.plan, {}
    for a in plan.agents:
        for h in plan.holds[a]:
            gate = traffic.offsets[h.leader] + h.gate
            if traffic.offsets[a] + h.s < traffic.progress[a] - params.hold_margin_m - 1e-9 \
                    or traffic.progress[h.leader] >= gate - 1e-6:
                continue
            gap = params.trail_gap_s if plan.conflicts[h.conflict].kind == SAME_DIRECTION else params.gap_s
            out[(a, h.leader, round(gate, 6))] = plan.time_at(a, h.s) - plan.time_at(h.leader, h.gate) - gap
    return out


def test_an_aircraft_no_one_waits_on_is_re_timed_alone():
    # b crosses a's route after a has passed: b follows a there; a late b holds no one up
    traffic = _traffic([[(-4, 0), (0, 0), (4, 0)], [(0, -5.5), (0, 0), (0, 3.2)]], [1, 2])
    (h,) = {h.leader for h in traffic.plan.holds["a1"]} | {h.leader for h in traffic.plan.holds["a0"]}
    follower = "a1" if h == "a0" else "a0"
    speeds = _on_plan(traffic, 2.0, follower, 2.0)
    assert traffic.replan(2.0, speeds, set(), {follower})
    assert {a for a, fp in traffic.flight_plans.items() if fp.version == traffic.version} == {follower}
    # its leader late instead: the follower's hold waits on its gate, so both are re-timed
    traffic = _traffic([[(-4, 0), (0, 0), (4, 0)], [(0, -5.5), (0, 0), (0, 3.2)]], [1, 2])
    speeds = _on_plan(traffic, 1.0, h, 2.0)
    assert traffic.replan(1.0, speeds, set(), {h})
    assert {a for a, fp in traffic.flight_plans.items() if fp.version == traffic.version} == {"a0", "a1"}


def test_a_follower_with_time_to_spare_is_not_pushed_back():
    # a1 starts 9 m out: it reaches its hold seconds after a0 is past, so a0 2 s late changes nothing for it
    traffic = _traffic([[(-4, 0), (0, 0), (4, 0)], [(0, -9.0), (0, 0), (0, 3.2)]], [1, 2])
    (hold,) = [h for h in traffic.plan.holds["a1"]][:1]
    assert hold.leader == "a0"
    spare = traffic.plan.time_at("a1", hold.s) - traffic.plan.time_at("a0", hold.gate) - PARAMS.gap_s
    assert spare > 3.0
    speeds = _on_plan(traffic, 1.0, "a0", 2.0)
    kept = traffic.flight_plans["a1"]
    assert traffic.replan(1.0, speeds, set(), {"a0"})
    assert traffic.flight_plans["a1"] is kept and traffic.flight_plans["a0"].version == traffic.version
    # late by more than its spare time, it is pushed back
    traffic = _traffic([[(-4, 0), (0, 0), (4, 0)], [(0, -9.0), (0, 0), (0, 3.2)]], [1, 2])
    speeds = _on_plan(traffic, 1.0 + spare + 1.0, "a0", spare + 1.0)
    assert traffic.replan(1.0 + spare + 1.0, speeds, set(), {"a0"})
    assert {a for a, fp in traffic.flight_plans.items() if fp.version == traffic.version} == {"a0", "a1"}


def test_a_flight_plan_kept_through_many_re_plans_can_still_be_taken():
    """An aircraft whose flight plan no re-plan changed can take it (its clearance accepted) after
    more re-plans than the versions kept."""
    traffic = _traffic([[(-4, 0), (0, 0), (4, 0)], [(0, -5.5), (0, 0), (0, 3.2)]], [1, 2])
    leader = next(h.leader for hs in traffic.plan.holds.values() for h in hs)
    follower = "a1" if leader == "a0" else "a0"
    kept = traffic.flight_plans[leader]
    for k in range(KEEP_VERSIONS + 3):
        speeds = _on_plan(traffic, 1.0 + 0.01 * k, follower, 2.0)
        assert traffic.replan(1.0 + 0.01 * k, speeds, set(), {follower})
    assert traffic.flight_plans[leader] is kept and traffic.version > kept.version + KEEP_VERSIONS
    traffic.take(leader, kept.version)
    assert traffic.acting[leader] is kept


def test_the_holds_on_an_aircraft_that_left_the_traffic_go_with_the_next_re_plan():
    """An aircraft withdrawn (it asked anew and its new plan was refused) is no leader any more:
    the next re-plan re-times its followers without their holds on it."""
    traffic = _traffic([[(-4, 0), (0, 0), (4, 0)], [(0, -5.5), (0, 0), (0, 3.2)]], [1, 2])
    (leader,) = {h.leader for hs in traffic.plan.holds.values() for h in hs}
    follower = "a1" if leader == "a0" else "a0"
    speeds = _on_plan(traffic, 1.0)
    traffic.withdraw(leader)
    assert traffic.replan(1.0, speeds, set(), {follower})
    fp = traffic.flight_plans[follower]
    assert set(traffic.flight_plans) == {follower} and fp.version == traffic.version and fp.holds == ()
    assert traffic.plan.holds[follower] == [] and leader not in traffic.plan.holds
    # and one that waits on no one late: the same
    traffic = _traffic([[(-4, 0), (0, 0), (4, 0)], [(0, -5.5), (0, 0), (0, 3.2)]], [1, 2])
    speeds = _on_plan(traffic, 1.0)
    traffic.withdraw(leader)
    assert traffic.replan(1.0, speeds, set(), set())
    assert traffic.flight_plans[follower].holds == ()


def test_a_re_plan_with_no_one_still_going_keeps_the_plan_in_force():
    traffic = _traffic([[(-4, 0), (0, 0), (4, 0)], [(0, -5.5), (0, 0), (0, 3.2)]], [1, 2])
    speeds = _on_plan(traffic, 1.0)
    plan, version = traffic.plan, traffic.version
    assert not traffic.replan(1.0, speeds, {"a0"}, {"a0"})  # the one asked for has arrived
    assert traffic.plan is plan and traffic.version == version and traffic.replans == 0


_DIGEST = """
import hashlib, sys
import numpy as np
from safetaxi.campaign.run import scenario_of
from safetaxi.core.planner import coordination_params, intersections_of, members_of
from safetaxi.core.traffic import Traffic
out = hashlib.sha256()
for seed in range(16):
    sc = scenario_of("intrail", seed, None)
    members = members_of(sc)
    for late in [m.id for m in members][:3]:
        tr = Traffic(members, intersections_of(sc), coordination_params(sc), dt=sc.dt, replan_tolerance_s=1.5,
                     replan_interval_s=2.0)
        for t in (4.0, 8.0):
            positions, speeds = {}, {}
            for a in tr.plan.agents:
                s_k, t_k = tr.plan.knots(a)
                s = float(np.interp(t - (4.0 if a == late else 0.0), t_k, s_k))
                positions[a] = tr.members[a].route.point_at(tr.offsets[a] + s)
                speeds[a] = 0.0 if a == late else float(tr.members[a].speed)
            tr.observe(t, positions, speeds, set())
            for a in tr.plan.agents:
                out.update(a.encode() + np.concatenate(tr.plan.knots(a)).tobytes())
print(out.hexdigest())
"""


def test_a_re_plan_does_not_depend_on_the_hash_seed():
    """The re-timed aircraft are timed in the plan's order: a set's order of ids changes with
    Python's hash seed (between the workers of a campaign's pool, a Ray cluster's nodes)."""
    import subprocess
    import sys

    from safetaxi.paths import program_env

    digests = {subprocess.run([sys.executable, "-c", _DIGEST], env={**program_env(), "PYTHONHASHSEED": str(seed)},
                              capture_output=True, text=True, check=True, timeout=300).stdout.strip()
               for seed in (1, 2, 3, 4)}
    assert len(digests) == 1, digests
