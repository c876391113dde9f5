"""Hostile input into the REAL companion process, in lockstep (``hil.rigs.companion_rig.Rig``):
spoofed unsigned FC heartbeats (issue 13, break 7), malformed and wedging QTM packets
(break 8), and the two rules for leaving a mocap failsafe (operator RESUME; automatic after N
good frames at rest)."""
from __future__ import annotations

import random
import struct

import pytest

from safetaxi.wire.mavlink.clearance import TaxiClearance, Waypoint
from safetaxi.wire.mavlink.dialect import mavlink, resume_command
from hil.rigs.companion_rig import Rig, start_taxiing

AIRCRAFT = Rig.AIRCRAFT
TAXIING, FAILSAFE = 3.0, 6.0


def clearance(rig: Rig) -> TaxiClearance:
    return TaxiClearance(AIRCRAFT, 2, rig.now(), (Waypoint(0, 0, 0.5), Waypoint(4.0, 0, 60.0),
                                                  Waypoint(4.0, 3.0, 90.0)))


def qtm_raw(rig: Rig, data: bytes) -> None:
    rig.qtm.call(lambda: rig.qtm.server.send_raw(data))


def packet(ptype: int, payload: bytes, size: int | None = None) -> bytes:
    return struct.pack("<II", 8 + len(payload) if size is None else size, ptype) + payload


@pytest.fixture
def make_rig(tmp_path):
    rigs = []

    def make(**kw) -> Rig:
        r = Rig(tmp_path / f"rig{len(rigs)}", **kw)
        rigs.append(r)
        return r

    (tmp_path / "rig0").mkdir()
    (tmp_path / "rig1").mkdir()
    try:
        yield make
    finally:
        for r in rigs:
            r.close()


def test_spoofed_fc_heartbeats_and_malformed_mocap_change_nothing_and_a_wedge_is_seen(make_rig):
    rig = make_rig()
    rig.start()
    rig.tick(50)
    start_taxiing(rig, clearance(rig))
    rig.tick(10)

    # break 7: 3,000 unsigned FC heartbeats flipping armed and mode -> refused, no relay per change
    since = len(rig.soc.got)
    spoof = [mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                               0 if i % 2 else mavlink.MAV_MODE_FLAG_SAFETY_ARMED, i % 30, 4, 3)
             for i in range(3000)]
    for k in range(50):  # one second of simulation time
        rig.tick(1, before=lambda k=k: [rig.fc.send_unsigned(m) for m in spoof[60 * k:60 * (k + 1)]])
    rig.tick(10)
    texts = [m.text for m in rig.soc.of("STATUSTEXT", since)]
    assert not [t for t in texts if t.startswith(("FC armed", "FC disarmed", "FC mode"))], texts
    assert len(texts) <= 8, texts  # the rejection summary (in chunks), at most once a second
    assert "HEARTBEAT unsigned" in "".join(texts), texts
    assert rig.state() == TAXIING and rig.soc.nvf("sig_rej")[-1] >= 3000

    # break 8: a packet of an unknown type and 1,500 fuzzed packets (fixed seed) on the mocap stream
    rng = random.Random(8)
    bad = [packet(42, b"\x00" * 12)] + [packet(rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 77]),
                                               rng.randbytes(rng.randrange(0, 120))) for _ in range(1500)]
    states = []
    for k in range(50):
        rig.tick(1, before=lambda k=k: qtm_raw(rig, b"".join(bad[30 * k:30 * (k + 1) + (1 if k == 49 else 0)])))
        states.append(rig.state())
    rig.tick(10)
    assert set(states) == {TAXIING}, states  # never a failsafe: the stream was not lost
    assert "reconnecting" not in rig.stderr_text()

    # a legal size the stream never completes (16 MiB): no more frames while "connected" ->
    # mocap_stale failsafe at once, and the frame clock finds the wedge and reconnects
    rig.tick(1, before=lambda: qtm_raw(rig, packet(3, b"\x00" * 8, size=16 * 2**20)))
    assert rig.tick_until(lambda: rig.state() == FAILSAFE, 40)
    assert rig.tick_until(lambda: "mocap stream wedged" in rig.stderr_text(), 3000), rig.stderr_text()[-2000:]
    assert rig.tick_until(lambda: rig.stderr_text().count("mocap connected") >= 2, 500)
    # rule "operator resume" (the default, mocap_recover_frames = 0): still stopped with good frames ...
    rig.tick(100)
    assert rig.state() == FAILSAFE
    # ... until the operator resumes
    rig.tick(1, before=lambda: rig.soc.send(resume_command(AIRCRAFT)))
    assert rig.tick_until(lambda: rig.state() == TAXIING, 20)
    assert rig.proc.poll() is None
    assert rig.stop() == 0, rig.stderr_text()[-2000:]


def test_mocap_failsafe_ends_by_itself_after_n_good_frames_at_rest(make_rig):
    rig = make_rig(overrides={"failsafe": {"mocap_recover_frames": 25}})
    rig.start()
    rig.tick(50)
    start_taxiing(rig, clearance(rig))
    rig.tick(10)
    rig.pose = lambda t: None  # the own body occluded for 0.6 s
    assert rig.tick_until(lambda: rig.state() == FAILSAFE, 40)
    rig.tick(15)
    since = len(rig.soc.got)
    rig.pose = lambda t: (0.0, 0.0)  # back, at rest
    rig.tick(20)  # 20 good frames: not yet
    assert rig.state() == FAILSAFE
    assert rig.tick_until(lambda: rig.state() == TAXIING, 30)  # no RESUME was sent
    assert any("leaving failsafe" in m.text for m in rig.soc.of("STATUSTEXT", since))
    assert rig.stop() == 0, rig.stderr_text()[-2000:]
