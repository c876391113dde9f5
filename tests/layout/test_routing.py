"""The taxiway graph and routing: one-way pieces, junction zones, routes from a stand or from
where an aircraft stands, conflict-aware routes that avoid head-on use of a piece."""
from __future__ import annotations

import math

import numpy as np
import pytest

from safetaxi.core.airfield import HOLDING, STAND, Airfield, Spot, Way
from safetaxi.core.taxi_routing import NoRoute, RouteRequest, find_route, plan_routes
from safetaxi.core.taxiway_graph import TaxiwayGraph


def way(ref, pts, oneway=0, width=1.0):
    return Way("taxiway", ref, tuple(pts), width, oneway, 0)


def spot(kind, ref, p):
    return Spot(kind, ref, p, 0)


def ladder(oneway_top: int = 0) -> Airfield:
    """Two parallel taxiways (T on top, B below) joined by rungs at both ends and the middle;
    stands at the left ends, holding positions at the right ends."""
    ways = (way("T", [(0, 10), (20, 10), (40, 10)], oneway_top), way("B", [(0, 0), (20, 0), (40, 0)]),
            way("R1", [(0, 0), (0, 10)]), way("R2", [(20, 0), (20, 10)]), way("R3", [(40, 0), (40, 10)]),
            way("ST", [(-5, 10), (0, 10)]), way("SB", [(-5, 0), (0, 0)]),
            way("HT", [(40, 10), (45, 10)]), way("HB", [(40, 0), (45, 0)]))
    spots = (spot(STAND, "S1", (-5, 10)), spot(STAND, "S2", (-5, 0)),
             spot(HOLDING, "H1", (45, 10)), spot(HOLDING, "H2", (45, 0)), spot(HOLDING, "MID", (30, 10)))
    return Airfield("ladder", ways, spots)


def test_shortest_route_and_its_holding_positions():
    g = TaxiwayGraph(ladder())
    r = find_route(g, RouteRequest("a", "S1", "H1"))
    assert r.points[0] == pytest.approx((-5, 10)) and r.points[-1] == pytest.approx((45, 10))
    assert r.length == pytest.approx(50.0) and r.taxiways == ("ST", "T", "HT")
    assert [h for h, _ in r.holding_positions] == ["MID", "H1"]
    assert r.holding_positions[0][1] == pytest.approx(35.0)


def test_one_way_pieces_are_used_in_their_direction_only():
    g = TaxiwayGraph(ladder(oneway_top=-1))  # T only from east to west
    r = find_route(g, RouteRequest("a", "S1", "H1"))
    assert "B" in r.taxiways  # down the first rung, along B, up the last
    assert r.length == pytest.approx(70.0)
    back = find_route(g, RouteRequest("b", "H1", "S1"))
    assert back.taxiways == ("HT", "T", "ST")


def test_no_route_is_a_clear_error():
    af = Airfield("x", (way("A", [(0, 0), (10, 0)], oneway=1),), (spot(STAND, "P", (0, 0)), spot(HOLDING, "Q", (10, 0))))
    g = TaxiwayGraph(af)
    with pytest.raises(NoRoute, match="no route from 'Q' to 'P'"):
        find_route(g, RouteRequest("a", "Q", "P"))
    with pytest.raises(NoRoute, match="no stand or holding position named 'Z'"):
        find_route(g, RouteRequest("a", "P", "Z"))
    with pytest.raises(NoRoute, match="off the nearest taxiway"):
        find_route(g, RouteRequest("a", (5.0, 3.0), "Q"))


def test_a_route_from_where_the_aircraft_stands():
    g = TaxiwayGraph(ladder())
    r = find_route(g, RouteRequest("a", (12.0, 0.3), "H1"))
    assert r.points[0] == pytest.approx((12.0, 0.3))
    assert r.points[1] == pytest.approx((12.0, 0.0))  # onto the centreline first
    assert r.length == pytest.approx(0.3 + 8.0 + 10.0 + 20.0 + 5.0)


def test_conflict_aware_routes_avoid_head_on_use():
    g = TaxiwayGraph(ladder())
    reqs = [RouteRequest("a", "S1", "H1", 1), RouteRequest("b", "H1", "S1", 2)]
    shortest = plan_routes(g, reqs, "shortest")
    assert "T" in shortest["a"].taxiways and "T" in shortest["b"].taxiways  # head-on on T
    aware = plan_routes(g, reqs, "conflict_aware")
    assert "T" in aware["a"].taxiways and "B" in aware["b"].taxiways and "T" not in aware["b"].taxiways
    assert aware["b"].length > shortest["b"].length


def test_junction_load_is_balanced():
    g = TaxiwayGraph(ladder())
    reqs = [RouteRequest(f"a{i}", (2.0 + i, 10.0), "H2") for i in range(3)]
    aware = plan_routes(g, reqs, "conflict_aware")
    rungs = {next(t for t in r.taxiways if t.startswith("R")) for r in aware.values()}
    assert len(rungs) >= 2  # not every aircraft through the same rung and junctions


def test_junction_zones_are_sized_by_width_aircraft_and_angle():
    g = TaxiwayGraph(ladder())
    j = next(n for n in g.junctions if np.allclose(g.pos[n], (20, 10)))
    assert g.junction_name[j] == "R2/T"
    r = g.zone_radius(j, aircraft_radius=0.3, separation=0.9)
    assert r == pytest.approx(0.5 + 0.3)  # 90 degree arms: the width governs
    narrow = TaxiwayGraph(Airfield("v", (way("A", [(-10, 0), (0, 0), (10, 0)]), way("B", [(0, 0), (10, 1)])),
                                   (spot(STAND, "P", (-10, 0)), spot(STAND, "Q", (10, 0)), spot(STAND, "R", (10, 1)))))
    n = narrow.junctions[0]
    theta = math.atan2(1, 10)
    assert narrow.zone_radius(n, 0.3, 0.5) == pytest.approx(0.5 / (2 * math.sin(theta / 2)))
    assert narrow.zone_radius(n, 0.3, 50.0) <= 0.9 * math.hypot(10, 1)  # never beyond the shortest arm


def test_a_loop_taxiway_and_two_pieces_between_the_same_nodes():
    af = Airfield("loop", (way("O", [(0, 0), (10, 0), (10, 10), (0, 10), (0, 0)]), way("P", [(0, 0), (10, 0)])),
                  (spot(STAND, "S", (10, 10)), spot(STAND, "T", (5, 0))))
    with pytest.raises(ValueError):  # O and P overlap between (0, 0) and (10, 0)
        TaxiwayGraph(af)
    af = Airfield("loop", (way("O", [(0, 0), (10, 0), (10, 10), (0, 10), (0, 0)]), way("P", [(0, 0), (5, -5), (10, 0)])),
                  (spot(STAND, "S", (10, 10)), spot(STAND, "T", (5, -5))))
    g = TaxiwayGraph(af)
    r = find_route(g, RouteRequest("a", "T", "S"))
    assert r.points[0] == pytest.approx((5, -5)) and r.points[-1] == pytest.approx((10, 10))
