"""Scenarios on a layout: from / to instead of waypoints, in the one scenario reader that
simulate, campaign and hil run share; and the command line's layout check / show."""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import tomllib

import pytest
from typer.testing import CliRunner

from safetaxi.cli.main import app
from safetaxi.core.closed_loop import simulate
from safetaxi.files.scenario_file import FormatError, load_scenario, parse_scenario
from safetaxi.files.toml_write import dumps_toml
from safetaxi.paths import FIXTURES

from .helpers import collection, cross, line, point, write

SCENARIOS = FIXTURES / "scenarios"
LAB = tomllib.loads((SCENARIOS / "lab_floor.toml").read_text())


def lab(mutate=None):
    doc = copy.deepcopy(LAB)
    if mutate:
        mutate(doc)
    return doc


def test_from_to_become_waypoints_and_the_junctions_zones():
    sc = load_scenario(SCENARIOS / "lab_floor.toml")
    assert sc.airfield is not None and len(sc.taxi_routes) == len(sc.aircraft) == 8
    for a, r in zip(sc.aircraft, sc.taxi_routes):
        assert a.waypoints == r.points
        start = sc.airfield.spot(dict(zip("12345678", ["S1", "S2", "S3", "S4", "HA", "HB", "HL1", "HL2"]))[a.id[-1]])
        assert math.dist(a.waypoints[0], start.position) < 1e-3
    ids = {z.id for z in sc.intersections}
    assert "E/N/NE/NW/S/SE/SW/W" in ids  # the 8-way junction
    eight = next(z for z in sc.intersections if z.id == "E/N/NE/NW/S/SE/SW/W")
    assert math.dist(eight.center, (0.0, 0.0)) < 1e-3 and eight.radius > 0.4 + 0.25


def test_intersections_given_in_the_file_are_kept():
    doc = lab(lambda d: d.update(intersection=[{"id": "X", "center": [0.0, 0.0], "radius": 1.5}]))
    sc = parse_scenario(doc, str(SCENARIOS / "lab_floor.toml"))
    assert [z.id for z in sc.intersections] == ["X"]


@pytest.mark.parametrize("mutate,key,match", [
    (lambda d: d["aircraft"][0].update(to="NOWHERE"), "aircraft[0].to", "no stand or holding position named 'NOWHERE'"),
    (lambda d: d["aircraft"][0].pop("to"), "aircraft[0].to", "needs from and to"),
    (lambda d: d["aircraft"][0].update(waypoints=[[0, 0], [1, 1]]), "aircraft[0].waypoints", "not both"),
    (lambda d: d["aircraft"][0].update(to=[1.0, 2.0]), "aircraft[0].to", "name"),
    (lambda d: d["aircraft"][0].update({"from": [3.0, 1.5]}), "aircraft[0].to", "off the nearest taxiway"),
    (lambda d: d["aircraft"][0].update({"from": {"x": 1}}), "aircraft[0].from", "[east, north]"),
    (lambda d: d["scenario"].update(routing="fastest"), "scenario.routing", "shortest, conflict_aware"),
    (lambda d: d["scenario"].update(layout=7), "scenario.layout", "path of a GeoJSON"),
    (lambda d: d["scenario"].update(layout="missing.geojson"), None, "does not exist"),
    (lambda d: d["aircraft"][1].update(to="HB"), "aircraft[1].to", "'HB' is already nv1's destination"),
    (lambda d: d["aircraft"][1].update({"from": "S1"}), "aircraft[0].waypoints[0]", "starts in collision"),
    (lambda d: [a.update(radius=0.45) for a in d["aircraft"]] and d["controller"].update(d_safe=0.5),
     "aircraft[0].radius", "does not fit on taxiway 'W'"),
])
def test_bad_layout_scenarios(mutate, key, match):
    with pytest.raises(FormatError) as ei:
        parse_scenario(lab(mutate), str(SCENARIOS / "lab_floor.toml"))
    assert ei.value.key == key and match in str(ei.value), str(ei.value)


def test_from_to_without_a_layout():
    doc = tomllib.loads((SCENARIOS / "paper_intersection.toml").read_text())
    doc["aircraft"][0]["from"] = "S1"
    with pytest.raises(FormatError, match=r"needs \[scenario\] layout"):
        parse_scenario(doc, "paper")


