"""Arduino PPM converter emulation: firmware state machine and pty transport."""
from __future__ import annotations

import os
import select
import time

import pytest

from safetaxi.clock import ManualClock
from safetaxi.wire import ppm
from hil.emulators.ppm_converter import PpmFirmware, PtyPpmConverter

CMD = (1180, 1500, 1400, 1650, 2000)
CMD2 = (1300, 1500, 1500, 1350, 2000)


# ------------------------------------------------------------------ firmware
def test_boot_values_until_first_packet():
    fw = PpmFirmware()
    for t in (0.0, 0.5, 1.5, 10.0):
        assert fw.pulse_widths(t) == ppm.BOOT_VALUES
    assert fw.watchdog_trips == 0  # the watchdog arms with the first valid packet
    assert fw.valid_packets == 0


def test_watchdog_armed_at_boot_option():
    fw = PpmFirmware(watchdog_armed_at_boot=True)
    assert fw.pulse_widths(0.99) == ppm.BOOT_VALUES
    assert fw.pulse_widths(1.1) == ppm.FAILSAFE_VALUES
    assert fw.watchdog_trips == 1


def test_packet_applied_at_next_poll_and_next_frame():
    fw = PpmFirmware()
    fw.receive(ppm.encode_packet(CMD), 0.105)
    # polls at 0, 20, ..., 100, 120 ms: seen at 120 ms
    assert fw.current_values(0.119) == ppm.BOOT_VALUES
    assert fw.current_values(0.120) == CMD
    assert fw.last_valid_packet_time == pytest.approx(0.120)
    # frames at 0, 22, ..., 110, 132 ms: the output changes at 132 ms
    assert fw.pulse_widths(0.131) == ppm.BOOT_VALUES
    assert fw.pulse_widths(0.132) == CMD
    assert fw.valid_packets == 1


def test_latest_valid_packet_wins_and_watchdog_after_one_second():
    fw = PpmFirmware()
    fw.receive(ppm.encode_packet(CMD), 0.100)  # arrives at a poll instant: seen at 0.120
    assert fw.current_values(0.100) == ppm.BOOT_VALUES
    fw.receive(ppm.encode_packet(CMD2), 0.200)  # seen at 0.220
    assert fw.current_values(0.219) == CMD
    assert fw.current_values(0.220) == CMD2
    # last valid packet polled at 0.220: the poll at 1.220 is exactly 1 s later
    # (not yet), the poll at 1.240 is more than 1 s later -> failsafe
    assert fw.current_values(1.220) == CMD2
    assert not fw.in_failsafe
    assert fw.current_values(1.240) == ppm.FAILSAFE_VALUES
    assert fw.in_failsafe
    assert fw.watchdog_trips == 1
    # the first frame starting at or after 1.240 s (1.254) carries the failsafe values
    assert fw.pulse_widths(1.253) == CMD2
    assert fw.pulse_widths(1.254) == ppm.FAILSAFE_VALUES
    # stays there, tripping once
    assert fw.pulse_widths(5.0) == ppm.FAILSAFE_VALUES
    assert fw.watchdog_trips == 1
    # a new packet recovers; a second silence trips again
    fw.receive(ppm.encode_packet(CMD), 5.001)
    assert fw.pulse_widths(5.1) == CMD
    assert not fw.in_failsafe
    assert fw.pulse_widths(7.0) == ppm.FAILSAFE_VALUES
    assert fw.watchdog_trips == 2


def test_commands_at_10hz_keep_the_watchdog_quiet():
    fw = PpmFirmware()
    for k in range(100):  # 10 s of 10 Hz commands
        fw.receive(ppm.encode_packet((1000 + k, 1500, 1500, 1500, 2000)), 0.013 + k * 0.1)
    fw.advance(9.95)
    assert fw.watchdog_trips == 0
    assert fw.valid_packets == 100
    assert fw.pulse_widths(9.95)[0] == 1099


def test_bad_checksum_dropped_and_counted():
    fw = PpmFirmware()
    fw.receive(ppm.encode_packet(CMD), 0.0)
    bad = bytearray(ppm.encode_packet(CMD2))
    bad[-1] ^= 0x55
    fw.receive(bytes(bad), 0.05)
    assert fw.current_values(0.2) == CMD  # the corrupted command was not applied
    assert fw.bad_checksums == 1
    assert fw.valid_packets == 1
    # a bad packet does not feed the watchdog: the good one was polled at 0.020
    assert fw.current_values(1.02) == CMD
    assert fw.current_values(1.04) == ppm.FAILSAFE_VALUES


