"""The lab floor scenario (8 aircraft on the GeoJSON layout) through the HIL harness: the real
companion processes, emulators and FMU plants in lockstep; its recording replays without the
layout file (the routes found are in it as waypoints). About a minute on the 2-core machine."""
from __future__ import annotations

import tomllib

import pytest

pytest.importorskip("fmpy")
pytest.importorskip("qtm_rt")

from hil.harness import run_scenario  # noqa: E402
from hil.recording import META_RUN, read_metadata  # noqa: E402
from safetaxi.files.scenario_file import load_scenario, parse_scenario  # noqa: E402
from safetaxi.paths import FIXTURES  # noqa: E402

LAB = FIXTURES / "scenarios" / "lab_floor.toml"


def test_lab_floor_through_hil(tmp_path):
    rec = tmp_path / "lab.mcap"
    r = run_scenario(LAB, record=rec)
    assert r.outcome == "completed", r.to_json()
    assert r.collisions == 0 and not r.incidents and not r.stuck
    assert len(r.aircraft) == 8 and all(a.arrival_s is not None for a in r.aircraft)
    assert len(r.passing_order["E/N/NE/NW/S/SE/SW/W"]) >= 5
    from mcap.reader import make_reader

    with rec.open("rb") as f:
        run = read_metadata(make_reader(f), META_RUN)
    doc = tomllib.loads(run["scenario_text"])
    assert "layout" not in doc["scenario"]
    replayed = parse_scenario(doc, "<recording>")
    original = load_scenario(LAB)
    assert [a.waypoints for a in replayed.aircraft] == [a.waypoints for a in original.aircraft]
    assert [z.id for z in replayed.intersections] == [z.id for z in original.intersections]
