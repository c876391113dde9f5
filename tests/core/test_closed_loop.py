"""Closed loop on the paper scenario: Table I's findings, and outcome detection; a corner stand-off at
full scale that the safety net's backup must not cause."""
import dataclasses
import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from safetaxi.core.closed_loop import simulate
from safetaxi.core.outcome import AT_REST
from safetaxi.files.results import RunResult
from safetaxi.files.scenario_file import load_scenario, parse_scenario

from .test_scenario import PAPER


@pytest.fixture(scope="module")
def results():
    sc = load_scenario(PAPER)
    return {m: simulate(sc, m) for m in ("safetaxi", "wait-and-go", "naive")}


def test_table_one_ordering(results):
    st, wg, nv = results["safetaxi"], results["wait-and-go"], results["naive"]
    assert nv.outcome == "deadlock"
    assert wg.outcome == "completed"
    assert st.outcome == "completed"
    assert st.comp_time_s < wg.comp_time_s
    assert st.avg_acc_var <= (1 - 0.37) * wg.avg_acc_var
    for r in results.values():
        assert r.collisions == 0 and min(r.min_clearance) >= 0
    assert min(st.min_h) >= 0  # every D-CBF value at every step


def test_table_one_figures_are_pinned(results):
    """Table I's figures within a tolerance (the last committed figures, docs/results.md):
    a change that moves them is a change to explain there."""
    st, wg = results["safetaxi"], results["wait-and-go"]
    assert st.comp_time_s == pytest.approx(29.5, abs=0.3) and st.avg_acc_var == pytest.approx(0.0143, rel=0.12)
    assert wg.comp_time_s == pytest.approx(36.1, abs=0.5) and wg.avg_acc_var == pytest.approx(0.052, rel=0.12)


def test_safetaxi_enters_in_the_papers_passing_order(results):
    """The order the aircraft entered X1, read off their traces here (not the monitor's, not
    the plan's): the paper's v* for this scenario."""
    st = results["safetaxi"]
    entry = {}
    for a, tr in st.traces.items():
        x = np.array(tr.x)
        inside = np.hypot(x[:, 0], x[:, 1]) <= 1.5
        entry[a] = tr.t[int(np.argmax(inside))] if inside.any() else np.inf
    assert sorted(entry, key=entry.get) == ["nv2", "nv1", "nv3", "nv4"]
    assert st.passing_order == {"X1": ["nv2", "nv1", "nv3", "nv4"]}


def test_safetaxi_solver_never_falls_back_on_the_paper_scenario(results):
    st = results["safetaxi"]
    assert not st.events
    # until it arrives each aircraft is driven by the MPC; after that it is parked (braked, zero command)
    for tr in st.traces.values():
        driven = tr.source[: tr.source.index("parked")] if "parked" in tr.source else tr.source
        assert driven and set(driven) == {"mpc"}
        assert set(tr.source[len(driven):]) <= {"parked"}


def test_metrics_definitions(results):
    st = results["safetaxi"]
    arrivals = [tr.arrival_s for tr in st.traces.values()]
    assert st.comp_time_s == max(arrivals)
    tr = st.traces["nv2"]
    t = np.array(tr.t)
    v = np.array(tr.x)[:, 3]
    acc = np.diff(v) / st.dt
    expected = np.var(acc[(t[:-1] >= 0) & (t[:-1] < tr.arrival_s)])
    assert st.acc_vars["nv2"] == pytest.approx(expected)
    assert st.avg_acc_var == pytest.approx(np.mean(list(st.acc_vars.values())))


def _tiny(**over):
    data = tomllib.loads(PAPER.read_text())
    data["aircraft"] = data["aircraft"][:1]
    data["obstacle"] = []
    for k, v in over.items():
        section, key = k.split("__")
        data[section][key] = v
    return parse_scenario(data, "tiny")


def test_timeout_detected():
    r = simulate(_tiny(scenario__max_time=3.0), "safetaxi")
    assert r.outcome == "timeout" and r.comp_time_s is None


def test_a_cart_driving_into_a_stopped_aircraft_is_reported_as_struck_while_stopped():
    data = tomllib.loads(PAPER.read_text())
    data["aircraft"] = data["aircraft"][:1]
    # a cart driving straight at the aircraft faster than it can give way (it cannot reverse)
    data["obstacle"] = [{"id": "rogue", "position": [-2.5, 0.0], "velocity": [-0.6, 0.0], "radius": 0.2}]
    r = simulate(parse_scenario(data, "rogue"), "safetaxi")
    (hit,) = r.monitor.struck_while_stopped
    assert hit.bodies == ("nv1", "rogue") and hit.min_clearance < 0  # the bodies did touch
    assert hit.speeds[0] < AT_REST and hit.speeds[1] == pytest.approx(0.6)  # the aircraft had stopped
    assert hit.position == pytest.approx((-4.0, 0.0), abs=0.05) and 0.0 < hit.t < 3.0
    assert RunResult.from_sim(r).to_json()["struck_while_stopped"][0]["bodies"] == ["nv1", "rogue"]
    assert r.outcome != "collision" and not r.monitor.violations  # not the aircraft's doing


def test_cli_json_fields():
    done = subprocess.run(
        [sys.executable, "-m", "safetaxi.cli", "simulate", str(PAPER), "--method", "safetaxi", "--json"],
        capture_output=True, text=True, check=True,
    )
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1
    out = json.loads(lines[0])
    for key in ("scenario", "method", "outcome", "comp_time_s", "avg_acc_var", "min_clearance_m", "min_cbf_h",
                "collisions", "passing_order", "solve_ms", "aircraft"):
        assert key in out
    assert out["method"] == "safetaxi" and out["outcome"] == "completed"
    assert set(out["solve_ms"]) == {"median", "p99", "max"}
    assert {a["id"] for a in out["aircraft"]} == {"nv1", "nv2", "nv3", "nv4"}


def test_cli_plots(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "safetaxi.cli", "simulate", str(PAPER), "--method", "safetaxi", "--plot", str(tmp_path)],
        capture_output=True, text=True, check=True,
    )
    names = {p.name for p in tmp_path.glob("*.png")}
    assert {"trajectories.png", "slots.png", "graphs.png", "profiles_safetaxi.png", "min_distance.png"} <= names
    assert all(p.stat().st_size > 10_000 for p in tmp_path.glob("*.png"))


def test_an_aircraft_braked_in_its_turn_does_not_stand_off_with_the_one_holding_for_it():
    # fixtures/scenarios/small_airfield_corner.toml says what happened: the first 90 s of it
    path = PAPER.parent / "small_airfield_corner.toml"
    sc = load_scenario(path)
    r = simulate(dataclasses.replace(sc, max_time=90.0), "safetaxi")
    turning, holding = r.traces["a4"], r.traces["a3"]
    apart = [float(np.hypot(*(a[:2] - b[:2]))) for a, b in zip(turning.x, holding.x)]
    assert turning.arrival_s is not None  # north past its corner, to its holding point
    assert min(apart) > 14.0  # never near the D-CBF's 12.5 m (radius + d_safe)
    assert holding.x[-1][0] > 0.0  # and the one that held went on past the corner
