"""The SOC on a scenario on a layout: the map carries the layout (to draw), the cleared routes
and their holding points; the planner plans the routes found; the stop-bar and
conflicting-clearance alerts."""
from __future__ import annotations

import dataclasses

import numpy as np

from safetaxi.paths import FIXTURES
from soc.layout import load_map, next_holding_position
from soc.planning import Monitor, TrafficPlanner

LAB = FIXTURES / "scenarios" / "lab_floor.toml"
AIRCRAFT = {f"nv{i}": i for i in range(1, 9)}
EPOCH = 1_700_000_000.0


@dataclasses.dataclass
class Track:
    id: str
    position: tuple | None
    state: int | None
    last_seen: float | None
    critical_text: str = ""


def test_the_map_of_a_scenario_on_a_layout():
    m = load_map("scenario", LAB)
    j = m.to_json()
    assert {s["id"] for s in j["stands"]} == {"S1", "S2", "S3", "S4"}
    assert {h["id"] for h in j["holding_points"]} == {"HA", "HB", "HL1", "HL2"}
    assert [r["id"] for r in j["runways"]] == ["09/27"] and len(j["aprons"]) == 1
    assert {t["id"] for t in j["taxiways"]} >= {"W", "E", "N", "S", "NE", "NW", "SE", "SW", "L"}
    assert j["scale"] == 0.05
    b = m.bounds  # everything drawn lies inside the map box
    for p in [q for t in j["taxiways"] + j["runways"] for q in t["points"]]:
        assert b.contains(*p)
    # the next holding point ahead of where an aircraft is on its route
    routes = {r.aircraft: r for r in m.scenario.taxi_routes}
    assert routes["nv1"].taxiways == ("W", "NE") and routes["nv1"].holding_positions[-1][0] == "HB"
    assert next_holding_position(routes["nv1"], (-3.0, 0.0)) == "HB"
    assert next_holding_position(routes["nv5"], (-4.0, 4.0)) is None  # nv5 starts at HA: none ahead
    assert next_holding_position(routes["nv3"], (0.0, -5.5)) == "HL1"


def test_the_planner_clears_the_routes_found():
    m = load_map("scenario", LAB)
    res = TrafficPlanner(m.scenario, AIRCRAFT, start_delay_s=5.0).plan(list(AIRCRAFT), epoch=EPOCH,
                                                                        first_clearance_id=1)
    assert set(res.clearances) == set(AIRCRAFT)
    for a in m.scenario.aircraft:
        route = res.clearances[a.id].route
        assert np.allclose(route.points[-1], a.waypoints[-1], atol=1e-6)


def test_stop_bar_and_conflicting_clearance_alerts():
    m = load_map("scenario", LAB)
    res = TrafficPlanner(m.scenario, AIRCRAFT, start_delay_s=5.0).plan(list(AIRCRAFT), epoch=EPOCH,
                                                                        first_clearance_id=1)
    mon = Monitor(m.scenario, route_tolerance_m=0.5, slot_tolerance_s=1e6, link_timeout_s=3.0)
    at_bar = Track("nv2", (-3.9, 3.9), 3, 100.0)  # short of HA (-4, 4): fine
    raised, _ = mon.evaluate([at_bar], {"nv2": res.clearances["nv2"]}, EPOCH, 100.0)
    assert not [a for a in raised if a.kind == "stop_bar"]
    at_bar.position = (-4.6, 4.6)  # 0.85 m past HA along NW
    raised, _ = mon.evaluate([at_bar], {"nv2": res.clearances["nv2"]}, EPOCH, 100.0)
    bar = [a for a in raised if a.kind == "stop_bar"]
    assert len(bar) == 1 and bar[0].details["holding_position"] == "HA" and 0.8 < bar[0].details["past_m"] < 0.9
    # nv1 amended to stop where nv2 stops: both get a conflicting-clearance alert
    both = {"nv1": dataclasses.replace(res.clearances["nv1"], route=res.clearances["nv2"].route),
            "nv2": res.clearances["nv2"]}
    raised, _ = mon.evaluate([], both, EPOCH, 100.0)
    assert {(a.kind, a.aircraft) for a in raised} == {("conflicting_clearance", "nv1"),
                                                       ("conflicting_clearance", "nv2")}
    raised, cleared = mon.evaluate([], {k: v for k, v in res.clearances.items()}, EPOCH, 100.0)
    assert {a.kind for a in cleared} >= {"conflicting_clearance"}
