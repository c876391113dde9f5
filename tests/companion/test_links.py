"""The companion's MAVLink links over real UDP with signing, and the telemetry builders."""
from __future__ import annotations

import hashlib
import math
import os
import select
import socket

import numpy as np
import pytest

from companion.estimator import Obstacle
from companion.links import FcStatus, MavLink
from safetaxi.wire.mavlink.telemetry import (StatusText, adsb_icao, adsb_vehicle, attitude, command_ack,
                                             global_position_int, heartbeat, local_position_ned, named_value_float,
                                             odometry, yaw_ned)
from safetaxi.wire.mavlink.clearance import GeoReference
from safetaxi.wire.mavlink.dialect import COMP_ONBOARD_COMPUTER, hold_command, mavlink
from safetaxi.wire.mavlink.signing import RejectReason, SigningPolicy, fc_link_whitelist
from safetaxi.wire.mavlink.url import parse_link_url

KEY = hashlib.sha256(b"links test").digest()
WRONG = hashlib.sha256(b"not our key").digest()
GEO = GeoReference(40.4237, -86.9212, 180.0, 2.0)


@pytest.fixture
def pair(tmp_path):
    """A peer listening (udpin) and the companion's link sending to it (udpout)."""
    peer = parse_link_url("udpin://127.0.0.1:0").open(source_system=250, source_component=190)
    SigningPolicy(KEY, link_name="peer").attach(peer)
    port = peer.port.getsockname()[1]
    link = MavLink("soc", parse_link_url(f"udpout:127.0.0.1:{port}"), system_id=3, key=KEY, state_store=None)
    link.open()
    yield peer, link
    link.close()
    peer.close()


def wait_peer(peer, n=1, tries=40):
    got = []
    for _ in range(tries):
        select.select([peer.port], [], [], 0.05)
        while True:
            m = peer.recv_msg()
            if m is None:
                break
            if m.get_type() != "BAD_DATA":
                got.append(m)
        if len(got) >= n:
            break
    return got


def wait_link(link, n=1, tries=40):
    got = []
    for _ in range(tries):
        select.select([link.conn.port], [], [], 0.05)
        got += link.receive()
        if len(got) >= n:
            break
    return got


def address(peer):
    return next(iter(peer.clients))


def test_outgoing_is_signed_and_signed_input_accepted(pair):
    peer, link = pair
    link.send(heartbeat(1, moving=False, failsafe=False))
    got = wait_peer(peer)
    assert got and got[0].get_signed() and got[0].get_srcComponent() == COMP_ONBOARD_COMPUTER
    assert got[0].type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    peer.mav.send(hold_command(3))
    got = wait_link(link)
    assert [m.get_type() for m in got] == ["COMMAND_LONG"]
    assert link.policy.stats.accepted_signed >= 1


def test_unsigned_wrong_key_mavlink1_and_replay_rejected_and_counted(pair):
    peer, link = pair
    link.send(heartbeat(1, moving=False, failsafe=False))
    wait_peer(peer)
    addr = address(peer)
    unsigned = mavlink.MAVLink(None, 250, 190)
    peer.port.sendto(hold_command(3).pack(unsigned), addr)
    wrong = mavlink.MAVLink(None, 250, 190)
    wrong.signing.secret_key, wrong.signing.sign_outgoing = WRONG, True
    wrong.signing.timestamp = link.policy.timestamp
    peer.port.sendto(hold_command(3).pack(wrong), addr)
    v1 = mavlink.MAVLink(None, 250, 190)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    peer.port.sendto(hold_command(3).pack(v1, force_mavlink1=True), addr)
    # replay: a genuine signed packet sent twice
    good = mavlink.MAVLink(None, 250, 190)
    good.signing.secret_key, good.signing.sign_outgoing = KEY, True
    good.signing.timestamp = link.policy.timestamp + 10
    buf = hold_command(3).pack(good)
    peer.port.sendto(buf, addr)
    peer.port.sendto(buf, addr)
    got = wait_link(link, 1)
    for _ in range(5):
        got += wait_link(link, 1, tries=2)
    assert [m.get_type() for m in got] == ["COMMAND_LONG"]  # only the first genuine copy
    st = link.policy.stats
    assert st.count(RejectReason.UNSIGNED) == 1
    assert st.count(RejectReason.BAD_SIGNATURE) == 1
    assert st.count(RejectReason.MAVLINK1) == 1
    assert st.count(RejectReason.REPLAY) == 1


