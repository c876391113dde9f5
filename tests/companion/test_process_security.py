"""MAVLink 2 signing of the REAL companion process, in lockstep (``hil.rigs.companion_rig.Rig``).

A command from the SOC signed with the wrong key, a replayed signed command
(the captured bytes of one the companion accepted, re-sent unchanged) and a
MAVLink 1 command are rejected -- no COMMAND_ACK, no effect -- and counted
(``NAMED_VALUE_FLOAT sig_rej``, the flight log's ``/signing`` per reason, a
log line naming the reason). The last signing timestamps persist across a
``kill -9``: a command captured before the restart and replayed after it is
rejected, and the companion's own outgoing timestamps never go backwards (the
peers, which keep their replay tables, keep accepting its packets).
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from safetaxi.wire.mavlink.clearance import TaxiClearance, Waypoint
from safetaxi.wire.mavlink.dialect import CMD_PAUSE_CONTINUE, hold_command, mavlink, resume_command
from safetaxi.wire.mavlink.signing import RejectReason
from hil.rigs.companion_rig import Rig, start_taxiing

AIRCRAFT = Rig.AIRCRAFT
COMPANION_STREAM = (1, AIRCRAFT, 191)  # (link id, system, component) of the companion's signed packets


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def clearance(rig: Rig) -> TaxiClearance:
    return TaxiClearance(AIRCRAFT, 2, rig.now(), (Waypoint(0, 0, 0.5), Waypoint(4.0, 0, 12.0),
                                                  Waypoint(4.0, 3.0, 21.0)))


def sig_rej(rig: Rig, since: int = 0) -> float:
    v = rig.soc.nvf("sig_rej", since)
    assert v, "no sig_rej telemetry"
    return v[-1]


def pause_acks(rig: Rig, since: int) -> list:
    return rig.soc.acks(CMD_PAUSE_CONTINUE, since)


def rejected_by_reason(rig: Rig) -> dict[str, int]:
    """The SOC link's rejection counts per reason, from the last ``/signing`` record."""
    from safetaxi.files.flightlog import read_messages

    last = None
    for path in sorted(Path(rig.tmp / "log").glob("*.mcap")):
        for _s, ch, m in read_messages(str(path)):
            if ch.topic == "/signing":
                last = json.loads(m.data)
    assert last is not None, "no /signing record in the flight log"
    return last["links"]["soc"]["rejected"]


def send_and_expect_rejected(rig: Rig, send, reason: str) -> None:
    """``send()`` a HOLD that must be rejected: no ACK, still taxiing, counted."""
    rej0 = sig_rej(rig)
    since = len(rig.soc.got)
    err0 = rig.stderr_text().count(f": {reason}:")
    rig.tick(1, before=send)
    rig.tick(10)
    assert not pause_acks(rig, since), [(m.command, m.result) for m in rig.soc.of("COMMAND_ACK", since)]
    assert rig.state() == 3.0
    assert sig_rej(rig) == rej0 + 1
    assert rig.stderr_text().count(f": {reason}:") == err0 + 1, rig.stderr_text()[-2000:]


def test_wrong_key_replay_and_mavlink1_commands_are_rejected(rig: Rig):
    rig.start()
    rig.tick(50)
    start_taxiing(rig, clearance(rig))
    rig.tick(10)

    # 1. signed with another key
    send_and_expect_rejected(rig, lambda: rig.soc.send_wrong_key(hold_command(AIRCRAFT)),
                             RejectReason.BAD_SIGNATURE.value)
    # 2. MAVLink 1 (cannot be signed)
    send_and_expect_rejected(rig, lambda: rig.soc.send_mavlink1(hold_command(AIRCRAFT)),
                             RejectReason.MAVLINK1.value)
    # 3. replay: a correctly signed HOLD is obeyed ...
    since = len(rig.soc.got)
    captured: list[bytes] = []
    rig.tick(1, before=lambda: captured.append(rig.soc.send_captured(hold_command(AIRCRAFT))))
    acks = pause_acks(rig, since)
    assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED
    rig.tick(5)
    assert rig.state() == 4.0
    since = len(rig.soc.got)
    rig.tick(1, before=lambda: rig.soc.send(resume_command(AIRCRAFT)))
    assert pause_acks(rig, since)[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.tick_until(lambda: rig.state() == 3.0, 10)
    # ... and the very same bytes, re-sent, are not
    send_and_expect_rejected(rig, lambda: rig.soc.send_raw(captured[0]), RejectReason.REPLAY.value)

    assert rig.proc.poll() is None
    assert rig.stop() == 0, rig.stderr_text()
    counts = rejected_by_reason(rig)
    assert counts[RejectReason.BAD_SIGNATURE.value] == 1
    assert counts[RejectReason.MAVLINK1.value] == 1
    assert counts[RejectReason.REPLAY.value] == 1


def test_signing_timestamps_persist_across_kill_and_restart(rig: Rig):
    rig.start()
    rig.tick(50)
    # a signed RESUME, accepted (nothing to resume: DENIED, but ACKed = accepted by signing)
    since = len(rig.soc.got)
    captured: list[bytes] = []
    rig.tick(1, before=lambda: captured.append(rig.soc.send_captured(resume_command(AIRCRAFT))))
    assert pause_acks(rig, since), "the signed command was not answered"
    ts_before = rig.soc.conn.mav.signing.stream_timestamps[COMPANION_STREAM]
    assert (rig.tmp / "state" / "signing.json").exists()

    # no SOC packet may reach the new process before the replay: only the
    # persisted per-stream table can then tell the replay from a new stream
    rig.soc_alive = False
    rig.restart(kill=True)  # kill -9 right after: the state must already be on disk
    since = len(rig.soc.got)
    err0 = rig.stderr_text().count(": replay:")
    # the captured pre-restart RESUME, replayed: rejected (it would have ended the hold)
    rig.tick(1, before=lambda: rig.soc.send_raw(captured[0]))
    rig.soc_alive = True
    rig.tick(50)
    assert rig.state() == 4.0  # holding after the unclean stop
    assert not pause_acks(rig, since)
    assert sig_rej(rig, since) >= 1
    err = rig.stderr_text()
    assert err.count(": replay:") == err0 + 1, err[-2000:]
    replay_line = [ln for ln in err.splitlines() if ": replay:" in ln][-1]
    assert "of stream link" in replay_line, replay_line  # judged against the restored stream table
    # our own timestamps went on forwards: the peers (which keep their replay
    # tables across our restart) rejected none of our packets
    ts_after = rig.soc.conn.mav.signing.stream_timestamps[COMPANION_STREAM]
    assert ts_after > ts_before
    assert rig.soc.policy.stats.total_rejected == 0 and rig.fc.policy.stats.total_rejected == 0
    assert rig.soc.of("HEARTBEAT", since)
    # a freshly signed command still works after the restart
    since = len(rig.soc.got)
    rig.tick(1, before=lambda: rig.soc.send(resume_command(AIRCRAFT)))
    acks = pause_acks(rig, since)
    assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.stop() == 0, rig.stderr_text()