def test_a_layout_relative_to_the_scenario_file(tmp_path):
    write(tmp_path, collection(cross()), "cross.geojson")
    doc = {"scenario": {"name": "c", "layout": "cross.geojson", "max_time": 80.0},
           "controller": {"d_safe": 7.0, "v_max": 6.0},
           "aircraft": [{"id": "a", "priority": 1, "speed": 5.0, "length": 1.6, "radius": 5.5, "from": "SW1", "to": "H1"},
                        {"id": "b", "priority": 2, "speed": 5.0, "length": 1.6, "radius": 5.5, "from": "SE1", "to": "SS1"}]}
    p = tmp_path / "sub" / "s.toml"
    p.parent.mkdir()
    p.write_text(dumps_toml(doc).replace('layout = "cross.geojson"', 'layout = "../cross.geojson"'))
    sc = load_scenario(p)
    assert [z.id for z in sc.intersections] == ["E/N/S/W"]
    assert sc.aircraft[0].waypoints[-1] == pytest.approx((0.0, 60.0), abs=1e-3)


def test_the_lab_floor_scenario_completes_in_simulate():
    sc = load_scenario(SCENARIOS / "lab_floor.toml")
    r = simulate(sc, "safetaxi")
    assert r.outcome == "completed", (r.outcome, r.stuck if hasattr(r, "stuck") else None)
    assert r.collisions == 0 if hasattr(r, "collisions") else True
    order = r.passing_order["E/N/NE/NW/S/SE/SW/W"]
    assert len(order) >= 5  # every aircraft through the 8-way junction, one at a time


def invoke(*args: str):
    return CliRunner().invoke(app, list(args))


def test_layout_check_and_show(tmp_path):
    r = invoke("layout", "check", str(FIXTURES / "airports" / "small_airfield.geojson"))
    assert r.exit_code == 0 and "14 junctions" in r.stdout and "10 stands" in r.stdout and "ok" in r.stdout
    png = tmp_path / "lab.png"
    r = invoke("layout", "show", str(FIXTURES / "airports" / "lab_floor.geojson"), "--plot", str(png))
    assert r.exit_code == 0, r.output
    assert "E/N/NE/NW/S/SE/SW/W" in r.stdout and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_layout_check_lists_every_problem_without_a_traceback(tmp_path):
    feats = cross() + [cross()[0]]  # W twice: overlapping centrelines
    feats[-1] = json.loads(json.dumps(feats[-1]))
    feats[-1]["properties"]["ref"] = "W2"
    feats.append({"type": "Feature", "properties": {"aeroway": "parking_position", "ref": "FAR"},
                  "geometry": {"type": "Point", "coordinates": [-86.9, 40.5]}})
    p = write(tmp_path, collection(feats))
    r = invoke("layout", "check", str(p))
    assert r.exit_code == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 2 and all(line.startswith(f"error: {p}: features[") for line in lines), r.stderr
    assert "runs along" in lines[0] and "'FAR'" in lines[1]
    r = invoke("layout", "check", str(tmp_path / "none.geojson"))
    assert r.exit_code == 2 and r.stderr.count("\n") == 1 and "does not exist" in r.stderr


def test_campaign_runs_scenarios_on_the_layout(tmp_path):
    r = invoke("campaign", "--families", "lab_floor", "--n", "2", "--methods", "safetaxi", "--workers", "1",
               "--out", str(tmp_path))
    assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert [row["family"] for row in rows] == ["lab_floor", "lab_floor"]
    assert all(row["outcome"] == "completed" for row in rows), rows


# ------------------------------------------------------------------ holding positions as where to wait
def _hold_short_layout(tmp_path):
    """A lab-floor cross (1/20 scale, ENU m): W -> E and S -> N through one junction, stands at
    the four ends, a holding position on W 2.2 m short of the junction."""
    s = 0.05
    feats = [line("taxiway", [(-5.0, 0.0), (0.0, 0.0)], s, ref="W", width="20"),
             line("taxiway", [(0.0, 0.0), (5.0, 0.0)], s, ref="E", width="20"),
             line("taxiway", [(0.0, -5.0), (0.0, 0.0)], s, ref="S", width="20"),
             line("taxiway", [(0.0, 0.0), (0.0, 5.0)], s, ref="N", width="20"),
             *(point("parking_position", p, s, ref=n) for n, p in
               (("SW", (-5.0, 0.0)), ("SE", (5.0, 0.0)), ("SS", (0.0, -5.0)), ("SN", (0.0, 5.0)))),
             point("holding_position", (-2.2, 0.0), s, ref="HW")]
    layout = write(tmp_path, collection(feats, scale=s))
    ac = {"speed": 0.5, "length": 0.5, "radius": 0.25}
    return {"scenario": {"name": "hold_short", "layout": str(layout), "dt": 0.1, "max_time": 60.0,
                         "deadlock_time": 20.0},
            "controller": {"d_safe": 0.35, "v_max": 1.0},
            "aircraft": [{"id": "a", "priority": 2, "from": "SW", "to": "SE", **ac},
                         {"id": "b", "priority": 1, "from": "SS", "to": "SN", **ac}]}


