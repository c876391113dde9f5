"""Failsafes, runtime assurance, restart and bad input of the REAL companion
process (``python -m companion``), in lockstep: the test owns simulation time
(``hil.rigs.companion_rig.Rig``: QtmServer, PtyPpmConverter, signed FC / SOC pymavlink
peers, ``LockstepDriver``), so no sleep decides an outcome; every wait is a
bounded number of ticks (20 ms of simulation time each) or a bounded wall wait.

Telemetry used: ``NAMED_VALUE_FLOAT state`` (0 waiting_for_mocap, 1 ready,
2 cleared, 3 taxiing, 4 holding, 5 arrived, 6 failsafe), ``fallbacks``,
``ra_brakes``; the converter's channel values (TAERM) for the safe command
``(1000, 1500, 1500, 1500, 2000)``: throttle idle, rudder neutral.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from safetaxi.wire.mavlink.clearance import IntersectionSlot, TaxiClearance, Waypoint
from safetaxi.wire.mavlink.dialect import CMD_PAUSE_CONTINUE, mavlink, resume_command
from hil.rigs.companion_rig import GEO, IDENTITY, Rig, approve, download, start_taxiing, upload
from safetaxi.constants import RIG_TICK_US

AIRCRAFT = Rig.AIRCRAFT
TICK_S = RIG_TICK_US / 1e6
DT = 0.1  # control period
TELEMETRY_S = 0.1  # state NAMED_VALUE_FLOAT period
IDLE, NEUTRAL = 1000, 1500
WALL_LIMIT_S = 40.0  # per test, bounded


@pytest.fixture
def make_rig(tmp_path):
    rigs: list[Rig] = []

    def make(**kw) -> Rig:
        r = Rig(tmp_path, **kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


def clearance(rig: Rig, cid: int = 2) -> TaxiClearance:
    epoch = rig.now()
    return TaxiClearance(AIRCRAFT, cid, epoch, (Waypoint(0, 0, 0.5), Waypoint(4.0, 0, 12.0),
                                                Waypoint(4.0, 3.0, 21.0)))


def taxiing(rig: Rig, cid: int = 2) -> None:
    rig.start()
    rig.tick(50)
    assert rig.state() == 1.0, (rig.soc.nvf("state")[-3:], rig.stderr_text())
    start_taxiing(rig, clearance(rig, cid))
    n = len(rig.throttles)
    rig.tick(15)
    assert max(rig.throttles[n:]) > IDLE, rig.throttles[n:]


def safe(rig: Rig) -> bool:
    ch = rig.channels()
    return ch[0] == IDLE and ch[3] == NEUTRAL


def resume(rig: Rig) -> int | None:
    """A signed RESUME; the COMMAND_ACK result (same tick), None if none came."""
    since = len(rig.soc.got)
    rig.tick(1, before=lambda: rig.soc.send(resume_command(AIRCRAFT)))
    acks = rig.soc.acks(CMD_PAUSE_CONTINUE, since)
    return acks[0].result if acks else None


def log_records(rig: Rig, topic: str) -> list[dict]:
    from safetaxi.files.flightlog import read_messages

    out = []
    for path in sorted(Path(rig.tmp / "log").glob("*.mcap")):
        for _s, ch, m in read_messages(str(path)):
            if ch.topic == topic:
                out.append(json.loads(m.data))
    return out


# ------------------------------------------------------------------ links
def test_fc_link_lost_safe_stop_until_resume(make_rig):
    wall0 = time.monotonic()
    rig = make_rig()
    taxiing(rig)
    # the FC's last heartbeat: the last tick whose k is a multiple of 25
    since = len(rig.soc.got)
    rig.fc_alive = False
    t_last = (rig.k - rig.k % 25) * TICK_S
    assert rig.tick_until(lambda: rig.state() == 6.0, 150), rig.soc.nvf("state")[-5:]
    t_failsafe = rig.k * TICK_S
    # fc_timeout_s 1.5, detected at the next control step, seen in the next telemetry
    assert 1.5 < t_failsafe - t_last <= 1.5 + DT + TELEMETRY_S + 2 * TICK_S, t_failsafe - t_last
    texts = rig.soc.texts(since)
    assert any("fc_lost" in t for t in texts), texts
    rig.tick(3)
    assert safe(rig), rig.channels()
    # the FC comes back: still stopped (latched) until an operator resumes
    rig.fc_alive = True
    n = len(rig.throttles)
    rig.tick(60)
    assert rig.state() == 6.0 and all(t == IDLE for t in rig.throttles[n:])
    assert resume(rig) == mavlink.MAV_RESULT_ACCEPTED
    assert rig.tick_until(lambda: rig.state() == 3.0, 10)
    assert rig.stop() == 0, rig.stderr_text()
    assert time.monotonic() - wall0 < WALL_LIMIT_S


def test_soc_link_lost_stop_and_hold_until_back_and_resumed(make_rig):
    wall0 = time.monotonic()
    rig = make_rig()
    taxiing(rig)
    since = len(rig.soc.got)
    rig.soc_alive = False
    t_last = (rig.k - rig.k % 25) * TICK_S
    assert rig.tick_until(lambda: rig.state() == 6.0, 250), rig.soc.nvf("state")[-5:]
    assert 3.0 < rig.k * TICK_S - t_last <= 3.0 + DT + TELEMETRY_S + 2 * TICK_S
    assert any("soc_lost" in t for t in rig.soc.texts(since)), rig.soc.texts(since)
    rig.tick(3)
    assert safe(rig)
    # an operator's RESUME while the SOC is still lost is refused for now
    assert resume(rig) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    rig.tick(10)
    assert rig.state() == 6.0 and safe(rig)
    # the SOC returns: the aircraft keeps holding (no RESUME yet)
    rig.soc_alive = True
    n = len(rig.throttles)
    rig.tick(75)
    assert rig.state() == 6.0 and all(t == IDLE for t in rig.throttles[n:])
    # ... until the operator resumes
    assert resume(rig) == mavlink.MAV_RESULT_ACCEPTED
    assert rig.tick_until(lambda: rig.state() == 3.0, 10)
    n = len(rig.throttles)
    rig.tick(15)
    assert max(rig.throttles[n:]) > IDLE
    assert rig.stop() == 0, rig.stderr_text()
    assert time.monotonic() - wall0 < WALL_LIMIT_S


# ------------------------------------------------------------------ controller
def _approve_until_failsafe(rig) -> list[str]:
    """Start, upload and approve a clearance, then tick until the state is failsafe (6);
    returns the STATUSTEXTs since the approval."""
    rig.start()
    rig.tick(50)
    up = upload(rig, clearance(rig))
    assert up.done, up.error
    rig.tick(5)
    since = len(rig.soc.got)
    approve(rig)
    assert rig.tick_until(lambda: rig.state() == 6.0, 50), rig.soc.nvf("state", since)
    return rig.soc.texts(since)


def test_solver_failure_safe_stop_counted_in_telemetry(make_rig):
    """A solver budget no solve can meet (1 us): every step falls back to braking;
    solver_fail_limit (3) consecutive brakes -> failsafe ``solver``."""
    rig = make_rig(overrides={"controller": {"deadline_s": 1e-6}})
    texts = _approve_until_failsafe(rig)
    assert any("safe stop" in t and "solver" in t for t in texts), texts
    assert any("failsafe" in t and "solver" in t for t in texts), texts
    rig.tick(10)
    assert safe(rig)
    assert max(rig.throttles[-60:]) == IDLE  # it never drove on a failed solve
    assert rig.soc.nvf("fallbacks")[-1] >= 3  # counted in telemetry
    assert rig.stop() == 0


def test_missed_step_deadline_safe_stop(make_rig):
    """A control step longer than ``step_deadline_s`` (1 us here: every one) -> failsafe ``deadline``."""
    rig = make_rig(overrides={"failsafe": {"step_deadline_s": 1e-6}})
    texts = _approve_until_failsafe(rig)
    assert any("safe stop" in t and "deadline" in t for t in texts), texts
    rig.tick(5)
    assert safe(rig)
    # not latched: it stops while steps miss their deadline (every one, here), and would
    # recover on the next step that meets it
    assert rig.stop() == 0
    status = log_records(rig, "/status")
    assert any("deadline" in s["causes"] for s in status)
    assert not any("deadline" in s["latched"] for s in status)


def test_missed_step_deadline_counted_in_telemetry(make_rig):
    rig = make_rig(overrides={"failsafe": {"step_deadline_s": 1e-6}})
    rig.start()
    rig.tick(50)
    assert upload(rig, clearance(rig)).done
    rig.tick(5)
    approve(rig)
    assert rig.tick_until(lambda: rig.state() == 6.0, 50)
    rig.tick(10)
    assert rig.soc.nvf("deadlines") and rig.soc.nvf("deadlines")[-1] >= 1


# ------------------------------------------------------------------ the safety net
def test_the_safety_net_brakes_before_a_tracked_body(make_rig):
    """The MPC is made blind to obstacles (``capacity = 0``) so only the
    independent safety net (run-time assurance) stands between the aircraft and
    a tracked body (``box``, r = 0.2 m) 1.2 m ahead on its route. The mocap pose
    rolls forward at 0.4 m/s: the net must brake (throttle idle) before h < 0
    (the body's r + d_safe), report it (STATUSTEXT, ``ra_brakes``) and not brake
    while the body is far."""
    rig = make_rig(overrides={"controller": {"capacity": 0}})
    box = (1.2, 0.0)
    rig.others = lambda t: {"box": ((box[0] * 1000, box[1] * 1000, 0.0), IDENTITY),
                            "stranger": ((-5000.0, 0.0, 0.0), IDENTITY)}
    go: list[float] = []
    rig.pose = lambda t: (0.4 * (t - go[0]) if go else 0.0, 0.0)
    taxiing(rig)
    go.append(rig.now())
    since = len(rig.soc.got)
    first = None
    for _ in range(150):
        rig.tick(1)
        if first is None and rig.soc.nvf("ra_brakes", since) and rig.soc.nvf("ra_brakes", since)[-1] >= 1:
            first = rig.now()
            break
    assert first is not None, (rig.soc.texts(since), rig.soc.nvf("ra_brakes")[-3:])
    x = 0.4 * (first - go[0])
    gap = (box[0] - x) - (0.2 + 0.35)  # beyond the D-CBF radius r_box + d_safe
    assert 0.0 < gap < 0.6, (x, gap)  # braked before h < 0, not while far away
    assert any("safety net: box" in t for t in rig.soc.texts(since)), rig.soc.texts(since)
    rig.tick(2)
    assert safe(rig), rig.channels()
    assert rig.state() == 3.0  # a per-command override: no state change
    assert rig.stop() == 0
    ctl = log_records(rig, "/controller")
    braked = [c for c in ctl if not c["net_safe"]]
    assert braked and all("box" in c["obstacles"] for c in braked)
    assert any(c["source"] == "mpc" for c in braked)  # the MPC would have driven on


def test_waiting_at_rest_for_a_body_it_cannot_avoid_is_no_solver_failsafe(make_rig):
    """The aircraft stands (its mocap pose stays put) while a tracked body (``box``, r = 0.2 m)
    comes at it head-on at 0.3 m/s and stops 0.8 m off: the constant-velocity prediction brings
    it inside the D-CBF radius, no input of an aircraft that cannot reverse keeps h, and every
    solve is infeasible. It brakes at rest, which is the safe answer, so that is no solver
    failure: no failsafe, and it is still taxiing once the body stops."""
    rig = make_rig()
    rig.pose = lambda t: (0.0, 0.0)
    come: list[float] = []

    def box_x(t: float) -> float:
        return max(2.0 - 0.3 * (t - come[0]), 0.8) if come else 2.0

    rig.others = lambda t: {"box": ((box_x(t) * 1000, 0.0, 0.0), IDENTITY),
                            "stranger": ((-5000.0, 0.0, 0.0), IDENTITY)}
    taxiing(rig)
    since = len(rig.soc.got)
    come.append(rig.now())
    rig.tick(int(6.0 / TICK_S))  # the box comes 1.2 m in 4 s, then stands
    states = rig.soc.nvf("state", since)
    assert states and 6.0 not in states, states
    assert rig.state() == 3.0
    assert not any("failsafe" in t for t in rig.soc.texts(since)), rig.soc.texts(since)
    assert rig.stop() == 0
    brakes = [c for c in log_records(rig, "/controller") if c["source"] == "brake"]
    assert len(brakes) >= 3, len(brakes)  # enough brakes in a row to trip it, were they failures
    assert log_records(rig, "/status")[-1]["waits"] >= 3  # counted as waits


# ------------------------------------------------------------------ restart
def test_restart_after_kill_comes_up_holding(make_rig):
    wall0 = time.monotonic()
    rig = make_rig()
    taxiing(rig)
    rig.tick(1)
    since = len(rig.soc.got)
    rig.restart(kill=True)  # kill -9, then the same config and state directory
    assert rig.tick_until(lambda: rig.state() is not None and len(rig.soc.nvf("state", since)) > 0, 25)
    assert rig.soc.nvf("state", since)[0] == 4.0  # holding from its first telemetry on
    assert any("restart" in t and "holding" in t for t in rig.soc.texts(since)), rig.soc.texts(since)
    n = len(rig.throttles)
    # a stale approval (no request outstanding) does not move it
    approve(rig)
    rig.tick(100)
    assert all(t == IDLE for t in rig.throttles[n:]) and rig.state() == 4.0
    # RESUME ends the hold, but nothing of the old clearance is kept: ready, still idle
    assert resume(rig) == mavlink.MAV_RESULT_ACCEPTED
    rig.tick(10)
    assert rig.state() == 1.0 and safe(rig)
    dl = download(rig)
    assert dl.done and not dl.items  # no clearance held
    # only a fresh clearance and a fresh approval move it again
    up = upload(rig, clearance(rig, 7))
    assert up.done, up.error
    rig.tick(20)
    assert rig.state() == 2.0 and all(t == IDLE for t in rig.throttles[n:])
    approve(rig)
    assert rig.tick_until(lambda: rig.state() == 3.0, 20)
    n = len(rig.throttles)
    rig.tick(15)
    assert max(rig.throttles[n:]) > IDLE
    assert rig.stop() == 0, rig.stderr_text()
    assert time.monotonic() - wall0 < WALL_LIMIT_S


# ------------------------------------------------------------------ bad input
def test_clearance_with_slot_in_the_past_is_refused_and_state_kept(make_rig):
    rig = make_rig()
    taxiing(rig, cid=2)
    since = len(rig.soc.got)
    now = rig.now()
    # the route itself is in the future, its intersection slot ended 5 s ago
    late = TaxiClearance(AIRCRAFT, 3, now - 10.0, (Waypoint(0, 0, 10.5), Waypoint(4.0, 0, 22.0)),
                         (IntersectionSlot(1, 0.0, 5.0),))
    up = upload(rig, late)
    assert up.failed and up.result not in (None, mavlink.MAV_MISSION_ACCEPTED), (up.result, up.error)
    acks = rig.soc.of("MISSION_ACK", since)
    assert acks and acks[-1].type != mavlink.MAV_MISSION_ACCEPTED
    texts = rig.soc.texts(since)
    assert any("clearance rejected" in t for t in texts), texts
    assert any("past" in t for t in texts), texts
    # state kept: still taxiing on clearance 2, still driving
    assert rig.state() == 3.0
    n = len(rig.throttles)
    rig.tick(10)
    assert max(rig.throttles[n:]) > IDLE and rig.state() == 3.0
    from safetaxi.wire.mavlink.clearance import ClearanceCodec

    dl = download(rig)
    assert dl.done and ClearanceCodec(GEO).decode(dl.items).clearance_id == 2
    assert rig.proc.poll() is None
    assert rig.stop() == 0


def test_unknown_mocap_bodies_are_ignored(make_rig):
    """``stranger`` is a 6D body QTM streams but the config does not list: it is
    not an obstacle, even right in front of the aircraft."""
    rig = make_rig()
    rig.others = lambda t: {"box": ((8000.0, 8000.0, 0.0), IDENTITY),
                            "stranger": ((300.0, 0.0, 0.0), IDENTITY)}  # 0.3 m ahead
    taxiing(rig)
    n = len(rig.throttles)
    rig.tick(50)
    assert rig.state() == 3.0 and max(rig.throttles[n:]) > IDLE
    assert rig.soc.nvf("ra_brakes")[-1] == 0.0
    assert rig.stop() == 0
    ctl = log_records(rig, "/controller")
    assert ctl and all("stranger" not in c["obstacles"] for c in ctl)
    assert any("box" in c["obstacles"] for c in ctl)
    assert "stranger" in rig.stderr_text()  # "mocap connected: bodies [...]"


def test_unknown_mocap_bodies_are_counted(make_rig):
    rig = make_rig()
    rig.start()
    rig.tick(60)
    assert rig.stop() == 0
    status = log_records(rig, "/status")
    assert status and status[-1].get("mocap_ignored", {}).get("stranger", 0) > 0
