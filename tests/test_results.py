"""The shared run result (``safetaxi.files.results``): its JSON is exactly what the
``--json`` outputs and the recordings hold, it reads back, and its outputs (Table I,
the JUnit report) come from the typed parts."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from safetaxi.files.results import Criterion, RunResult, SolveStats, table, write_junit

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "fixtures" / "recordings" / "paper_intersection.mcap"


@pytest.fixture(scope="module")
def golden_result() -> dict:
    """The result the golden recording stored."""
    pytest.importorskip("mcap")
    from mcap.reader import make_reader

    from hil.recording import META_RESULT, read_metadata

    if not GOLDEN.is_file():
        pytest.skip("golden recording missing")
    with open(GOLDEN, "rb") as f:
        return read_metadata(make_reader(f), META_RESULT)


def test_a_stored_hil_result_reads_back_to_the_same_json(golden_result):
    r = RunResult.from_json(golden_result)
    out = r.to_json()
    # every key it stored comes back in the same order with the same value, and nothing else
    assert json.dumps(out) == json.dumps(golden_result)
    assert r.planned_order == {"X1": ["nv2", "nv1", "nv3", "nv4"]} and r.stuck == [] and r.incidents == []
    assert r.hil.links.aircraft["nv1"].ppm.bad_checksums == 0 and r.hil.links.qtm.frames_published > 0
    assert r.aircraft[0].states[0] == (-2.99, "waiting_for_mocap")
    assert r.faults == [] and r.soc is None


def test_a_result_stored_before_the_explanations_reads_back_with_their_defaults(golden_result):
    later = ("planned_order", "incidents", "struck_while_stopped", "stuck", "replans", "hold_stops")
    older = {k: v for k, v in golden_result.items() if k not in later}
    out = RunResult.from_json(older).to_json()
    assert {k: v for k, v in out.items() if k not in older} == {
        "planned_order": {}, "incidents": [], "struck_while_stopped": [], "stuck": [], "replans": 0, "hold_stops": 0}
    assert json.dumps({k: v for k, v in out.items() if k in older}) == json.dumps(older)


def test_criteria_and_their_json(golden_result):
    r = RunResult.from_json(golden_result)
    checks = r.criteria()
    assert [c.name for c in checks] == ["outcome", "no_collision", "companions_exit_cleanly"]
    assert all(c.ok for c in checks)
    out = r.to_json(checks)
    assert list(out)[-2:] == ["pass", "criteria"] and out["pass"] is True
    assert out["criteria"][0] == {"name": "outcome", "ok": True, "detail": "completed"}


def _simulated(outcome: str) -> RunResult:
    return RunResult(scenario="paper", method="naive", outcome=outcome, comp_time_s=None, avg_acc_var=None,
                     min_clearance_m=0.1, min_cbf_h=0.0, collisions=0, passing_order={},
                     solve_ms=SolveStats(0.38, 0.93, 1.9), fallbacks={"brake": 200, "shifted": 19, "max_iter": 5},
                     aircraft=[])


def test_a_simulation_has_no_hil_parts_in_its_json():
    out = _simulated("deadlock").to_json()
    assert list(out) == ["scenario", "method", "outcome", "comp_time_s", "avg_acc_var", "min_clearance_m",
                         "min_cbf_h", "collisions", "passing_order", "solve_ms", "fallbacks", "aircraft",
                         "planned_order", "incidents", "struck_while_stopped", "stuck", "replans", "hold_stops"]
    assert out["solve_ms"] == {"median": 0.38, "p99": 0.93, "max": 1.9}


def test_table_row():
    lines = table([_simulated("deadlock")]).splitlines()
    assert lines[0] == "scenario: paper"
    assert lines[3].split() == ["naive", "deadlock", "-", "-", "0.100", "0.0000", "0.38/", "0.93/", "1.90", "219"]


def test_junit_of_a_failed_criterion(tmp_path):
    r = _simulated("deadlock")
    write_junit(tmp_path / "j.xml", r, [Criterion("outcome", False, "deadlock")], name="paper", wall_s=2.0)
    xml = (tmp_path / "j.xml").read_text()
    assert 'tests="1" failures="1"' in xml and '<failure message="deadlock">' in xml
    assert '<property name="outcome" value="deadlock"/>' in xml