def test_garbage_between_packets_and_split_packets():
    fw = PpmFirmware()
    pkt = ppm.encode_packet(CMD)
    fw.receive(b"\x00\x10garbage" + pkt[:5], 0.001)
    fw.advance(0.03)
    assert fw.current_values(0.03) == ppm.BOOT_VALUES  # half a packet so far
    fw.receive(pkt[5:], 0.031)
    assert fw.current_values(0.04) == CMD
    assert fw.bytes_discarded == 9


def test_frames_between_every_22ms():
    fw = PpmFirmware(boot_time=2.0)
    fw.receive(ppm.encode_packet(CMD), 2.05)  # polled at 2.060
    frames = fw.frames_between(2.0, 2.1)
    assert [round(f.t_start * 1000) for f in frames] == [2000, 2022, 2044, 2066, 2088]
    assert [f.values for f in frames] == [ppm.BOOT_VALUES] * 3 + [CMD] * 2
    assert fw.frames_output == 5
    # the next control period
    nxt = fw.frames_between(2.1, 2.2)
    assert [round(f.t_start * 1000) for f in nxt] == [2110, 2132, 2154, 2176, 2198]


def test_time_cannot_go_backwards():
    fw = PpmFirmware()
    fw.advance(1.0)
    with pytest.raises(ValueError, match="backwards"):
        fw.receive(ppm.encode_packet(CMD), 0.5)
    # looking back at the output history is allowed
    assert fw.pulse_widths(0.5) == ppm.BOOT_VALUES


def test_rx_buffer_overflow_loses_bytes():
    fw = PpmFirmware()
    burst = b"".join(ppm.encode_packet((1000 + i, 1500, 1500, 1500, 2000)) for i in range(10))
    fw.receive(burst, 0.001)  # 140 bytes before one poll: only 64 fit
    fw.advance(0.02)
    assert fw.rx_overflow_bytes == 140 - 64
    assert fw.valid_packets == 4  # 4 whole packets in the first 64 bytes
    assert fw.current_values(0.02)[0] == 1003


# ------------------------------------------------------------------ pty
def _wait_readable(fd: int, timeout: float = 5.0) -> None:
    r, _, _ = select.select([fd], [], [], timeout)
    assert r, "no data reached the emulator's pty"


def test_pty_serial_client_reaches_firmware():
    serial = pytest.importorskip("serial")
    clock = ManualClock(0.0)
    with PtyPpmConverter(clock.now) as conv:
        assert conv.device.startswith("/dev/")
        with serial.Serial(conv.device, baudrate=57600, timeout=0) as port:
            assert port.baudrate == 57600
            for k in range(5):
                clock.set(0.1 * k + 0.003)
                # includes values with 0x0A / 0x0D / 0x11 / 0x13 bytes: a pty not in raw
                # mode would translate or swallow them
                vals = (0x040A, 0x050D, 0x0511, 0x0613, 1500 + k)
                port.write(ppm.encode_packet(vals))
                port.flush()
                deadline = time.monotonic() + 5.0  # guards against a hang only
                while conv.bytes_received < (k + 1) * ppm.PACKET_SIZE:
                    assert time.monotonic() < deadline, "packet did not arrive"
                    _wait_readable(conv.fileno())
                    conv.poll()
                # the firmware applies it at its next poll, in simulated time
                clock.set(0.1 * k + 0.05)
                conv.poll()
                assert conv.firmware.valid_packets == k + 1
                assert conv.firmware.current_values(clock.now()) == vals
            clock.set(0.5)
            assert conv.pulse_widths() == (0x040A, 0x050D, 0x0511, 0x0613, 1504)
            assert conv.firmware.bad_checksums == 0
            assert conv.bytes_received == 5 * ppm.PACKET_SIZE
        # client gone: the watchdog trips in simulated time, nothing blocks
        clock.set(2.0)
        assert conv.pulse_widths() == ppm.FAILSAFE_VALUES
        assert conv.firmware.watchdog_trips == 1


def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def test_pty_closes_its_fds():
    clock = ManualClock()
    before = _open_fds()
    with PtyPpmConverter(clock.now) as c:
        assert len(_open_fds() - before) == 2  # master + the emulator's slave fd
        assert c.poll() == 0
    assert _open_fds() <= before
    conv = PtyPpmConverter(clock.now)
    master = conv.fileno()
    os.fstat(master)
    conv.close()
    conv.close()  # idempotent
    assert conv.closed
    with pytest.raises(OSError):
        os.fstat(master)
    with pytest.raises(ValueError):
        conv.poll()


def test_pty_poll_without_data_just_advances_time():
    clock = ManualClock()
    with PtyPpmConverter(clock.now) as conv:
        assert conv.poll() == 0
        clock.set(0.3)
        assert conv.poll() == 0
        assert conv.firmware.time == pytest.approx(0.3)
