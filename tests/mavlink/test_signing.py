"""Signing policy: key files, state file, and real UDP links with pymavlink."""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time

import pytest

from safetaxi.wire.mavlink import dialect
from safetaxi.wire.mavlink.dialect import mavlink
from safetaxi.wire.mavlink.signing import (
    KeyFileError, LinkState, RejectReason, SigningPolicy, SigningStateError, SigningStateStore,
    UnsignedAllow, fc_link_whitelist, load_key, parse_key, unix_to_signing_timestamp,
)

from .helpers import Links, pump, real

KEY = hashlib.sha256(b"safe-taxi test key").digest()
OTHER_KEY = hashlib.sha256(b"someone else").digest()
AIRCRAFT = 2
SOC = 250


# ------------------------------------------------------------------ keys
def test_key_raw_32_bytes(tmp_path):
    p = tmp_path / "k.bin"
    p.write_bytes(KEY)
    os.chmod(p, 0o600)
    assert load_key(p) == KEY


def test_key_hex_line(tmp_path):
    p = tmp_path / "k.hex"
    p.write_text("  " + KEY.hex().upper() + "\n")
    assert load_key(p) == KEY


def test_key_passphrase_is_sha256_like_mavproxy(tmp_path):
    p = tmp_path / "k.txt"
    p.write_text("correct horse battery staple\n")
    assert load_key(p) == hashlib.sha256(b"correct horse battery staple").digest()


def test_key_32_byte_file_is_raw_even_if_text():
    assert parse_key(b"A" * 32) == b"A" * 32


@pytest.mark.parametrize(
    "data, problem",
    [
        (b"", "empty"),
        (b"\n\n  \n", "only whitespace"),
        (b"\xff\xfe" * 20, "binary data"),
        (b"first line passphrase\nsecond line passphrase\n", "2 non-empty lines"),
        (b"short\n", "too short"),
        (bytes(32), "all-zero key"),
        (b"00" * 32 + b"\n", "all-zero key"),
    ],
)
def test_key_errors(tmp_path, data, problem):
    p = tmp_path / "key"
    p.write_bytes(data)
    with pytest.raises(KeyFileError, match=problem) as err:
        load_key(p)
    assert str(p) in str(err.value)


def test_key_missing_file_and_directory(tmp_path):
    with pytest.raises(KeyFileError, match="does not exist"):
        load_key(tmp_path / "nope")
    with pytest.raises(KeyFileError, match="is a directory"):
        load_key(tmp_path)


def test_key_world_readable_warns(tmp_path, caplog):
    p = tmp_path / "k.bin"
    p.write_bytes(KEY)
    os.chmod(p, 0o644)
    with caplog.at_level(logging.WARNING, logger="safetaxi.wire.mavlink.signing"):
        assert load_key(p) == KEY
    assert "chmod 600" in caplog.text


# ------------------------------------------------------------ state file
def test_state_store_round_trip_atomic(tmp_path):
    store = SigningStateStore(tmp_path / "sub" / "signing.json")
    assert store.load("soc") == LinkState()
    store.save("soc", LinkState(123, {(1, 250, 190): 100}))
    store.save("fc", LinkState(7, {}))
    assert store.load("soc") == LinkState(123, {(1, 250, 190): 100})
    assert store.load("fc") == LinkState(7, {})
    assert sorted(os.listdir(tmp_path / "sub")) == ["signing.json"]  # no temp files left
    doc = json.loads((tmp_path / "sub" / "signing.json").read_text())
    assert doc["version"] == 1


def test_state_store_corrupt_file_fails_loudly(tmp_path):
    p = tmp_path / "signing.json"
    p.write_text("{not json")
    with pytest.raises(SigningStateError, match="corrupt"):
        SigningStateStore(p).load("soc")


def test_whitelist_refuses_command_messages():
    with pytest.raises(ValueError, match="never be accepted unsigned"):
        UnsignedAllow("COMMAND_LONG")
    with pytest.raises(ValueError, match="unknown MAVLink message"):
        UnsignedAllow("NOT_A_MESSAGE")
    assert UnsignedAllow("heartbeat").message == "HEARTBEAT"


