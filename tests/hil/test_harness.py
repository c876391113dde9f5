"""The HIL harness end to end: the real companion processes (one per aircraft)
against the emulators and FMU plants, in lockstep.

Budget: the whole file runs in about 2 minutes on the 2-core machine (each
paper-scenario run is ~30 s of simulated time at ~3x real time; `safetaxi bench hil` measures it)."""
from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest

pytest.importorskip("fmpy")
pytest.importorskip("qtm_rt")

from hil.cli import hil_run  # noqa: E402
from hil.harness import Harness, run_scenario  # noqa: E402
from safetaxi.files.results import RunResult, SolveStats, write_junit  # noqa: E402

from .cleanliness import alive as _alive, children as _children, hil_tmpdirs as _hil_tmpdirs  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "fixtures" / "scenarios" / "paper_intersection.toml"
FAULTS = ROOT / "fixtures" / "faults"


@pytest.fixture(scope="module")
def paper_run():
    before = _hil_tmpdirs()
    t0 = time.monotonic()
    r = run_scenario(PAPER)
    wall = time.monotonic() - t0
    print(f"\npaper scenario through HIL: {r.outcome}, comp_time {r.comp_time_s} s, "
          f"wall {wall:.1f} s (loop {r.hil.wall_time_s} s), real-time factor {r.hil.real_time_factor}")
    return r, before


def test_paper_scenario_completes_through_the_full_stack(paper_run):
    r, _ = paper_run
    assert r.outcome == "completed", json.dumps({k: r.to_json()[k] for k in ("outcome", "aircraft")})
    assert r.collisions == 0 and r.min_clearance_m > 0
    # the paper's passing order, observed on the FMU plants
    assert r.passing_order == {"X1": ["nv2", "nv1", "nv3", "nv4"]}, r.passing_order
    assert not r.incidents and not r.struck_while_stopped and not r.stuck
    assert all(a.arrival_s is not None for a in r.aircraft)
    # everything went through the real links
    h = r.hil
    assert h.control_steps > 4 * 200  # four companions at 10 Hz for > 20 s
    assert h.deadline_misses == 0 and h.actuator_latency_ms.samples > 0
    assert 0.0 <= h.actuator_latency_ms.median <= 42.0  # <= 20 ms poll + 22 ms frame
    for aid in ("nv1", "nv2", "nv3", "nv4"):
        link = h.links.aircraft[aid]
        assert link.fc["odometry"] > 0 and link.fc["heartbeats_sent"] > 0
        # the clearance, then each amendment of a re-plan, went up whole
        assert link.soc["uploads"]["done"] == 1 + link.soc["amendments"] and link.soc["approvals"] >= 1
        assert link.soc["signing_rejected"] == 0 and link.fc["signing_rejected"] == 0
        assert link.ppm.bad_checksums == 0 and link.ppm.watchdog_trips == 0
        assert link.soc_telemetry_hz["GLOBAL_POSITION_INT"] >= 5.0
    assert set(h.companion_exit_codes.values()) == {0}
    assert all(c.ok for c in r.criteria())


def test_same_scenario_twice_gives_the_same_result(paper_run):
    r1, _ = paper_run
    r2 = run_scenario(PAPER)

    def det(r):
        r = json.loads(json.dumps(r.to_json()))
        r.pop("solve_ms")  # wall-clock measurements
        h = r.pop("hil")
        return r, h["trace_sha256"], h["control_steps"], h["actuator_latency_ms"], h["sim_time_s"]

    assert det(r1) == det(r2)


def test_no_process_or_temp_dir_left(paper_run):
    r, before = paper_run
    for pid in r.hil.companion_pids.values():
        assert not _alive(pid), f"companion {pid} still running"
    assert not [p for p in _children() if _alive(p)]
    assert _hil_tmpdirs() <= before


def test_cancelled_run_cleans_up():
    """Ctrl-C arrives as cancellation of the run: everything it started goes away."""
    before = _hil_tmpdirs()
    h = Harness(PAPER)

    async def main():
        task = asyncio.ensure_future(h.run())
        while h.k < 400 and not task.done():
            await asyncio.sleep(0.05)
        pids = [a.comp.proc.pid for a in h.aircraft.values() if a.comp is not None]
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return pids

    pids = asyncio.run(main())
    assert len(pids) == 4
    assert not [p for p in pids if _alive(p)]
    assert _hil_tmpdirs() <= before