def test_garbage_never_raises(pair):
    peer, link = pair
    link.send(heartbeat(0, moving=False, failsafe=False))
    wait_peer(peer)
    addr = address(peer)
    rnd = np.random.default_rng(4)
    for i in range(200):
        n = int(rnd.integers(1, 300))
        data = bytes(rnd.integers(0, 256, n, dtype=np.uint8))
        if i % 3 == 0:
            data = b"\xfd" + data  # looks like a MAVLink 2 start
        peer.port.sendto(data, addr)
    for _ in range(10):
        link.receive()
    assert link.receive() == []
    # and the link still works
    peer.mav.send(hold_command(3))
    assert [m.get_type() for m in wait_link(link)] == ["COMMAND_LONG"]


def test_send_to_a_dead_peer_does_not_raise():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    link = MavLink("fc", parse_link_url(f"udpout:127.0.0.1:{port}"), system_id=3, key=KEY, state_store=None,
                   whitelist=fc_link_whitelist(1))
    link.open()
    try:
        for _ in range(5):
            link.send(heartbeat(0, moving=False, failsafe=False))
            link.receive()
    finally:
        link.close()


def test_fc_status():
    fc = FcStatus(system_id=1)
    enc = mavlink.MAVLink(None, 1, 1)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 15, 4, 3)
    dec = mavlink.MAVLink(None, 0, 0)
    msg = dec.parse_char(hb.pack(enc))
    assert fc.on_heartbeat(msg, 1.0) and fc.armed and fc.mode == 15 and fc.signed is False
    assert "FC heartbeat unsigned" in fc.changes
    other = mavlink.MAVLink(None, 9, 1)
    assert not fc.on_heartbeat(dec.parse_char(hb.pack(other)), 2.0)


def test_frames_and_builders():
    assert yaw_ned(0.0) == pytest.approx(math.pi / 2)  # East
    assert yaw_ned(math.pi / 2) == pytest.approx(0.0)  # North
    assert yaw_ned(math.pi) == pytest.approx(-math.pi / 2)  # West
    x = np.array([3.0, -4.0, math.pi / 2, 0.5])
    vel = np.array([0.0, 0.5])
    g = global_position_int(1234, GEO, x, vel)
    lat, lon = GEO.to_geodetic(3.0, -4.0)
    assert g.lat == round(lat * 1e7) and g.lon == round(lon * 1e7) and g.alt == 180000
    assert g.vx == 100 and g.vy == 0 and g.hdg == 0  # 0.5 m/s north x scale 2 = 100 cm/s, heading North
    lp = local_position_ned(1234, x, vel)
    assert (lp.x, lp.y, lp.z, lp.vx, lp.vy) == (-4.0, 3.0, 0.0, 0.5, 0.0)
    assert attitude(1, 0.0).yaw == pytest.approx(math.pi / 2)
    od = odometry(5, x, vel)
    assert (od.x, od.y, od.vx) == (-4.0, 3.0, 0.5) and od.q[0] == pytest.approx(1.0)
    nv = named_value_float(9, "solve_ms", 2.5)
    assert nv.name == "solve_ms" and nv.value == 2.5
    with pytest.raises(ValueError):
        named_value_float(9, "much_too_long_name", 1.0)
    ack = command_ack(193, mavlink.MAV_RESULT_ACCEPTED, 250, 190)
    assert ack.target_system == 250 and ack.target_component == 190
    hb = heartbeat(6, moving=False, failsafe=True)
    assert hb.custom_mode == 6 and hb.system_status == mavlink.MAV_STATE_CRITICAL


