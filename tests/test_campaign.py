"""``safetaxi campaign``: the families make valid scenarios, one per seed and the same for the
same seed; the command runs every case, keeps each result as it arrives, resumes without
running a case twice, and writes the report; the report's figures and targets come from the
results."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from safetaxi.campaign.families import FAMILIES, document
from safetaxi.campaign.report import markdown, summarize
from safetaxi.campaign.run import Case, cases, failing, scenario_of
from safetaxi.paths import program_env

SEEDS = range(12)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_each_family_is_seeded_and_makes_valid_scenarios(family):
    docs = [json.dumps(document(family, s), sort_keys=True) for s in SEEDS]
    assert json.dumps(document(family, 5), sort_keys=True) == docs[5]
    assert len(set(docs)) == len(docs)  # every seed a scenario of its own
    for s in SEEDS:
        sc = scenario_of(family, s)  # through the scenario reader's checks
        assert 2 <= len(sc.aircraft) <= 8 and sc.intersections
        assert sc.planner.separation == "geometry"  # the project default
        starts = [a.waypoints[0] for a in sc.aircraft]
        assert len(set(starts)) == len(starts)
    assert scenario_of(family, 0, "delta_t_safe").planner.separation == "delta_t_safe"
    with pytest.raises(ValueError, match="separation"):
        document(family, 0, "fast")


def test_cases_go_seed_by_seed_across_the_families():
    order = [(c.family, c.seed, c.method) for c in cases(["single", "chain"], 2, ["safetaxi", "naive"])]
    assert order == [("single", 0, "safetaxi"), ("single", 0, "naive"), ("chain", 0, "safetaxi"),
                     ("chain", 0, "naive"), ("single", 1, "safetaxi"), ("single", 1, "naive"),
                     ("chain", 1, "safetaxi"), ("chain", 1, "naive")]
    assert cases(["single"], 1, ["safetaxi"], 7, "delta_t_safe") == [Case("single", 7, "safetaxi", "delta_t_safe")]


def _row(seed, method, outcome, t=None, acc=None, incidents=(), min_h=0.1):
    return {"family": "single", "seed": seed, "method": method, "outcome": outcome, "comp_time_s": t,
            "avg_acc_var": acc, "min_cbf_h": min_h, "incidents": list(incidents), "solve_ms": {"p99": 0.5},
            "fallbacks": {}, "wall_s": 1.0, "struck_while_stopped": []}


def test_the_report_computes_ratios_and_checks_the_targets():
    rows = [_row(0, "safetaxi", "completed", 10.0, 0.1), _row(0, "wait-and-go", "completed", 20.0, 0.4),
            _row(1, "safetaxi", "completed", 12.0, 0.3), _row(1, "wait-and-go", "completed", 16.0, 0.3),
            _row(2, "safetaxi", "completed", 9.0, 0.1), _row(2, "wait-and-go", "deadlock")]
    s = summarize(rows)
    st = s["families"]["single"]["safetaxi"]
    assert st["vs_wait_and_go"]["both_completed"] == 2
    assert st["vs_wait_and_go"]["time_ratio_median"] == pytest.approx((0.5 + 0.75) / 2)
    assert st["vs_wait_and_go"]["acc_var_ratio_median"] == pytest.approx((0.25 + 1.0) / 2)
    assert st["completion_of_resolvable"] == 1.0 and st["false_refusals"] == []
    verdict = {t["target"]: t["ok"] for t in s["targets"]}
    assert verdict["SAFE-TAXI: 0 collisions and min h >= 0"]
    assert not verdict["median time <= 0.9 and acc-var <= 0.6 of wait-and-go's"]  # acc-var x0.625
    assert "| single | safetaxi | 3 | 3 |" in markdown(s)
    # a refusal of a case wait-and-go completes is a false refusal; an h < 0 incident fails safety
    rows[4] = _row(2, "safetaxi", "refused")
    rows[5] = _row(2, "wait-and-go", "completed", 30.0, 0.5)
    rows[2] = _row(1, "safetaxi", "completed", 12.0, 0.3, incidents=[{"kind": "h<0"}], min_h=-0.01)
    s = summarize(rows)
    assert s["families"]["single"]["safetaxi"]["false_refusals"] == [2]
    verdict = {t["target"]: t for t in s["targets"]}
    assert not verdict["SAFE-TAXI: 0 collisions and min h >= 0"]["ok"]
    assert not verdict["SAFE-TAXI completes >= 99.5% of resolvable"]["ok"]


def test_what_is_kept_as_a_failing_case():
    assert failing(_row(0, "safetaxi", "deadlock")) and failing(_row(0, "safetaxi", "timeout"))
    assert failing(_row(0, "safetaxi", "completed", incidents=[{"kind": "h<0"}]))
    assert not failing(_row(0, "safetaxi", "refused")) and not failing(_row(0, "safetaxi", "completed"))
    assert not failing(_row(0, "wait-and-go", "deadlock"))  # the baseline's deadlocks are its own


def _campaign(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "safetaxi.cli", "campaign", "--out", str(out),
                           "--families", "single,late_priority", "--workers", "2", *args],
                          env=program_env(), capture_output=True, text=True, timeout=600)


def _lines(out: Path) -> list[str]:
    return (out / "results.jsonl").read_text().splitlines()


def test_the_command_runs_resumes_and_reports(tmp_path):
    out = tmp_path / "camp"
    r = _campaign(out, "--n", "2")
    assert r.returncode in (0, 1), r.stderr  # 1: a target failed on so few cases; the report says which
    first = _lines(out)
    rows = [json.loads(x) for x in first]
    assert sorted((x["family"], x["seed"], x["method"]) for x in rows) == sorted(
        (f, s, m) for f in ("single", "late_priority") for s in (0, 1) for m in ("safetaxi", "wait-and-go"))
    assert all(x["outcome"] in ("completed", "refused", "deadlock", "timeout", "collision") for x in rows)
    report = json.loads((out / "report.json").read_text())
    assert report["cases"] == 8 and set(report["families"]) == {"single", "late_priority"}
    assert "## Targets" in (out / "report.md").read_text() and (out / "outcomes.png").stat().st_size > 0
    assert "runs/minute" in r.stdout
    # one more seed: only its four cases run, the first eight stay as they were
    r = _campaign(out, "--n", "3", "--resume")
    assert r.returncode in (0, 1), r.stderr
    again = _lines(out)
    assert again[:8] == first and len(again) == 12
    assert {json.loads(x)["seed"] for x in again[8:]} == {2}
    assert json.loads((out / "report.json").read_text())["cases"] == 12
    # results of one separation are not resumed with another
    r = _campaign(out, "--n", "3", "--resume", "--separation", "delta_t_safe")
    assert r.returncode == 2 and "--separation geometry --through sim; resume with those" in r.stderr and "Traceback" not in r.stderr
    assert len(_lines(out)) == 12


def _hil_row(fam, seed, sim, hil, t_sim=None, t_hil=None, **kw):
    return {"family": fam, "seed": seed, "method": "safetaxi", "through": "hil", "fault_file": None,
            "outcome": hil, "comp_time_s": t_hil, "sim": {"outcome": sim, "comp_time_s": t_sim},
            "diverged": sim != hil, "faults_ok": None, "incidents": [], "wall_s": 30.0, **kw}


def test_the_hil_part_of_the_report_counts_what_agrees_and_explains_what_does_not():
    from safetaxi.campaign.report import through_hil

    rows = [_hil_row("single", 0, "completed", "completed", 30.0, 30.4), _hil_row("single", 1, "refused", "refused"),
            _hil_row("dense8", 0, "completed", "completed", 40.0, 43.0),
            _hil_row("dense8", 1, "completed", "deadlock", 41.0, None, recording="recordings/dense8-1-safetaxi-hil.mcap",
                     stuck=[{"aircraft": "a2", "reason": "failsafe: S bad_signature"}]),
            _hil_row("chain", 0, "completed", "completed", 20.0, 20.0, fault_file="/f/noise.toml", faults_ok=False,
                     faults=[{"fault": "noise", "checks": [{"expect": "no_failsafe", "ok": False, "detail": "a1 at 3 s"}]}])]
    h = through_hil(rows)
    assert (h["runs"], h["same_outcome"], h["faults_failed"]) == (5, 4, 1)
    assert h["families"]["dense8"]["agree"] == 1 and len(h["families"]["dense8"]["disagreements"]) == 1
    assert h["wall_s"] == 150.0
    assert h["completion_time_delta_s"] == {"median": pytest.approx(0.4), "max": pytest.approx(3.0)}
    text = markdown(summarize(rows))
    assert ("- dense8 seed 1 safetaxi: simulate completed, HIL deadlock: a2: failsafe: S bad_signature "
            "(recording recordings/dense8-1-safetaxi-hil.mcap)") in text
    assert "- chain seed 0 safetaxi (noise.toml): simulate completed, HIL completed: noise: no_failsafe: a1 at 3 s" in text
    assert "FAIL all: HIL: the same outcome as simulate" in text
    assert [failing(r) for r in rows] == [False, False, False, True, True]


def test_the_junit_file_has_one_case_per_run_and_says_why_one_failed(tmp_path):
    import xml.etree.ElementTree as ET

    from safetaxi.campaign.junit import write_junit

    rows = [_row(0, "safetaxi", "completed"), _row(0, "wait-and-go", "deadlock"),
            {**_row(1, "safetaxi", "deadlock"), "stuck": [{"aircraft": "a3", "reason": "order: waiting for a1"}]},
            {**_row(2, "safetaxi", "error"), "error": "RuntimeError: <boom> & \"quotes\""},
            _hil_row("single", 3, "completed", "deadlock", recording="recordings/x.mcap")]
    write_junit(rows, tmp_path / "junit.xml")
    suite = ET.parse(tmp_path / "junit.xml").getroot().find("testsuite")
    assert (suite.get("tests"), suite.get("failures"), suite.get("errors")) == ("5", "2", "1")
    cases_ = {c.get("name"): c for c in suite.findall("testcase")}
    assert set(cases_) == {"single-0-safetaxi", "single-0-wait-and-go", "single-1-safetaxi", "single-2-safetaxi",
                           "single-3-safetaxi-hil"}
    assert cases_["single-0-wait-and-go"].find("failure") is None  # the baseline's deadlocks are its own
    assert cases_["single-1-safetaxi"].find("failure").get("message") == "deadlock; a3 stuck: order: waiting for a1"
    assert cases_["single-2-safetaxi"].find("error").get("message") == "RuntimeError: <boom> & \"quotes\""
    assert "HIL deadlock, simulate completed; recording recordings/x.mcap" in cases_["single-3-safetaxi-hil"].find("failure").text


def test_the_report_is_rewritten_as_results_arrive_not_after_every_one(tmp_path):
    from safetaxi.campaign.report import LiveReport

    live = LiveReport(tmp_path, every_s=3600.0, plots_every_s=3600.0)
    rows = [_row(0, "safetaxi", "completed")]
    live(rows[0], rows, 3)
    assert json.loads((tmp_path / "report.json").read_text())["cases"] == 1  # the first result: written at once
    assert (tmp_path / "junit.xml").is_file() and (tmp_path / "outcomes.png").is_file()
    rows.append(_row(0, "wait-and-go", "completed"))
    live(rows[1], rows, 3)
    assert json.loads((tmp_path / "report.json").read_text())["cases"] == 1  # within every_s: not yet
    rows.append(_row(1, "safetaxi", "completed"))
    live(rows[2], rows, 3)
    assert json.loads((tmp_path / "report.json").read_text())["cases"] == 3  # the last one: always
    assert not list(tmp_path.glob("*.tmp"))
