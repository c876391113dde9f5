"""A long clearance over a slow SOC link: followers in trail get a hold every block, so their
clearances run to a few hundred mission items; with the SOC link delayed 0.2 s each way the
uploads must still bring every aircraft its clearance in a few seconds and the run complete,
as ``simulate`` does (the receiver keeps a window of requests outstanding, not one)."""
from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("fmpy")
pytest.importorskip("qtm_rt")

from hil.harness import run_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CHAIN = ROOT / "fixtures" / "scenarios" / "chain_in_trail.toml"
DELAY = ROOT / "fixtures" / "faults" / "soc_link_delay.toml"


def test_in_trail_clearances_over_a_delayed_soc_link_arrive_and_the_run_completes():
    r = run_scenario(CHAIN, faults=DELAY)
    assert r.outcome == "completed", (r.outcome, r.stuck)
    assert all(f.ok for f in r.faults), r.faults
    assert r.collisions == 0 and r.min_clearance_m > 0
    first_clearance = {a.id: next(t for t, text in a.statustexts if text.startswith("clearance 1 received"))
                       for a in r.aircraft}
    # 203 and 258 items at 0.4 s per round trip: 80 s and more one item at a time
    assert max(first_clearance.values()) < 10.0, first_clearance
    soc = {aid: r.hil.links.aircraft[aid].soc for aid in first_clearance}
    assert all(s["uploads"]["done"] >= 1 for s in soc.values()), soc
