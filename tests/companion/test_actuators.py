"""companion.actuators: PPM (pty + firmware emulator), MAVLink RC override, DroneCAN, factory."""
from __future__ import annotations

import math
import struct
import uuid

import pytest

from companion.actuators import ActuatorError, open_actuators
from companion.actuators.null import NullActuators
from companion.actuators.dronecan import ESC_MAX, DroneCanActuators
from companion.actuators.mavlink_rc import IGNORE_1_8, IGNORE_9_18, RELEASE_1_8, MavlinkRcActuators
from companion.actuators.ppm import PpmActuators
from companion.calibration import Calibration
from safetaxi.clock import ManualClock
from safetaxi.wire import ppm
from hil.emulators.ppm_converter import PtyPpmConverter


# ------------------------------------------------------------------ PPM
@pytest.fixture
def converter():
    clock = ManualClock(0.0)
    conv = PtyPpmConverter(clock.now)
    try:
        yield clock, conv
    finally:
        conv.close()


def _deliver(clock, conv, t_send, n_bytes):
    """Stamp what the backend wrote at t_send, then run the firmware 60 ms on."""
    clock.set(t_send)
    got = 0
    for _ in range(200):  # bounded: the pty hands bytes over immediately
        got += conv.poll()
        if got >= n_bytes:
            break
    assert got == n_bytes
    clock.set(t_send + 0.06)  # > one 20 ms poll + one 22 ms frame
    return conv.pulse_widths()


def test_ppm_backend_drives_firmware(converter):
    clock, conv = converter
    cal = Calibration()
    with open_actuators(f"ppm:{conv.device}?baud=57600") as bus:
        assert isinstance(bus, PpmActuators)
        assert bus._ser.baudrate == 57600
        cases = [
            # (throttle, rudder) -> expected TAERM
            ((0.0, 0.0), (1000, 1500, 1500, 1500, 2000)),
            ((1.0, 0.0), (2000, 1500, 1500, 1500, 2000)),
            ((0.25, 0.5), (1250, 1500, 1500, 1750, 2000)),
            ((0.5, -1.0), (1500, 1500, 1500, 1000, 2000)),
            ((2.0, 3.0), (2000, 1500, 1500, 2000, 2000)),  # clamped
        ]
        t = 0.1
        for (thr, rud), expected in cases:
            bus.send(thr, rud)
            assert _deliver(clock, conv, t, 14) == expected
            t += 0.1
        # positive phi (left turn) through the calibration -> rudder pulse > 1500 us
        cmd = cal.to_actuators(phi=0.3, beta=0.0, v=0.4)
        bus.send(*cmd)
        widths = _deliver(clock, conv, t, 14)
        assert widths[ppm.RUDDER] > 1500
        assert widths[ppm.RUDDER] == round(1500 + 500 * 0.3 / (math.pi / 6))
        assert 1000 < widths[ppm.THROTTLE] < 2000
        t += 0.1
        # send_safe: throttle idle, rudder neutral; the checksum example holds
        bus.send_safe()
        assert _deliver(clock, conv, t, 14) == (1000, 1500, 1500, 1500, 2000)
        pkt = bus.last_packet
        assert len(pkt) == 14 and pkt[:2] == b"\xff\xff"
        assert struct.unpack("<5HH", pkt[2:]) == (1000, 1500, 1500, 1500, 2000, 7500)
        fw = conv.firmware
        assert fw.valid_packets == len(cases) + 2
        assert fw.bad_checksums == 0 and fw.bytes_discarded == 0
        assert conv.bytes_received == 14 * fw.valid_packets
        assert bus.commands_sent == fw.valid_packets
    assert bus.closed
    with pytest.raises(ActuatorError):
        bus.send(0.0, 0.0)


def test_ppm_mode_option_and_nan(converter):
    clock, conv = converter
    bus = PpmActuators(conv.device, mode_us=1000)
    try:
        bus.send(0.0, 0.0)
        assert _deliver(clock, conv, 0.1, 14) == (1000, 1500, 1500, 1500, 1000)
        with pytest.raises(ValueError):
            bus.send(float("nan"), 0.0)
        assert bus.commands_sent == 1
    finally:
        bus.close()


def test_ppm_open_failure():
    with pytest.raises(ActuatorError):
        PpmActuators("/dev/does-not-exist-safetaxi")