def test_table_one_ordering_through_hil(paper_run):
    """naive deadlocks; wait-and-go completes, later than SAFE-TAXI."""
    r_st, _ = paper_run
    r_wg = run_scenario(PAPER, method="wait-and-go")
    r_nv = run_scenario(PAPER, method="naive")
    print(f"\nHIL comp-time: safetaxi {r_st.comp_time_s} s, wait-and-go {r_wg.comp_time_s} s, "
          f"naive {r_nv.outcome}")
    assert r_nv.outcome == "deadlock" and r_nv.collisions == 0
    assert r_wg.outcome == "completed" and r_wg.collisions == 0
    assert r_wg.comp_time_s > r_st.comp_time_s


def test_fault_file_through_the_cli(tmp_path, capsys):
    """``hil_run`` end to end with a short fault file (the fault matrix runs every
    fixture through ``run_scenario``): exit status 0, the JSON and the JUnit report."""
    faults = tmp_path / "hold.toml"
    faults.write_text('description = "short hold"\nmax_time = 3.0\n'
                      '[[fault]]\nkind = "operator"\naircraft = "nv4"\naction = "hold"\nt = 1.0\n'
                      'expect = ["holding", "no_collision"]\n')
    junit = tmp_path / "hil.xml"
    rc = hil_run(str(PAPER), faults=str(faults), speed="lockstep", record=None, junit=str(junit), as_json=True)
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, json.dumps(out["faults"], indent=1)
    assert out["outcome"] == "timeout" and out["pass"] and out["hil"]["sim_time_s"] == 3.0
    assert [f["ok"] for f in out["faults"]] == [True] and out["faults"][0]["injected"] == 1
    xml = junit.read_text()
    assert "<testsuite" in xml and 'failures="0"' in xml and "operator hold nv4" in xml


def test_junit_reports_a_failure(tmp_path):
    r = RunResult(scenario="x", method="safetaxi", outcome="deadlock", comp_time_s=None, avg_acc_var=None,
                  min_clearance_m=0.2, min_cbf_h=None, collisions=0, passing_order={},
                  solve_ms=SolveStats(None, None, None), fallbacks={}, aircraft=[], faults=[])
    checks = r.criteria()
    write_junit(tmp_path / "j.xml", r, checks, name="x", wall_s=1.0)
    xml = (tmp_path / "j.xml").read_text()
    assert 'failures="1"' in xml and "<failure" in xml and "deadlock" in xml


def test_bad_inputs_exit_2(tmp_path, capsys):
    bad = tmp_path / "f.toml"
    bad.write_text('[[fault]]\nkind = "meteor"\n')
    assert hil_run(str(PAPER), faults=str(bad), speed="lockstep", record=None, junit=None, as_json=False) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "fault[0]: kind" in err
    bad.write_text('[[fault]]\nkind = "companion_kill"\naircraft = "nv9"\nt = 1.0\nrestart_after_s = 1.0\n')
    assert hil_run(str(PAPER), faults=str(bad), speed="lockstep", record=None, junit=None, as_json=False) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fault[0]: aircraft: 'nv9'" in err
    assert hil_run(str(PAPER), faults=None, speed="fast", record=None, junit=None, as_json=False) == 2


def test_240_hz_camera(tmp_path):
    """The QTM option of 240 Hz: frames between the 100 Hz ticks come from plant sub-steps,
    every companion gets all of them (its own flight log shows the 4.17 ms spacing), and the
    run still completes as at 100 Hz."""
    import numpy as np

    from safetaxi.files.flightlog import read_messages

    r = run_scenario(PAPER, mocap_hz=240.0, keep_dir=tmp_path)
    h = r.hil
    assert r.outcome == "completed" and r.collisions == 0
    assert h.links.qtm.frames_published == pytest.approx(h.total_sim_s * 240, abs=2)
    # to all four companions (but the first frame or so, before each one's stream started)
    assert 4 * (h.links.qtm.frames_published - 2) <= h.links.qtm.frames_sent \
        <= 4 * h.links.qtm.frames_published
    assert h.deadline_misses == 0
    logs = sorted(tmp_path.glob("*/nv2/log/*.mcap"))
    t = np.array([m.log_time for f in logs for _s, ch, m in read_messages(str(f)) if ch.topic == "/mocap"]) / 1e9
    gaps = np.diff(t)
    assert len(t) == pytest.approx(h.links.qtm.frames_published, abs=2)
    assert np.median(gaps) == pytest.approx(1 / 240, abs=1e-5) and gaps.max() < 1 / 200
