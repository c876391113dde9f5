"""The fault matrix: every fault file in fixtures/faults/ is a lockstep run of
the paper scenario through the full stack (real companion processes, emulators,
FMU plants); each run must inject every fault, meet every expectation its file
declares and the run's pass criteria, and leave no process, socket, pty or
temporary directory behind.

Budget: ~20 s of wall time per file on the 2-core machine (files whose checks
are over early cut the run with ``max_time``); the matrix stays under ~5 min."""
from __future__ import annotations

import tempfile
from pathlib import Path

import pytest

pytest.importorskip("fmpy")
pytest.importorskip("qtm_rt")

from hil.faults import load_faults  # noqa: E402
from hil.harness import run_scenario  # noqa: E402
from safetaxi.files.results import RunResult, write_junit  # noqa: E402

from .cleanliness import alive, children, open_endpoints  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "fixtures" / "scenarios" / "paper_intersection.toml"
FAULT_FILES = sorted((ROOT / "fixtures" / "faults").glob("*.toml"))


def test_every_fault_kind_has_a_fixture():
    kinds = {f.kind for p in FAULT_FILES for f in load_faults(p).faults}
    from hil.faults import KINDS

    assert kinds == set(KINDS), set(KINDS) - kinds


def _evidence(ff, r: RunResult) -> None:
    """What each kind leaves in the run's own counters, beyond its injected count."""
    links = r.hil.links
    for f, rep in zip(ff.faults, r.faults):
        who = [a for a in links.aircraft if f.applies(a)]
        if f.kind == "link_delay":
            side = getattr(links.aircraft[who[0]], f.params["link"])
            assert side["delayed_in"] > 0 and side["delayed_out"] > 0, side
        elif f.kind == "mocap_frame_drop":
            # a frame is captured every 10 ms from the prelude's start; the lost ones are never published
            in_window = round(r.hil.sim_time_s / 0.01)
            captured = in_window + round(r.hil.prelude_s / 0.01) + 1
            assert links.qtm.frames_published + rep.injected == captured, (links.qtm, rep)
            assert 0.7 * f.params["drop"] < rep.injected / in_window < 1.3 * f.params["drop"], rep
        elif f.kind == "companion_kill":
            (aid,) = who
            killed = r.hil.killed_companion_pids[aid]
            assert len(killed) == 1 and killed[0] != r.hil.companion_pids[aid]
            soc = links.aircraft[aid].soc
            # the re-clearance went up (an amendment sent while the companion was down never completes)
            assert soc["replans"] == 1 and 2 <= soc["uploads"]["done"] <= 2 + soc["amendments"], soc
            assert links.aircraft[aid].ppm.watchdog_trips >= 1  # the converter idled the motor
        elif f.kind == "obstacle":
            ob = r.hil.obstacles[f.params["id"]]
            assert ob.min_clearance_m is not None and ob.min_clearance_m > 0, ob
    if ff.max_time is not None:
        assert r.hil.sim_time_s <= ff.max_time + 0.011


@pytest.mark.parametrize("path", FAULT_FILES, ids=lambda p: p.stem)
def test_fault_file(path: Path, tmp_path: Path, monkeypatch):
    # the run's temporary directory in a folder of its own: other engineers' runs share /tmp
    runs = tmp_path / "runs"
    runs.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(runs))
    before_fds = open_endpoints()
    ff = load_faults(path)
    assert ff.faults and ff.description
    r = run_scenario(PAPER, faults=path)
    print(f"\n{path.stem}: {r.outcome} at {r.hil.sim_time_s} s, comp-time {r.comp_time_s} s, "
          f"min clearance {r.min_clearance_m} m, wall {r.hil.wall_time_s} s")
    for f in r.faults:
        print(f"  {f.fault}: injected {f.injected}; "
              + "; ".join(f"{c.expect} {'ok' if c.ok else 'FAILED'} {c.detail}" for c in f.checks))
    assert [f.fault for f in r.faults] == [f.describe() for f in ff.faults]
    for f in r.faults:
        assert f.injected > 0, f"{f.fault} was never injected"
        assert f.checks and all(c.ok for c in f.checks), f
    checks = r.criteria()
    assert all(c.ok for c in checks), [c for c in checks if not c.ok]
    _evidence(ff, r)
    # the JUnit report of the run: one passing case per criterion, the faults named
    junit = tmp_path / "hil.xml"
    write_junit(junit, r, checks, name=path.stem, wall_s=r.hil.wall_time_s)
    xml = junit.read_text()
    assert 'failures="0"' in xml and all(f.describe() in xml for f in ff.faults)
    # nothing left behind
    pids = list(r.hil.companion_pids.values())
    pids += [p for ps in r.hil.killed_companion_pids.values() for p in ps]
    assert not [p for p in pids if alive(p)]
    assert not [p for p in children() if alive(p)]
    assert not list(runs.iterdir())
    assert open_endpoints() <= before_fds