def test_reservation_and_maybe_persist_use_caller_clock(tmp_path):
    store = SigningStateStore(tmp_path / "s.json")
    pol = SigningPolicy(KEY, link_name="soc", state_store=store, reserve_s=10.0, persist_interval_s=5.0)
    mav = mavlink.MAVLink(None, AIRCRAFT, dialect.COMP_ONBOARD_COMPUTER)
    pol.attach_mav(mav, now_unix=1_800_000_000.0)
    start = unix_to_signing_timestamp(1_800_000_000.0)
    assert pol.timestamp == start
    assert store.load("soc").reserved_timestamp == start + 10 * 100_000
    assert pol.maybe_persist(100.0) is False  # nothing new
    # the wall clock runs past half the reservation: a new one is written at once
    pol.advance_clock(1_800_000_006.0)
    assert store.load("soc").reserved_timestamp == pol.timestamp + 10 * 100_000
    pol._dirty = True  # as after accepting a signed packet
    assert pol.maybe_persist(102.0) is False  # interval not over
    assert pol.maybe_persist(105.0) is True


# ------------------------------------------------------- real UDP links
@pytest.fixture
def links():
    ls = Links()
    yield ls
    ls.close_all()


def _companion(links, tmp_path=None, *, whitelist=(), store=None, now_unix=None, key=KEY):
    rx = links.listen(AIRCRAFT, dialect.COMP_ONBOARD_COMPUTER)
    pol = SigningPolicy(key, link_name="soc", state_store=store, unsigned_whitelist=whitelist)
    pol.attach(rx, now_unix=now_unix)
    return rx, pol


def _soc(links, rx, *, key=KEY, system=SOC, component=dialect.COMP_MISSIONPLANNER, sign=True, **kw):
    tx = links.send_to(rx, system, component)
    pol = None
    if sign:
        pol = SigningPolicy(key, link_name="companion", **kw)
        pol.attach(tx)
    return tx, pol


def test_signed_command_is_accepted_and_answer_is_signed(links):
    rx, pol = _companion(links)
    tx, txpol = _soc(links, rx)
    tx.mav.send(dialect.hold_command(AIRCRAFT))
    got = real(pump(rx))
    assert len(got) == 1
    msg = got[0]
    assert msg.get_type() == "COMMAND_LONG" and msg.get_signed()
    assert dialect.classify_command(msg).kind is dialect.TaxiCommand.HOLD
    assert pol.stats.accepted_signed == 1 and pol.stats.total_rejected == 0
    # the companion answers, signed; the SOC's policy accepts it
    rx.mav.send(mavlink.MAVLink_command_ack_message(dialect.CMD_PAUSE_CONTINUE, 0, 0, 0, SOC, 190))
    back = real(pump(tx))
    assert [m.get_type() for m in back] == ["COMMAND_ACK"] and back[0].get_signed()
    assert txpol.stats.accepted_signed == 1


def test_unsigned_command_rejected_and_counted(links, caplog):
    rx, pol = _companion(links)
    tx, _ = _soc(links, rx, sign=False)
    with caplog.at_level(logging.WARNING, logger="safetaxi.wire.mavlink.signing"):
        tx.mav.send(dialect.abort_command(AIRCRAFT))
        got = pump(rx)
    assert [m.get_type() for m in got] == ["BAD_DATA"]
    assert "Invalid signature" in got[0].reason
    assert pol.stats.count("unsigned") == 1 and pol.stats.total_rejected == 1
    assert pol.stats.last_rejection.message == "COMMAND_LONG"
    assert "rejected COMMAND_LONG" in caplog.text and "unsigned" in caplog.text
    assert rx.recv_match(type="COMMAND_LONG", blocking=False) is None


def test_wrong_key_rejected_as_bad_signature(links):
    rx, pol = _companion(links)
    tx, _ = _soc(links, rx, key=OTHER_KEY)
    tx.mav.send(dialect.abort_command(AIRCRAFT))
    assert [m.get_type() for m in pump(rx)] == ["BAD_DATA"]
    assert pol.stats.count(RejectReason.BAD_SIGNATURE) == 1
    assert pol.stats.count(RejectReason.UNSIGNED) == 0


def test_replayed_packet_rejected(links):
    rx, pol = _companion(links)
    tx, _ = _soc(links, rx)
    old = dialect.resume_command(AIRCRAFT).pack(tx.mav)  # signed, captured bytes
    tx.write(old)
    assert [m.get_type() for m in pump(rx)] == ["COMMAND_LONG"]
    tx.mav.send(dialect.hold_command(AIRCRAFT))
    assert [m.get_type() for m in pump(rx)] == ["COMMAND_LONG"]
    tx.write(old)  # the attacker re-sends the old RESUME
    assert [m.get_type() for m in pump(rx)] == ["BAD_DATA"]
    assert pol.stats.count(RejectReason.REPLAY) == 1
    assert pol.stats.accepted_signed == 2


