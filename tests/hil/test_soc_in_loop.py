"""The real SOC in the HIL loop (``soc="real"``): the SOC process on the lockstep
clock plans the paper scenario from the four companions' clearance requests,
uploads the clearances and approves them; the run completes as planned, is
reproducible, and the SOC's audit trail holds the whole exchange. Operator
commands from a fault file go through the console's HTTP API and the SOC-link
faults through the relay in front of the real SOC."""
from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("fmpy")
pytest.importorskip("aiohttp")

from hil.harness import run_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "fixtures" / "scenarios" / "paper_intersection.toml"
FAULTS = ROOT / "fixtures" / "faults"
AIRCRAFT = ["nv1", "nv2", "nv3", "nv4"]


def test_paper_scenario_planned_and_approved_by_the_real_soc():
    r = run_scenario(PAPER, soc="real", auto_approve=True)
    assert r.outcome == "completed", r.outcome
    assert all(c.ok for c in r.criteria()), [c for c in r.criteria() if not c.ok]
    soc = r.soc
    # the SOC planned all four as one batch (Alg. 1's order) and the aircraft crossed in that order
    assert r.planned_order["X1"][:2] == ["nv2", "nv1"]  # the SOC's plan (re-timed: the order stays)
    assert r.passing_order == {"X1": ["nv2", "nv1", "nv3", "nv4"]}  # the paper's, on the plants
    rows = soc.audit_rows
    # four requests, four clearances, then the amendments of each re-plan: every plan went up and
    # was decided (the amendments by policy), each approval commanded
    assert rows["request"] == 4 and rows["plan"] == rows["upload"] == rows["decision"] >= 4, rows
    assert sorted(a for o, a, c in soc.decisions if o == "auto" and c == "approve") == AIRCRAFT
    assert len([c for o, _a, c in soc.decisions if o == "auto" and c == "amend"]) == rows["plan"] - 4
    assert rows["command"] >= 4
    assert "conflict" not in soc.alerts
    assert soc.exit_code == 0
    assert r.hil.deadline_misses == 0
    # every aircraft was seen cleared, then taxiing, through the SOC link (the run ends on the
    # plant truth's arrival, before the last one's telemetry says so)
    for a in r.aircraft:
        names = [s for _t, s in a.states]
        assert names.index("cleared") < names.index("taxiing"), (a.id, names)
        assert a.states[names.index("taxiing")][0] >= 0.0  # not before the planned start
    # lockstep with the SOC in it is still deterministic
    again = run_scenario(PAPER, soc="real", auto_approve=True)
    assert again.hil.trace_sha256 == r.hil.trace_sha256
    assert again.soc.plan_epoch_unix == soc.plan_epoch_unix


@pytest.mark.parametrize("fault_file", ["operator_hold.toml", "soc_link_cut.toml", "companion_kill.toml"])
def test_faults_through_the_real_soc(fault_file):
    r = run_scenario(PAPER, soc="real", auto_approve=True, faults=FAULTS / fault_file)
    bad = [c for c in r.criteria() if not c.ok]
    assert not bad, bad
    assert all(f.injected > 0 and f.ok for f in r.faults), r.faults
    cmds = r.soc.commands
    assert cmds and all(c.status == 200 for c in cmds), cmds  # the console API accepted the operator's commands
    assert r.soc.audit_rows["command"] >= 4 + len(cmds)  # 4 approvals + the scripted commands
    if fault_file == "companion_kill.toml":
        # the restarted nv2 asked again from mid-route: the SOC planned the rest of its route
        assert r.soc.audit_rows["request"] == 5 and r.outcome == "completed"
        assert not {"planning_failed", "upload_failed"} & set(r.soc.alerts), r.soc.alerts
        names = [n for _t, n in next(a for a in r.aircraft if a.id == "nv2").states]
        assert names[names.index("holding"):][:4] == ["holding", "ready", "cleared", "taxiing"], names
    if fault_file == "soc_link_cut.toml":
        soc_link = r.hil.links.aircraft["nv3"].soc
        assert soc_link["dropped_in"] > 0 and soc_link["dropped_out"] > 0
