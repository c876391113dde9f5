"""The taxi state machine and the clearance -> reference helper (pure, ManualClock times)."""
from __future__ import annotations

import numpy as np
import pytest

from safetaxi.wire.mavlink.clearance import ClearanceHold, TaxiClearance, Waypoint
from safetaxi.wire.mavlink.dialect import TaxiCommand, mavlink
from companion.taxi import (ACCEPTED, DENIED, TEMPORARILY_REJECTED, TaxiState, TaxiStateMachine, amended_route,
                            clearance_reference)

EPOCH = 1_700_000_000.0
WPS = (Waypoint(0, 0, 1.0), Waypoint(4.0, 0, 12.0), Waypoint(4.0, 3.0, 21.0))


def plan(cid: int = 5, wps=WPS, holds=(), amends=None):
    return clearance_reference(TaxiClearance(1, cid, EPOCH, wps, (), holds, amends), length=0.5, phi_max=np.pi / 6,
                               speed=0.4, accel=0.5, dt=0.1)


def machine(**kw) -> TaxiStateMachine:
    return TaxiStateMachine(system_id=1, request_interval_s=5.0, **kw)


def ready(m: TaxiStateMachine, t: float) -> None:
    m.update(t, mocap_ok=True)


def test_reference_follows_planned_times():
    p = plan()
    ref = p.reference
    assert p.t_start == pytest.approx(EPOCH + 1.0)
    for w in WPS:
        x = ref.window(EPOCH + w.t, 0)[0]
        on_route = p.route.points_at([p.route.project(np.array([w.east, w.north]))])[0]  # corners rounded
        assert np.hypot(*(x[:2] - on_route)) < 0.05
    assert ref.window(EPOCH + 0.5, 0)[0][3] == 0.0  # before the slot: at rest at the start
    assert np.allclose(ref.states[-1, :2], [4.0, 3.0], atol=1e-6) and ref.states[-1, 3] == pytest.approx(0, abs=1e-6)
    assert np.all(np.diff(ref.states[:, 3]) < 0.1 + 1e-9)  # |accel| <= 1 m/s^2 at dt 0.1


