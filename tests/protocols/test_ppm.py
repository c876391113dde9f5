"""PPM converter serial protocol codec."""
from __future__ import annotations

import random
import struct

import pytest

from safetaxi.wire import ppm


def test_constants_match_the_firmware():
    assert ppm.HEADER == b"\xff\xff"
    assert ppm.PACKET_SIZE == 14
    assert ppm.CHANNEL_ORDER == ("throttle", "aileron", "elevator", "rudder", "mode")
    assert ppm.BOOT_VALUES == (1000, 1500, 1500, 1500, 1900)
    assert ppm.FAILSAFE_VALUES == (1000, 1500, 1500, 1500, 2000)
    assert ppm.WATCHDOG_TIMEOUT_S == 1.0
    assert ppm.PPM_FRAME_S == 0.022
    assert ppm.BAUD_RATE == 57600


def test_checksum_example():
    pkt = ppm.encode_packet([1000, 1500, 1500, 1500, 2000])
    assert len(pkt) == 14
    assert pkt[:2] == b"\xff\xff"
    assert struct.unpack("<5H", pkt[2:12]) == (1000, 1500, 1500, 1500, 2000)
    assert struct.unpack("<H", pkt[12:14])[0] == 7500
    assert ppm.checksum([1000, 1500, 1500, 1500, 2000]) == 7500
    # exact bytes: e8 03, dc 05 x3, d0 07, 4c 1d
    assert pkt.hex() == "ffff" + "e803" + "dc05" * 3 + "d007" + "4c1d"


def test_checksum_wraps_at_16_bits():
    vals = [65535, 65535, 2, 0, 0]
    pkt = ppm.encode_packet(vals)
    assert struct.unpack("<H", pkt[12:])[0] == (65535 + 65535 + 2) & 0xFFFF == 0
    assert ppm.PacketParser().feed(pkt) == [tuple(vals)]


@pytest.mark.parametrize(
    "bad, msg",
    [
        ([1000, 1500, 1500, 1500], "expected 5"),
        ([1000] * 6, "expected 5"),
        ([1000, 1500, 1500, 1500, 70000], "uint16"),
        ([1000, 1500, -1, 1500, 2000], "uint16"),
        ([1000, 1500.0, 1500, 1500, 2000], "must be an int"),
        ([1000, "1500", 1500, 1500, 2000], "must be an int"),
        ([True, 1500, 1500, 1500, 2000], "must be an int"),
        (None, "sequence"),
    ],
)
def test_encode_validates(bad, msg):
    with pytest.raises(ValueError, match=msg):
        ppm.encode_packet(bad)


def test_decode_packet_round_trip_and_errors():
    vals = (1234, 1500, 1600, 1400, 2000)
    pkt = ppm.encode_packet(vals)
    assert ppm.decode_packet(pkt) == vals
    with pytest.raises(ValueError, match="checksum"):
        ppm.decode_packet(pkt[:-1] + bytes([pkt[-1] ^ 1]))
    with pytest.raises(ValueError, match="header"):
        ppm.decode_packet(b"\x00" + pkt[1:])
    with pytest.raises(ValueError, match="14 bytes"):
        ppm.decode_packet(pkt[:-1])


def _corrupt(pkt: bytes) -> bytes:
    """Flip a bit in a channel value so that the checksum no longer matches."""
    b = bytearray(pkt)
    b[4] ^= 0x01
    return bytes(b)