def test_mavlink1_command_rejected(links):
    rx, pol = _companion(links, whitelist=fc_link_whitelist(1))
    tx, _ = _soc(links, rx)
    tx.write(dialect.abort_command(AIRCRAFT).pack(tx.mav, force_mavlink1=True))
    got = pump(rx)
    assert [m.get_type() for m in got] == ["BAD_DATA"]
    assert pol.stats.count(RejectReason.MAVLINK1) == 1


def test_fc_link_whitelist(links):
    rx, pol = _companion(links, whitelist=fc_link_whitelist(1))
    fc = links.send_to(rx, 1, dialect.COMP_AUTOPILOT)  # unsigned flight controller
    other = links.send_to(rx, 1, 191)
    radio = links.send_to(rx, dialect.SIK_RADIO_SYSTEM_ID, dialect.COMP_TELEMETRY_RADIO)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           0, 0, mavlink.MAV_STATE_STANDBY, 3)
    fc.mav.send(hb)  # the FC's own unsigned heartbeat: refused (ArduPilot accepts only RADIO_STATUS unsigned)
    other.mav.send(hb)  # a heartbeat claiming another component: refused
    fc.mav.send(dialect.hold_command(AIRCRAFT))  # commands never pass unsigned
    fc.write(hb.pack(fc.mav, force_mavlink1=True))  # nor MAVLink 1
    rs = mavlink.MAVLink_radio_status_message(200, 190, 50, 40, 30, 0, 0)
    radio.write(rs.pack(radio.mav, force_mavlink1=True))  # SiK radio, MAVLink 1: allowed
    got = pump(rx, n=5)
    assert [m.get_type() for m in got] == ["BAD_DATA"] * 4 + ["RADIO_STATUS"]
    assert pol.stats.count("unsigned") == 3 and pol.stats.count("mavlink1") == 1
    assert fc_link_whitelist(1) == (UnsignedAllow("RADIO_STATUS", dialect.SIK_RADIO_SYSTEM_ID,
                                                  dialect.COMP_TELEMETRY_RADIO, allow_mavlink1=True),)
    assert pol.stats.accepted_unsigned == {"RADIO_STATUS": 1}


def test_forged_future_timestamp_does_not_poison_the_stream(links):
    rx, pol = _companion(links)
    tx, _ = _soc(links, rx)
    tx.mav.send(dialect.hold_command(AIRCRAFT))
    assert [m.get_type() for m in pump(rx)] == ["COMMAND_LONG"]
    forger = links.send_to(rx, SOC, dialect.COMP_MISSIONPLANNER)
    forger.setup_signing(OTHER_KEY, sign_outgoing=True, link_id=1,
                         initial_timestamp=tx.mav.signing.timestamp + 10**12)
    forger.mav.send(dialect.resume_command(AIRCRAFT))
    assert [m.get_type() for m in pump(rx)] == ["BAD_DATA"]
    tx.mav.send(dialect.resume_command(AIRCRAFT))  # genuine packet still accepted
    assert [m.get_type() for m in pump(rx)] == ["COMMAND_LONG"]
    assert pol.stats.count("bad_signature") == 1 and pol.stats.count("replay") == 0


def test_replay_across_restart_is_rejected(links, tmp_path):
    store = SigningStateStore(tmp_path / "signing.json")
    rx1, pol1 = _companion(links, store=store)
    tx, _ = _soc(links, rx1)
    captured = dialect.resume_command(AIRCRAFT).pack(tx.mav)
    tx.write(captured)
    assert [m.get_type() for m in pump(rx1)] == ["COMMAND_LONG"]
    last_outgoing = pol1.timestamp
    rx1.close()  # crash: no orderly shutdown, only what was persisted on accept

    # restart, and the wall clock is now an hour behind (bad RTC): restored state wins
    rx2, pol2 = _companion(links, store=store, now_unix=time.time() - 3600)
    assert pol2.timestamp > last_outgoing
    attacker = links.raw_socket()
    attacker.sendto(captured, rx2.port.getsockname())
    assert [m.get_type() for m in pump(rx2)] == ["BAD_DATA"]
    assert pol2.stats.count(RejectReason.REPLAY) == 1

    # control: without the restored state the same bytes would have been accepted
    rx3, pol3 = _companion(links, store=SigningStateStore(tmp_path / "fresh.json"))
    attacker.sendto(captured, rx3.port.getsockname())
    assert [m.get_type() for m in pump(rx3)] == ["COMMAND_LONG"]
