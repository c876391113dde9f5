"""The idle-tick rule (``safetaxi.wire.lockstep``): a companion gets a TICK only when it has
something due or MAVLink waiting, and its mocap frames wait for its next TICK. The runs
must be the very same runs as with a TICK to every companion at every tick (``tick_all``):
the same plant trace, outcome, timings and SOC view, with and without faults that wake a
companion off its own schedule (a delayed link's late packets, a restart joining)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("fmpy")
pytest.importorskip("qtm_rt")

from hil.harness import run_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "fixtures" / "scenarios" / "paper_intersection.toml"
FAULTS = ROOT / "fixtures" / "faults"


def _same_run(r) -> tuple:
    d = json.loads(json.dumps(r.to_json()))
    d.pop("solve_ms")  # wall-clock measurements
    h = d.pop("hil")
    links = {k: v for k, v in h["links"].items() if k != "lockstep"}  # the FC, SOC, PPM and QTM counters
    return d, h["trace_sha256"], h["control_steps"], h["sim_time_s"], links


@pytest.mark.parametrize("faults", [None, "soc_link_delay.toml", "companion_kill.toml"])
def test_skipping_idle_ticks_changes_nothing(faults):
    path = FAULTS / faults if faults else None
    every = run_scenario(PAPER, faults=path, tick_all=True)
    idle = run_scenario(PAPER, faults=path)
    assert every.outcome == "completed" and idle.outcome == "completed"
    assert _same_run(idle) == _same_run(every)
    ls_every, ls_idle = every.hil.links.lockstep, idle.hil.links.lockstep
    assert ls_every.ticks_skipped == 0 and ls_every.ticks == ls_idle.ticks
    # most ticks are idle for a companion: 30 Hz odometry and 10 Hz control on a 100 Hz tick
    assert ls_idle.ticks_skipped > 1.5 * ls_idle.ticks_sent, ls_idle
