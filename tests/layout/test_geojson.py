"""The GeoJSON layout reader: OpenStreetMap aeroway tags -> ENU, and every way a file can be
wrong ends in one LayoutFileError naming the feature and the problem, with bounded work."""
from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from safetaxi.core.airfield import HOLDING, STAND
from safetaxi.core.taxiway_graph import TaxiwayGraph
from safetaxi.files.airport_geojson import MAX_FEATURES, LayoutFileError, load_layout, parse_layout
from safetaxi.paths import FIXTURES

from .helpers import ORIGIN, collection, cross, line, lonlat, point, write

AIRPORTS = FIXTURES / "airports"


def problem_of(doc, match: str, key: str | None = "") -> LayoutFileError:
    with pytest.raises(LayoutFileError) as ei:
        parse_layout(doc, "t.geojson")
    assert match in str(ei.value), str(ei.value)
    if key != "":
        assert ei.value.key == key, ei.value.key
    return ei.value


def test_positions_are_enu_metres_about_the_origin_times_the_scale():
    doc = collection([line("taxiway", [(-300.0, 0.0), (0.0, 200.0)], scale=1.0, ref="A", width="16"),
                      point("parking_position", (-300.0, 0.0), ref="S1"),
                      point("holding_position", (0.0, 200.0), ref="H1")], scale=0.05)
    af = parse_layout(doc, "t").airfield
    # the geometry was written at full size; the lab floor is 1/20 of it
    assert np.allclose(af.ways[0].points, [(-15.0, 0.0), (0.0, 10.0)], atol=1e-3)
    assert af.ways[0].width == pytest.approx(0.8)
    assert af.spot("S1").position == pytest.approx((-15.0, 0.0), abs=1e-3)
    assert af.origin == ORIGIN and af.scale == 0.05


def test_the_lab_floor_fixture_is_the_papers_facility():
    af = load_layout(AIRPORTS / "lab_floor.geojson").airfield
    g = TaxiwayGraph(af)
    assert sum(s.kind == STAND for s in af.spots) == 4
    assert max(len(g.neighbours(n)) for n in g.junctions) == 8  # the 8-way junction
    runway = next(w for w in af.ways if w.kind == "runway")
    # two runway holding points: holding positions on the taxiways that end on the runway
    ends = [w for w in af.ways if w.kind == "taxiway" and abs(w.points[-1][1] - runway.points[0][1]) < 1e-3]
    holds_on_them = {s.ref for s in af.spots if s.kind == HOLDING
                     for w in ends if any(math.dist(s.position, p) < 2.0 for p in w.points[:-1])}
    assert len(holds_on_them) == 2
    assert max(abs(c) for w in af.ways for p in w.points for c in p) < 8.0  # a 16 m x 16 m floor


def test_the_small_airfield_fixture_is_full_scale():
    s = load_layout(AIRPORTS / "small_airfield.geojson")
    af, g = s.airfield, TaxiwayGraph(s.airfield)
    assert af.scale == 1.0 and s.skipped == 1  # the windsock
    assert len(g.junctions) >= 6 and sum(sp.kind == STAND for sp in af.spots) >= 10
    runway = next(w for w in af.ways if w.kind == "runway")
    assert math.dist(runway.points[0], runway.points[-1]) == pytest.approx(700.0, abs=0.1)
    a = next(w for w in af.ways if w.ref == "A")  # the parallel taxiway
    d = np.subtract(a.points[-1], a.points[0])
    r = np.subtract(runway.points[-1], runway.points[0])
    assert abs(d[0] * r[1] - d[1] * r[0]) / (np.linalg.norm(d) * np.linalg.norm(r)) < 1e-3
    assert any(w.oneway for w in af.ways)


@pytest.mark.parametrize("mutate,match,key", [
    (lambda d: d["features"][0]["properties"].update(aeroway="taxiwya"), "unknown aeroway value 'taxiwya'",
     "features[0].properties.aeroway"),
    (lambda d: d["features"][0].update(geometry={"type": "Point", "coordinates": lonlat(0, 0)}),
     "aeroway=taxiway must be a LineString", "features[0].geometry.type"),
    (lambda d: d["features"][0]["geometry"]["coordinates"][0].__setitem__(0, 1e12), "longitude 1000000000000.0",
     "features[0].geometry.coordinates[0][0]"),
    (lambda d: d["features"][0]["geometry"].update(coordinates=[[0, 0]]), "at least 2 positions", None),
    (lambda d: d["features"][0]["geometry"].update(coordinates="abc"), "list of positions", None),
    (lambda d: d["features"][0]["properties"].update(width="wide"), "a number of metres", None),
    (lambda d: d["features"][0]["properties"].update(width=-3), "outside 0.5 .. 200", None),
    (lambda d: d["features"][0]["properties"].update(oneway="maybe"), "yes, -1 or no", None),
    (lambda d: d["features"][0]["properties"].update(ref="A\u202eB"), "bidirectional", None),
    (lambda d: d["features"][5]["properties"].pop("ref"), "needs a ref", "features[5].properties.ref"),
    (lambda d: d["features"][6]["properties"].update(ref="SW1"), "already that of another", "features[6]"),
    (lambda d: d.update(type="Feature"), "FeatureCollection", "type"),
    (lambda d: d["safetaxi"].update(scale=0.0), "safetaxi.scale", None),
    (lambda d: d["safetaxi"].update(origin=[91, 0, 0]), "latitude -90 .. 90", None),
    (lambda d: d.update(features=[]), "no aeroway feature", None),
    (lambda d: d["features"].__setitem__(0, {"type": "Feature", "properties": "x"}), "must be an object", None),
])
def test_bad_tags_and_values(mutate, match, key):
    doc = collection(cross())
    mutate(doc)
    err = problem_of(doc, match, key if key is not None else "")
    assert "Traceback" not in str(err)