# ------------------------------------------------------------------ MAVLink RC override
def test_mavlink_rc_override_over_udp():
    from tests.mavlink.helpers import Links, pump, real

    links = Links()
    try:
        fc = links.listen(system=42, component=1)  # the autopilot: component 1 of the aircraft's system
        companion = links.send_to(fc, system=42, component=191)
        bus = open_actuators("mavlink-rc:", connection=companion, target_system=42)
        assert isinstance(bus, MavlinkRcActuators)
        bus.send(0.25, 0.5)  # rudder +0.5 = left -> stick convention -> 1300 us
        bus.send_safe()
        msgs = [m for m in real(pump(fc, n=2)) if m.get_type() == "RC_CHANNELS_OVERRIDE"]
        assert len(msgs) == 2
        m = msgs[0]
        assert (m.target_system, m.target_component) == (42, 1)
        assert m.get_srcSystem() == 42 and m.get_srcComponent() == 191
        # ArduPilot Rover: steering on RC1, throttle on RC3 (centred: 1500 = stop, 1900 = full forward)
        assert (m.chan1_raw, m.chan2_raw, m.chan3_raw, m.chan4_raw) == (1300, IGNORE_1_8, 1600, IGNORE_1_8)
        assert [getattr(m, f"chan{i}_raw") for i in range(5, 9)] == [IGNORE_1_8] * 4
        assert [getattr(m, f"chan{i}_raw") for i in range(9, 19)] == [IGNORE_9_18] * 10
        s = msgs[1]
        assert (s.chan1_raw, s.chan3_raw) == (1500, 1500)
        # rudder_sign=1, steering moved to RC4
        bus2 = open_actuators("mavlink-rc:?rudder=4&rudder_sign=1", connection=companion, target_system=42)
        bus2.send(1.0, 0.5)
        bus2.close()  # safe, then release
        got = [m for m in real(pump(fc, n=3)) if m.get_type() == "RC_CHANNELS_OVERRIDE"]
        assert len(got) == 3
        a, safe, rel = got
        assert (a.chan1_raw, a.chan3_raw, a.chan4_raw) == (IGNORE_1_8, 1900, 1700)
        assert (safe.chan3_raw, safe.chan4_raw) == (1500, 1500)
        assert (rel.chan3_raw, rel.chan4_raw) == (RELEASE_1_8, RELEASE_1_8) and rel.chan1_raw == IGNORE_1_8
        bus.close()
    finally:
        links.close_all()


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t


class _Conn:
    class mav:  # noqa: N801
        @staticmethod
        def rc_channels_override_send(*a):
            pass


def _servo(steer: int, thr: int):
    from safetaxi.wire.mavlink.dialect import mavlink

    return mavlink.MAVLink_servo_output_raw_message(0, 0, steer, 1500, thr, *([0] * 13))


def test_mavlink_rc_read_back_refusal_within_a_second():
    """An override the autopilot does not act on (its SERVO_OUTPUT_RAW stays at trim) makes every
    command but the safe one fail within 1 s of the first one refused; outputs that follow confirm."""
    clock = _Clock()
    bus = MavlinkRcActuators(_Conn(), 42, clock=clock)
    for _ in range(20):  # stopped: the outputs at trim confirm the safe command
        bus.send_safe()
        bus.on_servo_output(_servo(1500, 1500), clock.t)
        clock.t += 0.1
    t_go = clock.t
    failed_at = None
    for _ in range(30):  # now it should move, but the outputs stay at trim
        try:
            bus.send(0.5, 0.2)
        except ActuatorError as exc:
            failed_at = clock.t
            assert "refuses the RC override" in str(exc)
            break
        bus.on_servo_output(_servo(1500, 1500), clock.t)
        clock.t += 0.1
    assert failed_at is not None and failed_at - t_go <= 1.0 + 1e-9, (t_go, failed_at)
    bus.send_safe()  # stopping never raises
    bus.on_servo_output(_servo(1500, 1500), clock.t)  # ... and the outputs at trim confirm it
    clock.t += 0.1
    # an autopilot that follows (throttle 1700 us, steering 1420 us) confirms the moving commands
    for _ in range(15):
        bus.send(0.5, 0.2)
        bus.on_servo_output(_servo(1420, 1700), clock.t)
        clock.t += 0.1
    assert not bus.refused(clock.t) and bus.confirmations >= 20


def test_mavlink_rc_bad_arguments():
    with pytest.raises(ValueError, match="connection"):
        open_actuators("mavlink-rc:")
    with pytest.raises(ValueError, match="both RC channel 3"):
        open_actuators("mavlink-rc:?rudder=3", connection=_Conn(), target_system=1)
    with pytest.raises(ValueError, match="unknown option"):
        open_actuators("mavlink-rc:?sysid=1", connection=_Conn(), target_system=1)
    with pytest.raises(ValueError):
        MavlinkRcActuators(object(), 1)


