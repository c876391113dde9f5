"""``safetaxi campaign --through hil``: each case runs through the lockstep harness (the exact
companion processes) and through ``simulate``; the row says whether the outcomes agree and
whether the fault file's expectations held; a failing run is a JUnit failure with its reason and
keeps its recording, which ``safetaxi hil replay`` reproduces."""
from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET

from safetaxi.paths import program_env

# a real fault (1 mm mocap noise on every body) with one expectation that cannot hold where
# taxiways cross (50 m between every two bodies): the case must fail on it, and only on it
FAULTS = """description = "1 mm mocap noise, expecting 50 m clearance"
[[fault]]
kind = "mocap_noise"
body = "*"
sigma_mm = 1.0
sigma_rad = 0.0
t0 = -3.0
t1 = 90.0
expect = ["completed", "no_collision", "min_clearance:50"]
"""


def _cli(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "safetaxi.cli", *args], env=program_env(), capture_output=True,
                          text=True, timeout=timeout)


def test_a_hil_campaign_compares_with_simulate_and_keeps_the_failing_run_to_replay(tmp_path):
    faults = tmp_path / "noise_expect_50m.toml"
    faults.write_text(FAULTS)
    out = tmp_path / "camp"
    r = _cli("campaign", "--out", str(out), "--through", "hil", "--families", "single", "--n", "1",
             "--methods", "safetaxi", "--faults", str(faults))
    assert r.returncode == 1, r.stderr  # a target failed: the expectation
    (row,) = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert row["through"] == "hil" and row["fault_file"] == str(faults.resolve())
    assert row["outcome"] == row["sim"]["outcome"] == "completed" and row["diverged"] is False
    assert abs(row["comp_time_s"] - row["sim"]["comp_time_s"]) < 3.0
    assert row["faults_ok"] is False and row["hil"]["speed"] == "lockstep"
    failed = [c for f in row["faults"] for c in f["checks"] if not c["ok"]]
    assert [c["expect"] for c in failed] == ["min_clearance:50"]
    suite = ET.parse(out / "junit.xml").getroot().find("testsuite")
    (case,) = suite.findall("testcase")
    assert case.get("name") == "single-0-safetaxi-hil-noise_expect_50m" and suite.get("failures") == "1"
    assert "min_clearance:50" in case.find("failure").get("message")
    assert row["recording"] == "recordings/single-0-safetaxi-hil-noise_expect_50m.mcap"
    assert "HIL (lockstep) against simulate" in (out / "report.md").read_text()
    replay = _cli("hil", "replay", str(out / row["recording"]))
    assert replay.returncode == 0, replay.stdout + replay.stderr
    assert "0 beyond tolerance" in replay.stdout


def test_a_hil_campaign_refuses_bad_fault_files_before_running_anything(tmp_path):
    broken = tmp_path / "broken.toml"
    broken.write_text('[[fault]]\nkind = "mocap_noise"\nsigma_mm = 1e12\nt0 = 0\nt1 = 1\n')
    r = _cli("campaign", "--out", str(tmp_path / "c"), "--through", "hil", "--n", "1", "--faults", str(broken),
             timeout=120)
    assert r.returncode == 2 and "sigma_mm" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "c" / "results.jsonl").exists()
    r = _cli("campaign", "--out", str(tmp_path / "c"), "--n", "1", "--faults", str(broken), timeout=120)
    assert r.returncode == 2 and "add --through hil" in r.stderr