def test_topology_problems_name_each_feature():
    # a dangling end, a crossing without a shared vertex, a self-intersection, a stand off the taxiway
    feats = cross() + [
        line("taxiway", [(50.0, -50.0), (50.0, -10.0)], ref="D"),  # ends nowhere
        line("taxiway", [(-50.0, -50.0), (-50.0, 50.0), (-60.0, 0.0), (-40.0, 0.0)], ref="X"),  # crosses W, itself
        point("parking_position", (0.0, -50.0 + 40.0), ref="OFF"),  # 0 m from S: on it
        point("parking_position", (30.0, -60.0), ref="FAR"),
    ]
    with pytest.raises(LayoutFileError) as ei:
        parse_layout(collection(feats), "t")
    text = " | ".join(f"{k}: {p}" for k, p in ei.value.problems)
    assert "features[10]: taxiway 'X' crosses itself" in text
    assert "crosses taxiway 'W'" in text and "without a shared vertex" in text
    assert "'FAR'" in text and "from the nearest taxiway centreline" in text
    # once the crossings are fixed, the dangling end is what is left
    feats = cross() + [line("taxiway", [(50.0, -50.0), (50.0, -10.0)], ref="D")]
    problem_of(collection(feats), "taxiway 'D' has a dangling end at (50.00, -50.00)", "features[9]")


def test_taxiways_may_end_on_a_runway_stand_or_holding_position():
    assert TaxiwayGraph(parse_layout(collection(cross()), "t").airfield).junctions


def test_osm_values_a_layout_does_not_use_are_skipped():
    doc = collection(cross() + [point("windsock", (10.0, 10.0)), {"type": "Feature", "properties": {"building": "yes"},
                                                                   "geometry": None}])
    assert parse_layout(doc, "t").skipped == 2


def test_hostile_files_end_quickly_in_a_clear_error(tmp_path):
    cases = {
        "nan.geojson": '{"type": "FeatureCollection", "features": [NaN]}',
        "deep.geojson": "[" * 100_000 + "]" * 100_000,
        "binary.geojson": b"\xff\xfe\x00garbage",
        "array.geojson": "[1, 2, 3]",
    }
    for name, text in cases.items():
        p = tmp_path / name
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        with pytest.raises(LayoutFileError):
            load_layout(p)
    many = collection([point("holding_position", (0.0, 0.0), ref=f"H{i}") for i in range(MAX_FEATURES + 1)])
    t = time.perf_counter()
    problem_of(many, "more than the 10,000", "features")
    huge = collection([line("taxiway", [(float(i), 0.0) for i in range(2)] * 1, ref="A")])
    huge["features"][0]["geometry"]["coordinates"] = [[0.0, 0.0]] * 300_000
    problem_of(huge, "more than 200,000 positions")
    assert time.perf_counter() - t < 10.0
    far = collection(cross())
    far["features"][0]["geometry"]["coordinates"][0] = [-80.0, 40.0]  # 600 km away
    problem_of(far, "an airport is smaller")
    with pytest.raises(LayoutFileError, match="does not exist"):
        load_layout(tmp_path / "missing.geojson")
    with pytest.raises(LayoutFileError, match="is a directory"):
        load_layout(tmp_path)


def test_multilinestring_parts_are_taxiways_of_one_name():
    feats = cross()
    feats[0]["geometry"] = {"type": "MultiLineString",
                            "coordinates": [[lonlat(-100.0, 0.0), lonlat(-50.0, 0.0)], [lonlat(-50.0, 0.0), lonlat(0.0, 0.0)]]}
    af = parse_layout(collection(feats), "t").airfield
    assert [w.ref for w in af.ways].count("W") == 2


def test_written_file_round_trip(tmp_path):
    p = write(tmp_path, json.dumps(collection(cross())))
    s = load_layout(p)
    assert s.airfield.name == "layout" and s.airfield.source == str(p)