# ------------------------------------------------------------------ DroneCAN
def _decode_all(rx, expected_transfers, attempts=50):
    import dronecan
    from dronecan.transport import Frame, Transfer, TransferManager

    mgr = TransferManager()
    out = []
    for _ in range(attempts):  # bounded polling
        if len(out) >= expected_transfers:
            break
        msg = rx.recv(timeout=0.05)
        if msg is None:
            continue
        assert msg.is_extended_id
        frames = mgr.receive_frame(Frame(msg.arbitration_id, msg.data))
        if frames:
            tr = Transfer()
            tr.from_frames(frames)
            out.append((tr, dronecan.get_dronecan_data_type(tr.payload).full_name))
    return out


def test_dronecan_virtual_bus_decodes():
    import can

    chan = f"safetaxi-{uuid.uuid4().hex}"
    rx = can.Bus(interface="virtual", channel=chan)
    try:
        bus = open_actuators(f"dronecan:virtual:{chan}?node=42&esc=0&actuator=3")
        assert isinstance(bus, DroneCanActuators)
        bus.send(0.5, 0.25)
        bus.send_safe()
        got = _decode_all(rx, 4)
        names = [n for _, n in got]
        assert names == ["uavcan.equipment.esc.RawCommand", "uavcan.equipment.actuator.ArrayCommand"] * 2
        (e1, _), (a1, _), (e2, _), (a2, _) = got
        assert e1.source_node_id == 42 and a1.source_node_id == 42
        assert list(e1.payload.cmd) == [round(0.5 * ESC_MAX)]
        c = a1.payload.commands[0]
        assert (c.actuator_id, c.command_type) == (3, 0)
        assert c.command_value == pytest.approx(0.25, abs=1e-3)
        assert list(e2.payload.cmd) == [0]
        assert a2.payload.commands[0].command_value == 0.0
        assert (e1.transfer_id, e2.transfer_id) == (0, 1)  # per data type
        assert (e1.transfer_priority, a1.transfer_priority) == (16, 16)
        bus.close()
    finally:
        rx.shutdown()


def test_dronecan_multiframe_and_left_rudder():
    import can

    chan = f"safetaxi-{uuid.uuid4().hex}"
    tx = can.Bus(interface="virtual", channel=chan)
    rx = can.Bus(interface="virtual", channel=chan)
    try:
        bus = open_actuators(f"dronecan:virtual:{chan}?node=7&esc=5", bus=tx)
        bus.send(1.0, -1.0)
        assert bus.frames_sent == 3  # RawCommand with 6 x int14 = 11 bytes -> 2 frames, + 1
        got = _decode_all(rx, 2)
        (e, _), (a, _) = got
        assert list(e.payload.cmd) == [0, 0, 0, 0, 0, ESC_MAX]
        assert a.payload.commands[0].command_value == pytest.approx(-1.0)
        bus.close()  # injected bus stays open
        tx.send(can.Message(arbitration_id=1, data=b"\x00"))
    finally:
        tx.shutdown()
        rx.shutdown()


# ------------------------------------------------------------------ factory
@pytest.mark.parametrize("url, match", [
    ("", "scheme"),
    ("/dev/ttyACM0", "scheme"),
    ("serial:/dev/ttyACM0", "unknown scheme"),
    ("ppm:", "missing serial device"),
    ("ppm:/dev/ttyACM0?baud=fast", "baud"),
    ("ppm:/dev/ttyACM0?mode=2500", "mode"),
    ("ppm:/dev/ttyACM0?speed=1", "unknown option"),
    ("dronecan:virtual", "INTERFACE:CHANNEL"),
    ("dronecan:virtual:x", "node"),
    ("dronecan:virtual:x?node=200", "node id"),
    ("dronecan:nosuchiface:x?node=1", "python-can"),
    ("mavlink-rc:udpout:1.2.3.4:5", "options only"),
    ("null:xyz", "no arguments"),
])
def test_open_actuators_bad_urls(url, match):
    with pytest.raises(ValueError, match=match):
        open_actuators(url)


def test_null_backend():
    bus = open_actuators("null:")
    assert isinstance(bus, NullActuators)
    bus.send(0.3, -2.0)
    bus.send_safe()
    assert bus.history == [(0.3, -1.0), (0.0, 0.0)]
    bus.close()
    bus.close()
