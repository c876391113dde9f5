"""The SOC's planner is the core's traffic: its clearances carry the traffic's flight plans
(timing, slots, holds); a later batch goes after the cleared aircraft; alerts (off-route,
off-slot, lost link, failsafe)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from safetaxi.core.planner import coordination_params, intersections_of, members_of
from safetaxi.core.traffic import Traffic
from safetaxi.wire.mavlink.clearance import ClearanceCodec, MapBounds
from safetaxi.wire.mavlink.flight_plan import time_at
from companion.taxi import clearance_reference
from soc.config import FormatError, load_config
from soc.layout import load_map
from soc.planning import Monitor, TrafficPlanner

from .helpers import AIRCRAFT, GEO, ROOT, load, write_config

SCEN = ROOT / "fixtures" / "scenarios" / "paper_intersection.toml"
AIRPORT = ROOT / "fixtures" / "airports" / "paper_intersection.toml"
EPOCH = 1_700_000_000.0


@pytest.mark.parametrize("kind,path", [("scenario", SCEN), ("airport", AIRPORT)])
def test_paper_clearances_carry_the_core_traffic_plan(kind, path):
    m = load_map(kind, path)
    planner = TrafficPlanner(m.scenario, AIRCRAFT, start_delay_s=5.0)
    res = planner.plan(list(AIRCRAFT), epoch=EPOCH, first_clearance_id=7)
    # the core, called directly on the same batch (each route's own start time counts from the batch's start)
    sc = dataclasses.replace(m.scenario, aircraft=tuple(dataclasses.replace(a, start_time=5.0 + a.start_time)
                                                        for a in m.scenario.aircraft))
    core = Traffic(members_of(sc), intersections_of(sc), coordination_params(sc), dt=sc.dt,
                   replan_tolerance_s=1.5, replan_interval_s=2.0)
    assert res.schedules[0].order == core.passing_order()["X1"] == ["nv2", "nv1", "nv3", "nv4"]
    assert len(res.schedules[0].conflict_edges) == 6  # every pair meets in X1, as in the paper's Fig. 3
    assert ("nv2", "nv1") in res.schedules[0].priority_edges
    codec = ClearanceCodec(GEO, m.bounds)
    for a, pc in res.clearances.items():
        c, fp = pc.clearance, core.flight_plans[a]
        assert c.aircraft_id == AIRCRAFT[a] and c.epoch == EPOCH and c.amends is None
        # its holds: the traffic's, each with the system id of the aircraft it waits for
        assert [(h.index, h.leader) for h in c.holds] == [(h.index, AIRCRAFT[h.leader]) for h in fp.holds]
        for h, ph in zip(c.holds, fp.holds):
            assert (h.east, h.north) == pytest.approx(ph.where, abs=1e-3) and h.t == pytest.approx(ph.t_plan, abs=0.01)
        # one slot, the reference's times at the zone's entry and exit; waypoints timed by it
        (slot,) = c.slots
        cin, cout = pc.route.zone_crossing(np.zeros(2), 1.5)
        assert (slot.t_in, slot.t_out) == pytest.approx((time_at(fp.reference, cin), time_at(fp.reference, cout)), abs=2e-3)
        spec = next(s for s in m.scenario.aircraft if s.id == a)
        assert (c.waypoints[0].east, c.waypoints[0].north) == spec.waypoints[0]
        assert c.waypoints[0].t == pytest.approx(5.0 + spec.start_time)
        for w in c.waypoints[1:-1]:
            assert w.t == pytest.approx(time_at(fp.reference, pc.route.project(np.array([w.east, w.north]))), abs=0.02)
        ts = [w.t for w in c.waypoints]
        assert all(b > a_ for a_, b in zip(ts, ts[1:]))
        # it encodes; the companion's reference from it reaches each hold no earlier than planned
        decoded = codec.decode(codec.encode(c, now=EPOCH))
        pr = clearance_reference(decoded, length=0.5, phi_max=m.scenario.controller.phi_max, speed=0.5,
                                 accel=0.5, dt=0.1)
        assert [h.index for h in pr.holds] == [h.index for h in c.holds]
        for h in pr.holds:
            assert time_at(pr.reference, h.s) >= h.t_plan - 0.05  # a knot: on time, to a sample


def test_a_later_batch_goes_after_the_aircraft_already_cleared():
    m = load_map("scenario", SCEN)
    planner = TrafficPlanner(m.scenario, AIRCRAFT, start_delay_s=5.0)
    first = planner.plan(["nv1"], epoch=EPOCH, first_clearance_id=1)
    assert first.clearances["nv1"].clearance.holds == ()
    # nv3 asks 0.5 s later: it waits for nv1 where their routes meet, nv1 goes on as cleared
    second = planner.plan(["nv3"], epoch=EPOCH + 0.5, first_clearance_id=2)
    c3 = second.clearances["nv3"].clearance
    assert c3.holds and {h.leader for h in c3.holds} == {AIRCRAFT["nv1"]}
    assert planner.traffic.flight_plans["nv1"].holds == ()
    assert planner.traffic.version == 2  # nv1's clearance is to be amended (re-timed), not re-ordered
    assert planner.clearance("nv1", 3, EPOCH + 0.5, amends=1).clearance.amends == 1


@dataclasses.dataclass
class Track:
    id: str
    position: tuple | None
    state: int | None
    last_seen: float | None
    critical_text: str = ""


def test_monitor_alerts():
    m = load_map("scenario", SCEN)
    planner = TrafficPlanner(m.scenario, AIRCRAFT, start_delay_s=5.0)
    res = planner.plan(list(AIRCRAFT), epoch=EPOCH, first_clearance_id=1)
    assert res.clearances["nv3"].slot_unix(0)[0] > EPOCH + 10.0  # nv3 is planned in X1 well after t = 1 s
    mon = Monitor(m.scenario, route_tolerance_m=0.5, slot_tolerance_s=2.0, link_timeout_s=3.0)
    on_route = Track("nv1", (-3.0, 0.1), 3, 100.0)
    off_route = Track("nv2", (1.0, -3.0), 3, 100.0)  # nv2's route is the x = 0 line
    in_zone_early = Track("nv3", (1.0, 0.0), 3, 100.0)  # in X1 at t = 1 s, long before its slot
    silent = Track("nv4", (0.0, 4.9), 1, 90.0)
    tracks = [on_route, off_route, in_zone_early, silent]
    raised, cleared = mon.evaluate(tracks, res.clearances, EPOCH + 1.0, 100.0)
    keys = {a.key for a in raised}
    assert ("off_route", "nv2") in keys and ("off_slot", "nv3") in keys and ("lost_link", "nv4") in keys
    assert not any(a.aircraft == "nv1" for a in raised) and not cleared
    # edge-triggered: the same conditions raise nothing new
    assert mon.evaluate(tracks, res.clearances, EPOCH + 1.0, 100.0) == ([], [])
    # failsafe; the others clear
    off_route.position, in_zone_early.position, silent.last_seen = (0.0, -3.0), (4.0, 0.0), 100.0
    on_route.state = 6
    raised, cleared = mon.evaluate(tracks, res.clearances, EPOCH + 1.0, 100.0)
    assert [a.key for a in raised] == [("failsafe", "nv1")]
    assert {a.key for a in cleared} == {("off_route", "nv2"), ("off_slot", "nv3"), ("lost_link", "nv4")}


def test_config_errors(tmp_path):
    cfg = load(tmp_path)
    assert cfg.system_id == 250 and len(cfg.aircraft) == 4 and cfg.aircraft[0].key
    assert cfg.database == tmp_path / "audit.sqlite" and cfg.endpoint.port == 0
    p = write_config(tmp_path, map_line=f'airport = "{AIRPORT}"')
    assert load_config(p).map.kind == "airport"
    text = p.read_text()
    bad = tmp_path / "bad.toml"
    for broken, key in [(text.replace('endpoint = "udpin://127.0.0.1:0"', 'endpoint = "udpout://127.0.0.1:9"'), "mavlink.endpoint"),
                        (text.replace("update_hz = 10.0", "update_hz = 2.0"), "web.update_hz"),
                        (text.replace('key_file = "nv2.key"', 'key_file = "none.key"'), "aircraft[1].key_file"),
                        (text + "\n[bogus]\nx = 1\n", "bogus"),
                        (text.replace("system_id = 3\n", "system_id = 2\n"), "aircraft[2].system_id")]:
        bad.write_text(broken)
        with pytest.raises(FormatError) as exc:
            load_config(bad)
        assert exc.value.key == key and str(bad) in str(exc.value)


def test_airport_layout_is_drawn_and_bounded():
    m = load_map("airport", AIRPORT)
    j = m.to_json()
    assert len(j["taxiways"]) == 8 and len(j["holding_points"]) == 4 and j["bounds"] == [-8.0, 8.0, -8.0, 8.0]
    assert set(j["routes"]) == set(AIRCRAFT) and len(j["obstacles"]) == 2
    assert isinstance(m.bounds, MapBounds)


def test_rest_of_route_from_where_the_aircraft_stands():
    """An aircraft that asks again mid-route (e.g. its companion restarted) is planned from its
    point on the route: before the intersection it gets a slot, past it none."""
    m = load_map("scenario", SCEN)
    planner = TrafficPlanner(m.scenario, AIRCRAFT, start_delay_s=2.0)
    goal = m.scenario.aircraft[1].waypoints[-1]  # nv2: north, then out to the north-west
    past = planner.plan(["nv2"], epoch=EPOCH, first_clearance_id=1, starts={"nv2": (-1.2, 1.25)})
    c = past.clearances["nv2"].clearance
    first = np.array([c.waypoints[0].east, c.waypoints[0].north])
    assert np.linalg.norm(first - np.array([-1.225, 1.225])) < 0.05  # its projection on the exit arm
    assert (c.waypoints[-1].east, c.waypoints[-1].north) == pytest.approx(goal)
    assert c.slots == () and c.waypoints[0].t == pytest.approx(2.0)
    before = planner.plan(["nv2"], epoch=EPOCH, first_clearance_id=2, starts={"nv2": (0.1, -3.0)})
    cb = before.clearances["nv2"].clearance
    assert len(cb.slots) == 1 and cb.waypoints[0].north == pytest.approx(-3.0, abs=0.01)
    with pytest.raises(ValueError, match="at its goal"):
        planner.plan(["nv2"], epoch=EPOCH, first_clearance_id=3, starts={"nv2": goal})


def test_an_aircraft_forgotten_after_a_restart_is_planned_again_from_where_it_stands():
    """A companion restarted mid-route: its clearance ended (forgotten), then it asks again."""
    m = load_map("scenario", SCEN)
    planner = TrafficPlanner(m.scenario, AIRCRAFT, start_delay_s=2.0)
    planner.plan(list(AIRCRAFT), epoch=EPOCH, first_clearance_id=1)
    planner.forget("nv2")
    again = planner.plan(["nv2"], epoch=EPOCH + 12.0, first_clearance_id=5, starts={"nv2": (-1.2, 1.25)})
    c = again.clearances["nv2"].clearance
    assert c.epoch == EPOCH + 12.0 and c.waypoints[0].t == pytest.approx(2.0)
    assert "nv2" in planner.traffic.flight_plans and "nv2" not in planner.done


def test_an_amendment_timed_from_the_traffic_epoch_encodes_however_late_it_goes_up():
    """A plan made while an aircraft is inside a zone, uploaded seconds later: no time before
    the epoch, the zone it is in starts at 0, and it still encodes at the upload time."""
    m = load_map("scenario", SCEN)
    planner = TrafficPlanner(m.scenario, AIRCRAFT, start_delay_s=0.0)
    planner.plan(["nv2"], epoch=EPOCH, first_clearance_id=1)
    route = planner.traffic.members["nv2"].route
    cin, cout = route.zone_crossing(np.zeros(2), 1.5)
    fp = planner.traffic.flight_plans["nv2"]
    t_mid = time_at(fp.reference, (cin + cout) / 2)
    speed = float(m.scenario.aircraft[1].speed)
    planner.observe(EPOCH + t_mid, {"nv2": route.point_at((cin + cout) / 2)}, {"nv2": speed}, set())
    assert planner.traffic.replan(t_mid, {"nv2": speed}, planner.done)
    c = planner.clearance("nv2", 2, planner.base, amends=1).clearance
    (slot,) = c.slots
    assert slot.t_in == pytest.approx(t_mid, abs=0.02) and slot.t_out > slot.t_in
    assert all(w.t >= t_mid - 0.02 for w in c.waypoints)
    codec = ClearanceCodec(GEO, m.bounds)
    assert codec.decode(codec.encode(c, now=EPOCH + t_mid + 0.5)).slots == c.slots
    # timed from a later epoch, the zone it is inside is occupied from time 0
    later = planner.clearance("nv2", 3, EPOCH + t_mid + 0.3, amends=1).clearance
    assert later.slots[0].t_in == 0.0 and later.slots[0].t_out == pytest.approx(slot.t_out - t_mid - 0.3, abs=2e-3)
    codec.encode(later, now=EPOCH + t_mid + 0.3)


def test_an_aircraft_behind_its_plan_is_re_planned_and_the_update_says_how_late():
    m = load_map("scenario", SCEN)
    planner = TrafficPlanner(m.scenario, AIRCRAFT, start_delay_s=0.0)
    res = planner.plan(["nv1", "nv3"], epoch=EPOCH, first_clearance_id=1)
    for a, pc in res.clearances.items():
        planner.traffic.take(a, pc.version)
    start = {a: m.scenario.aircraft[k].waypoints[0] for k, a in ((0, "nv1"), (2, "nv3"))}
    # 4 s in, nv1 still stands at its start (a cart in the way), nv3 as planned
    s3, v3, _a3 = planner.traffic.flight_plans["nv3"].reference.progress(4.0)
    pos = {"nv1": start["nv1"], "nv3": planner.traffic.members["nv3"].route.point_at(s3)}
    up = planner.observe(EPOCH + 4.0, pos, {"nv1": 0.0, "nv3": v3}, set())
    assert up.replanned and up.lateness["nv1"] > m.scenario.planner.replan_tolerance_s
    assert abs(up.lateness["nv3"]) < 0.5
    assert planner.traffic.version == 2
    # on time again under the new plan: no re-plan
    assert not planner.observe(EPOCH + 4.1, pos, {"nv1": 0.0, "nv3": 0.0}, set()).replanned