def test_parser_round_trip_with_garbage_and_bad_checksums():
    rng = random.Random(1234)
    sent = []
    stream = bytearray()
    n_bad = 0
    garbage_total = 0
    for i in range(200):
        vals = tuple(rng.randint(1000, 2000) for _ in range(5))
        # garbage with no 0xFF in it: cannot be mistaken for a header
        g = bytes(rng.randrange(0, 0xFF) for _ in range(rng.randint(0, 7)))
        garbage_total += len(g)
        stream += g
        if i % 7 == 3:
            stream += _corrupt(ppm.encode_packet(vals))
            n_bad += 1
        else:
            stream += ppm.encode_packet(vals)
            sent.append(vals)
    parser = ppm.PacketParser()
    got = []
    # feed in random chunk sizes, including single bytes
    pos = 0
    while pos < len(stream):
        k = rng.randint(1, 40)
        got += parser.feed(bytes(stream[pos : pos + k]))
        pos += k
    assert got == sent
    assert parser.packets_ok == len(sent)
    assert parser.bad_checksum == n_bad
    assert parser.bytes_discarded == garbage_total


def test_parser_resyncs_after_a_truncated_packet():
    a = ppm.encode_packet([1100, 1500, 1500, 1500, 2000])
    b = ppm.encode_packet([1200, 1400, 1600, 1500, 2000])
    c = ppm.encode_packet([1300, 1500, 1500, 1700, 2000])
    parser = ppm.PacketParser()
    # a is cut after 6 bytes: its remains plus the start of b make a bad packet,
    # the rest of b is hunted through, c is received again.
    out = parser.feed(a[:6] + b + c)
    assert out == [tuple(ppm.decode_packet(c))]
    assert parser.bad_checksum == 1
    assert parser.packets_ok == 1


def test_parser_stray_ff_before_header_costs_that_packet():
    """A lone 0xFF right before a header shifts the frame by one byte, as in the firmware."""
    a = ppm.encode_packet([1100, 1500, 1500, 1500, 2000])
    b = ppm.encode_packet([1200, 1500, 1500, 1500, 2000])
    parser = ppm.PacketParser()
    out = parser.feed(b"\x01\xff" + a + b)
    assert out == [(1200, 1500, 1500, 1500, 2000)]
    assert parser.bad_checksum == 1


def test_parser_payload_may_contain_ff_bytes():
    # 1023 = 0x03FF: its low byte 0xFF sits right after the header
    vals = (1023, 1535, 1791, 2047, 1279)  # every low byte is 0xFF
    pkt = ppm.encode_packet(vals)
    assert pkt[2] == 0xFF
    parser = ppm.PacketParser()
    assert parser.feed(pkt + pkt) == [vals, vals]
    assert parser.bytes_discarded == 0


def test_parser_byte_at_a_time():
    vals = (1000, 1500, 1500, 1500, 2000)
    parser = ppm.PacketParser()
    out = []
    for byte in ppm.encode_packet(vals):
        assert out == []
        out += parser.feed(bytes([byte]))
    assert out == [vals]


def test_mapping_helpers():
    assert ppm.throttle_to_us(0.0) == 1000
    assert ppm.throttle_to_us(1.0) == 2000
    assert ppm.throttle_to_us(0.18) == 1180
    assert ppm.throttle_to_us(-0.5) == 1000  # clamped
    assert ppm.throttle_to_us(7.0) == 2000
    assert ppm.axis_to_us(0.0) == 1500
    assert ppm.axis_to_us(-1.0) == 1000
    assert ppm.axis_to_us(1.0) == 2000
    assert ppm.axis_to_us(0.5) == 1750
    assert ppm.axis_to_us(-3.0) == 1000
    assert ppm.axis_to_us(3.0) == 2000
    with pytest.raises(ValueError):
        ppm.throttle_to_us(float("nan"))
    with pytest.raises(ValueError):
        ppm.axis_to_us(float("nan"))
    for us in (1000, 1250, 1500, 1750, 2000):
        assert ppm.axis_to_us(ppm.us_to_axis(us)) == us
        assert ppm.throttle_to_us(ppm.us_to_throttle(us)) == us
    ch = ppm.channels_from_commands(0.18, 0.0, -0.2, 0.5)
    assert ch == (1180, 1500, 1400, 1750, 2000)
    assert ppm.PacketParser().feed(ppm.encode_packet(ch)) == [ch]