def test_adsb_vehicle_fields():
    # moving North-East at 0.3 m/s (mocap), GEO scale 2: 0.6 m/s geodetic, course 45 deg
    v = 0.3 / math.sqrt(2)
    m = adsb_vehicle(GEO, Obstacle("box1", np.array([3.0, -4.0]), np.array([v, v]), 0.3, 1.7))
    lat, lon = GEO.to_geodetic(3.0, -4.0)
    assert m.get_type() == "ADSB_VEHICLE"
    assert m.lat == round(lat * 1e7) and m.lon == round(lon * 1e7)
    assert m.altitude_type == mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC and m.altitude == 180000
    assert m.hor_velocity == 60 and m.heading == 4500 and m.ver_velocity == 0
    assert m.callsign == "box1" and m.tslc == 1  # whole seconds since the last sample
    assert m.emitter_type == mavlink.ADSB_EMITTER_TYPE_SERVICE_SURFACE
    want = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE | mavlink.ADSB_FLAGS_VALID_HEADING
            | mavlink.ADSB_FLAGS_VALID_VELOCITY | mavlink.ADSB_FLAGS_VALID_CALLSIGN)
    assert m.flags == want
    # the address: SHA-256 of the name, 24 bits; stable, the same for every aircraft
    assert m.ICAO_address == adsb_icao("box1") == int(hashlib.sha256(b"box1").hexdigest()[:6], 16)
    assert adsb_icao("box2") != adsb_icao("box1") and 0 <= adsb_icao("x" * 100) < 1 << 24
    # moving West (course 270 deg)
    assert adsb_vehicle(GEO, Obstacle("b", np.zeros(2), np.array([-0.2, 0.0]), 0.3, 0.0)).heading == 27000
    # at rest: no course (the direction of filter noise), speed still valid
    still = adsb_vehicle(GEO, Obstacle("b", np.zeros(2), np.array([0.01, -0.02]), 0.3, 0.0))
    assert not still.flags & mavlink.ADSB_FLAGS_VALID_HEADING and still.flags & mavlink.ADSB_FLAGS_VALID_VELOCITY
    assert still.heading == 0 and still.hor_velocity == round(math.hypot(0.01, 0.02) * 2 * 100)
    # a long name: the callsign is its first 8 characters, the address still the full name's
    a = adsb_vehicle(GEO, Obstacle("pallet_truck_left", np.zeros(2), np.zeros(2), 0.3, 0.0))
    b = adsb_vehicle(GEO, Obstacle("pallet_truck_right", np.zeros(2), np.zeros(2), 0.3, 0.0))
    assert a.callsign == b.callsign == "pallet_t" and a.ICAO_address != b.ICAO_address
    assert adsb_vehicle(GEO, Obstacle("b", np.zeros(2), np.zeros(2), 0.3, 999.0)).tslc == 255  # uint8
    with pytest.raises(ValueError, match="non-finite"):
        adsb_vehicle(GEO, Obstacle("b", np.array([math.nan, 0.0]), np.zeros(2), 0.3, 0.0))


def test_adsb_vehicle_round_trip_signed_and_keyless(pair):
    """Signed on the wire; the keyed peer verifies it, and a GCS without the key (plain
    pymavlink, as MAVProxy uses it) still parses every field."""
    peer, link = pair
    gcs = mavlink.MAVLink(None, 255, 190)  # no signing set up
    sent = adsb_vehicle(GEO, Obstacle("box1", np.array([1.25, 2.5]), np.array([0.0, 0.4]), 0.3, 0.2))
    assert link.send(sent)
    got = [m for m in wait_peer(peer) if m.get_type() == "ADSB_VEHICLE"]
    assert got and got[0].get_signed() and got[0].get_srcSystem() == 3
    raw = bytes(got[0].get_msgbuf())
    assert raw[2] & mavlink.MAVLINK_IFLAG_SIGNED
    keyless = gcs.parse_char(raw)
    assert keyless is not None and keyless.get_type() == "ADSB_VEHICLE"
    for m in (got[0], keyless):
        for f in sent.fieldnames:
            assert getattr(m, f) == getattr(sent, f), f
    e, n = GEO.to_enu(keyless.lat / 1e7, keyless.lon / 1e7)
    assert abs(e - 1.25) < 0.01 and abs(n - 2.5) < 0.01  # degE7 resolution: ~1 cm / scale


def test_statustext_chunks():
    st = StatusText()
    one = st.build(mavlink.MAV_SEVERITY_INFO, "short")
    assert len(one) == 1 and one[0].id == 0
    long = st.build(mavlink.MAV_SEVERITY_WARNING, "x" * 120)
    assert [m.chunk_seq for m in long] == [0, 1, 2] and len({m.id for m in long}) == 1 and long[0].id != 0
    exact = st.build(mavlink.MAV_SEVERITY_WARNING, "y" * 100)
    assert len(exact) == 3  # a full last chunk is followed by an empty terminator


def test_truncated_garbage_does_not_swallow_the_next_datagram(pair):
    peer, link = pair
    link.send(heartbeat(0, moving=False, failsafe=False))
    wait_peer(peer)
    addr = address(peer)
    for _ in range(5):
        peer.port.sendto(os.urandom(30) + b"\xfd\x09\x00\x00", addr)  # ends inside a "packet"
        peer.mav.send(hold_command(3))  # a real command right after
    got = []
    for _ in range(10):
        got += wait_link(link, 5, tries=2)
        if len(got) >= 5:
            break
    assert [m.get_type() for m in got] == ["COMMAND_LONG"] * 5
    assert link.truncated >= 5