def test_waiting_ready_request_cleared_approval_taxiing():
    m = machine(now=0.0)
    assert m.state is TaxiState.WAITING_FOR_MOCAP
    assert not m.request_due(0.0)  # no pose, no request
    ready(m, EPOCH)
    assert m.state is TaxiState.READY
    assert m.request_due(EPOCH) and not m.request_due(EPOCH + 1) and m.request_due(EPOCH + 5)
    m.on_clearance(plan(), EPOCH + 0.2)
    assert m.state is TaxiState.CLEARED and not m.moving
    m.update(EPOCH + 3.0, mocap_ok=True)
    assert m.state is TaxiState.CLEARED  # never moves without approval, slot or not
    assert m.request_due(EPOCH + 3.0)  # asks for approval at once after a new clearance
    m.on_clearance_ack(ACCEPTED, 60, EPOCH + 3.1)
    assert m.state is TaxiState.TAXIING and m.moving
    assert any("2.1 s late" in e.text for e in m.drain_events())
    # approval came 2.1 s after the start time: the reference starts from rest where the aircraft
    # is and goes on at the timing law (never faster than the operating speed, no racing to catch
    # up; the SOC re-plans a late aircraft)
    ref = m.reference(EPOCH + 3.1, 0.0, 0.0)
    assert ref.progress(EPOCH + 3.1)[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
    s8 = ref.progress(EPOCH + 8.1)[0]
    assert m.plan.reference.progress(EPOCH + 6.0)[0] - 0.05 <= s8 <= 0.4 * 5.0
    assert s8 < m.plan.reference.progress(EPOCH + 8.1)[0] - 0.5  # not where the plan would have been by now


def test_approval_before_upload_and_slot_wait():
    m = machine()
    ready(m, EPOCH - 10)
    assert m.request_due(EPOCH - 10)
    m.on_clearance_ack(ACCEPTED, 30, EPOCH - 9)
    assert m.state is TaxiState.READY
    m.on_clearance(plan(), EPOCH - 5)
    assert m.approved and m.state is TaxiState.CLEARED  # approved, awaiting the slot
    m.update(EPOCH + 0.9, mocap_ok=True)
    assert m.state is TaxiState.CLEARED
    m.update(EPOCH + 1.0, mocap_ok=True)
    assert m.state is TaxiState.TAXIING
    assert m.reference(EPOCH + 1.0, 0.0, 0.0) is m.plan.reference  # on time: the plan's own timing


def test_ack_without_request_and_expired_approval_and_rejections():
    m = machine()
    ready(m, EPOCH)
    m.on_clearance_ack(ACCEPTED, 60, EPOCH)  # nothing outstanding: ignored
    assert not m.approved and m._pending_approval_until is None
    assert m.request_due(EPOCH)
    m.on_clearance_ack(TEMPORARILY_REJECTED, 4, EPOCH + 0.1)
    assert any("temporarily rejected" in e.text for e in m.drain_events())
    assert m.request_due(EPOCH + 5.1)
    m.on_clearance_ack(ACCEPTED, 2, EPOCH + 5.2)
    m.update(EPOCH + 8, mocap_ok=True)  # validity over before any clearance came
    m.on_clearance(plan(), EPOCH + 8)
    assert not m.approved and m.state is TaxiState.CLEARED


def taxiing() -> TaxiStateMachine:
    m = machine()
    ready(m, EPOCH)
    m.request_due(EPOCH)
    m.on_clearance(plan(), EPOCH)
    m.on_clearance_ack(ACCEPTED, 60, EPOCH + 0.5)
    m.update(EPOCH + 1.0, mocap_ok=True)
    assert m.state is TaxiState.TAXIING
    return m


def test_hold_resume_keeps_timing():
    m = taxiing()
    assert m.on_command(TaxiCommand.HOLD, EPOCH + 3.0) == (ACCEPTED, "holding")
    assert m.state is TaxiState.HOLDING and not m.moving
    m.update(EPOCH + 5.0, mocap_ok=True)
    assert m.state is TaxiState.HOLDING
    assert m.on_command(TaxiCommand.RESUME, EPOCH + 5.0)[0] == ACCEPTED
    assert m.state is TaxiState.TAXIING
    # held for 2 s where the plan had it at EPOCH + 3: it goes on from there, from rest
    s3 = m.plan.reference.progress(EPOCH + 3.0)[0]
    ref = m.reference(EPOCH + 5.0, s3, 0.0)
    assert ref.progress(EPOCH + 5.0)[:2] == pytest.approx((s3, 0.0), abs=1e-6)
    assert ref.progress(EPOCH + 9.0)[0] == pytest.approx(m.plan.reference.progress(EPOCH + 7.0)[0], abs=0.2)
    assert m.on_command(TaxiCommand.RESUME, EPOCH + 5.1)[0] == ACCEPTED  # already taxiing


def test_resume_never_approves():
    m = machine()
    ready(m, EPOCH)
    m.on_clearance(plan(), EPOCH)
    assert m.on_command(TaxiCommand.RESUME, EPOCH + 2)[0] == DENIED
    assert m.state is TaxiState.CLEARED
    ready(machine(), EPOCH)
    assert machine().on_command(TaxiCommand.RESUME, EPOCH)[0] == DENIED


def test_abort_voids_clearance_and_needs_new_one():
    m = taxiing()
    assert m.on_command(TaxiCommand.ABORT, EPOCH + 2)[0] == ACCEPTED
    assert m.state is TaxiState.HOLDING and m.plan is None and not m.approved
    assert not m.request_due(EPOCH + 2)
    assert m.on_command(TaxiCommand.RESUME, EPOCH + 3)[0] == ACCEPTED
    assert m.state is TaxiState.READY and m.request_due(EPOCH + 3)


def test_failsafe_latches_until_cleared_and_resumed():
    m = taxiing()
    m.update(EPOCH + 2, mocap_ok=False, causes={"mocap_stale"})
    assert m.state is TaxiState.FAILSAFE
    assert any(e.severity == mavlink.MAV_SEVERITY_CRITICAL and "mocap_stale" in e.text for e in m.drain_events())
    assert m.on_command(TaxiCommand.RESUME, EPOCH + 2.1)[0] == TEMPORARILY_REJECTED
    m.update(EPOCH + 3, mocap_ok=True, causes=())
    assert m.state is TaxiState.FAILSAFE  # cause gone, still latched
    assert m.on_command(TaxiCommand.RESUME, EPOCH + 3.1)[0] == ACCEPTED
    assert m.state is TaxiState.TAXIING


def test_soc_lost_then_back_needs_resume():
    m = taxiing()
    m.update(EPOCH + 2, mocap_ok=True, causes={"soc_lost"})
    assert m.state is TaxiState.FAILSAFE
    m.update(EPOCH + 6, mocap_ok=True, causes=())
    assert m.state is TaxiState.FAILSAFE
    m.on_command(TaxiCommand.RESUME, EPOCH + 6)
    assert m.moving


def test_new_clearance_revokes_approval():
    m = taxiing()
    m.on_clearance(plan(cid=6), EPOCH + 2)
    assert m.state is TaxiState.CLEARED and not m.approved
    assert m.request_due(EPOCH + 2)
    m.on_clearance_ack(ACCEPTED, 60, EPOCH + 2.5)
    assert m.moving


def test_arrival():
    m = taxiing()
    m.update(EPOCH + 25, mocap_ok=True, at_goal=True)
    assert m.state is TaxiState.ARRIVED and not m.request_due(EPOCH + 25)
    m.update(EPOCH + 26, mocap_ok=True, causes={"soc_lost"})
    assert m.state is TaxiState.ARRIVED  # arrived: nothing to latch


def test_restart_comes_up_holding():
    m = machine(restarted=True)
    ready(m, EPOCH)
    assert m.state is TaxiState.HOLDING and m.hold_reason == "restart"
    assert not m.request_due(EPOCH)
    assert any("restart" in e.text for e in m.drain_events())
    assert m.on_command(TaxiCommand.RESUME, EPOCH)[0] == ACCEPTED
    assert m.state is TaxiState.READY and not m.approved and m.plan is None


def test_state_codes_are_stable():
    assert [s.code for s in TaxiState] == list(range(7))
    assert TaxiState.TAXIING.code == 3 and TaxiState.FAILSAFE.code == 6


HOLD = ClearanceHold(0, 2.0, 0.0, 6.5, 3)  # stop short of (2, 0) until aircraft 3 is past


def taxiing_with_a_hold() -> TaxiStateMachine:
    m = machine()
    ready(m, EPOCH)
    m.request_due(EPOCH)
    m.on_clearance(plan(holds=(HOLD,)), EPOCH)
    m.on_clearance_ack(ACCEPTED, 60, EPOCH + 0.5)
    m.update(EPOCH + 1.0, mocap_ok=True)
    return m


def test_it_stops_at_a_hold_until_released_and_then_goes_on():
    m = taxiing_with_a_hold()
    (h,) = m.plan.holds
    assert h.s == pytest.approx(2.0, abs=0.02) and h.t_plan == pytest.approx(EPOCH + 6.5)
    t, ref = EPOCH + 1.0, None
    while t < EPOCH + 20.0:  # no release: the reference comes to rest short of the hold
        ref = m.reference(t, 0.0, 0.0)
        t += 0.1
    s_end, v_end, _a = ref.progress(t)
    assert v_end == 0.0 and h.s - 0.1 < s_end <= h.s + 1e-6 and m.holding_for() == 3
    assert m.on_release(4, 0, t) == (DENIED, "release for clearance 4, the clearance held is 5")
    assert m.on_release(5, 7, t)[0] == DENIED
    assert m.on_release(5, 0, t) == (ACCEPTED, "hold 0 released")
    ref = m.reference(t + 0.1, s_end, 0.0)
    assert ref.progress(t + 6.0)[0] > h.s + 1.0 and m.holding_for() is None


def test_an_amendment_on_the_route_keeps_the_approval_and_takes_its_holds():
    m = taxiing_with_a_hold()
    new = TaxiClearance(1, 6, EPOCH, (Waypoint(1.0, 0, 4.0), Waypoint(4.0, 0, 12.0), Waypoint(4.0, 3.0, 21.0)), (),
                        (ClearanceHold(2, 3.0, 0.0, 9.0, 4),), amends=5)
    pr = amended_route(m.plan, new, clock_offset=0.0, progress=1.0)
    assert [(h.index, round(h.s, 1)) for h in pr.holds] == [(2, 3.0)]
    m.on_amendment(pr, EPOCH + 3.0, 1.0, 0.4)
    assert m.approved and m.state is TaxiState.TAXIING and m.plan.clearance.clearance_id == 6
    assert m.on_release(5, 0, EPOCH + 3.1)[0] == DENIED and m.on_release(6, 2, EPOCH + 3.1)[0] == ACCEPTED
    with pytest.raises(ValueError, match="amends clearance 5, the clearance held is 6"):
        amended_route(m.plan, new, clock_offset=0.0, progress=1.0)
    off = TaxiClearance(1, 7, EPOCH, (Waypoint(1.0, 0.5, 4.0), Waypoint(4.0, 3.0, 21.0)), amends=6)
    with pytest.raises(ValueError, match="waypoint 0 is 0.50 m off the route held"):
        amended_route(m.plan, off, clock_offset=0.0, progress=1.0)


def test_a_reroute_holds_replaces_the_clearance_and_goes_only_after_its_approval():
    """The SOC's reroute of a taxiing aircraft (soc/operations.py): HOLD, the new clearance, then
    RESUME once it is in; the aircraft stays stopped until it asks and the approval comes."""
    m = machine(now=0.0)
    ready(m, EPOCH)
    assert m.request_due(EPOCH)
    m.on_clearance(plan(), EPOCH + 0.2)
    m.on_clearance_ack(ACCEPTED, 60, EPOCH + 1.0)
    m.update(EPOCH + 2.0, mocap_ok=True)
    assert m.moving
    assert m.on_command(TaxiCommand.HOLD, EPOCH + 2.1)[0] == ACCEPTED and not m.moving
    rerouted = (Waypoint(2.0, 0, 2.0), Waypoint(2.0, -3.0, 12.0))
    m.on_clearance(plan(cid=9, wps=rerouted), EPOCH + 2.5)
    m.update(EPOCH + 3.0, mocap_ok=True)
    assert m.state is TaxiState.HOLDING and not m.request_due(EPOCH + 3.0)  # held: it does not ask
    m.on_clearance_ack(ACCEPTED, 60, EPOCH + 3.1)  # an approval it did not ask for (auto-approval) is ignored
    m.update(EPOCH + 3.2, mocap_ok=True)
    assert not m.moving
    assert m.on_command(TaxiCommand.RESUME, EPOCH + 3.5)[0] == ACCEPTED
    m.update(EPOCH + 4.0, mocap_ok=True)
    assert m.state is TaxiState.CLEARED and not m.moving  # the new clearance is not approved yet
    assert m.request_due(EPOCH + 4.0)
    m.on_clearance_ack(ACCEPTED, 60, EPOCH + 4.2)
    m.update(EPOCH + 4.3, mocap_ok=True)
    assert m.moving and m.plan.clearance.clearance_id == 9
