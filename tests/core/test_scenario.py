"""Scenario files: the contract, and one clear message per broken file (exit 2, no traceback)."""
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from safetaxi.files.scenario_file import FormatError, load_scenario, parse_scenario

PAPER = Path(__file__).resolve().parents[2] / "fixtures" / "scenarios" / "paper_intersection.toml"


def base() -> dict:
    return tomllib.loads(PAPER.read_text())


def test_paper_scenario_loads():
    sc = load_scenario(PAPER)
    assert sc.name == "paper_intersection" and len(sc.aircraft) == 4 and len(sc.obstacles) == 2
    assert sc.controller.q == (10.0, 10.0, 5.0, 5.0) and sc.controller.horizon == 15


def _break(mutate):
    data = base()
    mutate(data)
    return data


@pytest.mark.parametrize(
    "mutate, key, words",
    [
        (lambda d: d["scenario"].pop("name"), "scenario.name", "missing"),
        (lambda d: d["scenario"].update(colour="red"), "scenario.colour", "unknown key"),
        (lambda d: d["aircraft"][1].update(speed="fast"), "aircraft[1].speed", "must be a number"),
        (lambda d: d["aircraft"][0].update(waypoints=[[0.0, 0.0]]), "aircraft[0].waypoints", "at least two"),
        (lambda d: d["aircraft"][2].update(waypoints=[[0.0, 0.0], [1.0]]), "aircraft[2].waypoints[1]", "[x, y]"),
        (lambda d: d["aircraft"][1].update(waypoints=[[-4.0, 0.1], [0.0, 0.0]]), "aircraft[0].waypoints[0]", "collision"),
        (lambda d: d["aircraft"][0].update(priority=0), "aircraft[0].priority", ">= 1"),
        (lambda d: d["aircraft"][3].update(id="nv1"), "aircraft[3].id", "duplicate"),
        (lambda d: d["controller"].update(d_safe=0.1), "controller.d_safe", "must exceed"),
        (lambda d: d["controller"].update(gamma=1.5), "controller.gamma", "(0, 1]"),
        (lambda d: d["obstacle"][0].update(radius=-1), "obstacle[0].radius", "> 0"),
        (lambda d: d.update(aircraft=[]), "aircraft", "at least one"),
        (lambda d: d.update(extra={}), "extra", "unknown key"),
        (lambda d: d["intersection"][0].update(center=[0.0]), "intersection[0].center", "2 numbers"),
    ],
)
def test_broken_scenarios_name_key_and_problem(mutate, key, words):
    with pytest.raises(FormatError) as err:
        parse_scenario(_break(mutate), "broken.toml")
    assert err.value.key == key
    assert words in err.value.problem
    assert str(err.value).startswith("broken.toml: " + key)


def test_unreadable_and_invalid_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\nname = 1")
    with pytest.raises(FormatError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(FormatError, match="no such file"):
        load_scenario(tmp_path / "missing.toml")


def test_cli_reports_one_line_and_exits_2(tmp_path):
    bad = tmp_path / "bad.toml"
    data = PAPER.read_text().replace('speed = 0.5\nlength', 'speed = "fast"\nlength', 1)
    bad.write_text(data)
    done = subprocess.run([sys.executable, "-m", "safetaxi.cli", "simulate", str(bad)], capture_output=True, text=True)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines() == [f"error: {bad}: aircraft[0].speed: must be a number, got 'fast'"]