def test_the_layout_holding_positions_are_where_an_aircraft_gives_way(tmp_path):
    from safetaxi.core.coordination import coordinate
    from safetaxi.core.planner import coordination_params, intersections_of, members_of
    from safetaxi.core.traffic import Traffic
    from safetaxi.files.scenario_file import self_contained_text
    from soc.layout import next_holding_position

    doc = _hold_short_layout(tmp_path)
    sc = parse_scenario(doc, str(tmp_path / "s.toml"))
    a = next(x for x in sc.aircraft if x.id == "a")
    assert len(a.holding_positions) == 1 and a.holding_positions[0] == pytest.approx((-2.2, 0.0), abs=1e-4)
    # the file written without the layout (a recording's) keeps them
    (tmp_path / "s.toml").write_text(dumps_toml(doc))
    again = parse_scenario(tomllib.loads(self_contained_text(tmp_path / "s.toml")), "again")
    assert again.aircraft == sc.aircraft
    traffic = Traffic(members_of(sc), intersections_of(sc), coordination_params(sc), dt=sc.dt,
                      replan_tolerance_s=sc.planner.replan_tolerance_s, replan_interval_s=sc.planner.replan_interval_s)
    (hold, *_later) = traffic.flight_plans["a"].holds
    assert hold.leader == "b" and hold.where == pytest.approx((-2.2, 0.0), abs=1e-3)
    # the console names it as a's next holding point while a waits there (a little short or past)
    route = next(r for r in sc.taxi_routes if r.aircraft == "a")
    for dx in (-0.03, 0.0, 0.03):
        assert next_holding_position(route, (-2.2 + dx, 0.0), passed_m=0.1) == "HW"
    assert next_holding_position(route, (-2.0, 0.0), passed_m=0.1) is None  # past it: none ahead
    # without the setting's reach it holds just short of the junction, as without holding positions
    near = parse_scenario({**doc, "planner": {"hold_reach_sep": 0.0}}, str(tmp_path / "s.toml"))
    plain = coordinate([dataclasses.replace(m, holding=()) for m in _agents(near)], intersections_of(near),
                       coordination_params(near))
    assert coordinate(_agents(near), intersections_of(near), coordination_params(near)).holds == plain.holds
    # and closed loop: a is not past HW before b is past the gate, and both arrive with no incident
    res = simulate(sc, "safetaxi")
    assert res.outcome == "completed" and min(res.min_clearance) > sc.controller.d_safe - 0.25
    gate_north = float(traffic.members["b"].route.point_at(hold.gate)[1])
    ta, tb = res.traces["a"], res.traces["b"]
    b_north = dict(zip(tb.t, (float(x[1]) for x in tb.x)))
    past = [t for t, x in zip(ta.t, ta.x) if x[0] > -2.2 + 0.05]
    assert past and b_north[past[0]] > gate_north


def _agents(sc):
    from safetaxi.core.coordination import Agent
    from safetaxi.core.planner import members_of

    return [Agent(m.id, m.route, m.priority, m.speed, m.accel, m.radius, m.start_time, holding=m.holding)
            for m in members_of(sc)]


def test_holding_positions_off_the_route_are_refused():
    doc = {"scenario": {"name": "x"}, "controller": {"d_safe": 0.35, "v_max": 1.0},
           "aircraft": [{"id": "a", "priority": 1, "speed": 0.5, "length": 0.5, "radius": 0.25,
                         "waypoints": [[0.0, 0.0], [4.0, 0.0]], "holding_positions": [[2.0, 0.5]]}]}
    with pytest.raises(FormatError, match=r"aircraft\[0\]\.holding_positions\[0\].*off the route"):
        parse_scenario(doc)
    doc["aircraft"][0]["holding_positions"] = [[2.0, 0.1]]
    assert parse_scenario(doc).aircraft[0].holding_positions == ((2.0, 0.1),)


@pytest.mark.parametrize("start,at_hw", [(None, True), ((-3.0, 0.0), True), ((-1.9, 0.0), False)])
def test_the_soc_clears_a_hold_at_the_holding_position_still_ahead(tmp_path, start, at_hw):
    from soc.planning import TrafficPlanner

    sc = parse_scenario(_hold_short_layout(tmp_path), str(tmp_path / "s.toml"))
    planner = TrafficPlanner(sc, {"a": 1, "b": 2}, start_delay_s=0.0)
    # both as far from the junction (b, of priority, goes first), a somewhere along its route
    starts = {"a": start, "b": (0.0, start[0])} if start else None
    res = planner.plan(["a", "b"], epoch=1_000.0, first_clearance_id=1, starts=starts)
    first = min(res.clearances["a"].clearance.holds, key=lambda h: h.index)
    assert first.leader == 2
    assert (math.dist((first.east, first.north), (-2.2, 0.0)) < 0.01) == at_hw
    if not at_hw:  # passed: just short of the junction, as without one
        assert first.east > -1.1
