"""Stands mapped as a way (OpenStreetMap ``aeroway=parking_position`` on a LineString): the line
is the stand's lead-in, drawn from a taxiway to where the nose wheel stops; the stand is its last
position and routes to and from it run along the line."""
from __future__ import annotations

import numpy as np
import pytest

from safetaxi.core.airfield import STAND
from safetaxi.core.taxi_routing import RouteRequest, find_route
from safetaxi.core.taxiway_graph import TaxiwayGraph
from safetaxi.files.airport_geojson import LayoutFileError, parse_layout

from .helpers import collection, line, point

#: a lead-in with a bend: off taxiway A at (40, 0), north, then north-east to the stop end
LEAD_IN = [(40.0, 0.0), (40.0, 20.0), (50.0, 30.0)]


def apron(lead_in=LEAD_IN, **tags) -> list[dict]:
    """Taxiway A along east from a holding position to a point stand; stand L2 as a way."""
    return [
        line("taxiway", [(0.0, 0.0), (40.0, 0.0), (100.0, 0.0)], ref="A", width="15"),
        point("holding_position", (0.0, 0.0), ref="H1"),
        point("parking_position", (100.0, 0.0), ref="P1"),
        line("parking_position", lead_in, ref="L2", **tags),
    ]


def load(feats):
    return parse_layout(collection(feats), "t.geojson").airfield


def off_polyline(p, pts) -> float:
    """Distance (m) of ``p`` from the polyline ``pts``."""
    a, b = np.asarray(pts[:-1], float), np.asarray(pts[1:], float)
    d = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * d - p, axis=1)))


def test_a_stand_way_is_a_stand_at_its_last_position_and_a_line_of_the_graph():
    af = load(apron())
    s = af.spot("L2")
    assert s.kind == STAND and s.position == pytest.approx(LEAD_IN[-1], abs=1e-3)
    lead = [w for w in af.ways if w.kind == STAND]
    assert len(lead) == 1 and np.allclose(lead[0].points, LEAD_IN, atol=1e-3)
    assert lead[0].width == pytest.approx(10.0)  # a taxilane's, without a width tag
    g = TaxiwayGraph(af)
    assert len(g.junctions) == 1  # where the lead-in leaves A
    assert g.pos[g.spot_node["L2"]] == pytest.approx(LEAD_IN[-1], abs=1e-3)


@pytest.mark.parametrize("start,goal", [("H1", "L2"), ("L2", "H1"), ("P1", "L2"), ((70.0, 0.5), "L2")])
def test_routes_to_and_from_the_stand_follow_its_lead_in(start, goal):
    g = TaxiwayGraph(load(apron()))
    r = find_route(g, RouteRequest("a", start, goal))
    pts = np.asarray(r.points, float)
    stop = np.asarray(LEAD_IN[-1])
    end = pts[-1] if goal == "L2" else pts[0]
    assert np.linalg.norm(end - stop) < 1e-3  # the route ends (or starts) at the stop end
    # every corner of the lead-in is on the route, and the route's piece off A lies on the lead-in
    for c in LEAD_IN:
        assert np.min(np.linalg.norm(pts - np.asarray(c), axis=1)) < 1e-3, c
    taxied = pts[1:] if isinstance(start, tuple) else pts  # from where it stands: onto A first
    off_a = taxied[taxied[:, 1] > 1e-3]
    assert len(off_a) >= 2 and all(off_polyline(p, LEAD_IN) < 1e-3 for p in off_a)
    assert (r.taxiways[-1] if goal == "L2" else r.taxiways[0]) == "L2"  # the lead-in is named after its stand
    length_on_lead_in = 20.0 + float(np.hypot(10.0, 10.0))
    on_a = {"H1": 40.0, "P1": 60.0}.get(start if goal == "L2" else goal, 30.0 + 0.5)
    assert r.length == pytest.approx(length_on_lead_in + on_a, abs=1e-2)


def test_a_one_way_lead_in_is_entered_only():
    g = TaxiwayGraph(load(apron(oneway="yes")))
    assert find_route(g, RouteRequest("a", "H1", "L2")).length > 0
    from safetaxi.core.taxi_routing import NoRoute
    with pytest.raises(NoRoute, match="no route from 'L2' to 'H1'"):
        find_route(g, RouteRequest("a", "L2", "H1"))


@pytest.mark.parametrize("lead_in,tags,match", [
    # drawn the wrong way round: from the stand to the taxiway
    (LEAD_IN[::-1], {}, "ends at (40.00, 0.00) on another line; its last position is the stand"),
    # starts beside the taxiway, on nothing
    ([(40.0, 5.0), (40.0, 20.0), (50.0, 30.0)], {}, "the lead-in line of stand 'L2' starts at (40.00, 5.00) on "
                                                     "no taxiway"),
    # crosses itself
    ([(40.0, 0.0), (40.0, 30.0), (50.0, 20.0), (30.0, 20.0)], {}, "the lead-in line of stand 'L2' crosses itself"),
    # joins A between two of its vertices
    ([(60.0, 0.0), (60.0, 20.0)], {}, "without a shared vertex"),
    # one position only
    ([(40.0, 0.0)], {}, "needs at least 2 positions"),
    ([(40.0, 0.0), (40.0, 0.0)], {}, "all its positions are one point"),
    (LEAD_IN, {"width": "huge"}, "a number of metres"),
])
def test_bad_lead_ins_are_clear_errors_naming_the_feature(lead_in, tags, match):
    with pytest.raises(LayoutFileError) as ei:
        load(apron(lead_in, **tags))
    text = " | ".join(f"{k}: {p}" for k, p in ei.value.problems)
    assert match in text, text
    assert "features[3]" in text, text


def test_a_stand_way_needs_a_ref_and_a_multilinestring_is_refused():
    feats = apron()
    feats[3]["properties"].pop("ref")
    with pytest.raises(LayoutFileError, match="needs a ref") as ei:
        load(feats)
    assert ei.value.key == "features[3].properties.ref"
    feats = apron()
    feats[3]["geometry"] = {"type": "MultiLineString", "coordinates": [feats[3]["geometry"]["coordinates"]]}
    with pytest.raises(LayoutFileError, match="must be a Point or LineString") as ei:
        load(feats)
    assert ei.value.key == "features[3].geometry.type"
