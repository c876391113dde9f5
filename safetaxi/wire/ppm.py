"""Codec for the Arduino PPM converter's serial protocol (computer -> Arduino).

Pure: no I/O, no clock. The companion encodes commands with
:func:`encode_packet`; the HIL firmware emulator
(:mod:`hil.emulators.ppm_converter`) decodes them with :class:`PacketParser`,
which follows the firmware's byte-wise parser.

Wire format (57600 baud, 8N1), one 14-byte packet per command::

    0xFF 0xFF | ch0 lo, ch0 hi | ... | ch4 lo, ch4 hi | sum lo, sum hi

* five channel values, little-endian ``uint16``, in microseconds of PPM pulse
  width, channel order "TAERM": throttle, aileron, elevator, rudder, mode;
* checksum: little-endian ``uint16``, the wrapping 16-bit sum of the five
  channel values (``sum(values) & 0xFFFF``).
  Example: ``1000,1500,1500,1500,2000`` -> checksum ``7500``.

The firmware does no range check: whatever 16-bit values arrive are output.
Keeping commands inside 1000..2000 us is the sender's job (the mapping helpers
below clamp).

Sign conventions on the aircraft (from the lab's stack): rudder > 1500 us is
yaw left; the elevator is inverted; mode 1000 us is manual, 2000 us is
stabilised (older code sent 1900 us).
"""
from __future__ import annotations

import math
import struct
from typing import Sequence

# --------------------------------------------------------------------------
# Protocol constants (the one place they are defined)
# --------------------------------------------------------------------------
BAUD_RATE = 57600
HEADER = b"\xff\xff"
HEADER_BYTE = 0xFF
NUM_CHANNELS = 5
PACKET_SIZE = len(HEADER) + 2 * NUM_CHANNELS + 2  # 14 bytes
PAYLOAD_SIZE = PACKET_SIZE - len(HEADER)  # 12 bytes: 5 channels + checksum

CHANNEL_ORDER = ("throttle", "aileron", "elevator", "rudder", "mode")  # "TAERM"
THROTTLE, AILERON, ELEVATOR, RUDDER, MODE = range(NUM_CHANNELS)

PULSE_MIN_US = 1000
PULSE_CENTER_US = 1500
PULSE_MAX_US = 2000

MODE_MANUAL_US = 1000
MODE_STABILIZED_US = 2000
MODE_STABILIZED_LEGACY_US = 1900  # what older lab code sent

#: Values the firmware outputs from power-up until the first valid packet.
BOOT_VALUES = (1000, 1500, 1500, 1500, 1900)
#: Values the firmware holds once no valid packet arrived for WATCHDOG_TIMEOUT_S.
FAILSAFE_VALUES = (1000, 1500, 1500, 1500, 2000)
WATCHDOG_TIMEOUT_S = 1.0

PPM_FRAME_S = 0.022  # one PPM frame every 22 ms
PPM_PULSE_LOW_US = 300  # separator pulses are 300 us low, idle level high
PPM_SLOTS = 11  # slots per frame, of which NUM_CHANNELS are driven
SERIAL_POLL_S = 0.020  # the firmware's loop polls the serial port about every 20 ms

COMMAND_RATE_HZ = 10.0  # rate at which the lab's companion sent commands

_PACKET_STRUCT = struct.Struct("<2s5HH")
_VALUES_STRUCT = struct.Struct("<5HH")


def checksum(channels: Sequence[int]) -> int:
    """Wrapping 16-bit sum of the channel values (no validation)."""
    return sum(int(c) for c in channels) & 0xFFFF


def _validate_channels(channels: Sequence[int]) -> tuple[int, ...]:
    try:
        values = tuple(channels)
    except TypeError:
        raise ValueError(
            f"channels must be a sequence of {NUM_CHANNELS} ints, got {type(channels).__name__}"
        ) from None
    if len(values) != NUM_CHANNELS:
        raise ValueError(
            f"expected {NUM_CHANNELS} channel values (order {'/'.join(CHANNEL_ORDER)}), "
            f"got {len(values)}"
        )
    out = []
    for name, v in zip(CHANNEL_ORDER, values):
        # bool is an int subclass but is certainly a mistake here; numpy ints
        # are accepted via __index__.
        if isinstance(v, bool) or not hasattr(v, "__index__"):
            raise ValueError(f"channel {name!r} must be an int, got {v!r} ({type(v).__name__})")
        iv = v.__index__()
        if not 0 <= iv <= 0xFFFF:
            raise ValueError(f"channel {name!r} = {iv} does not fit in uint16 (0..65535)")
        out.append(iv)
    return tuple(out)


def encode_packet(channels: Sequence[int]) -> bytes:
    """Encode five channel values (TAERM, microseconds) into a 14-byte packet.

    Raises ``ValueError`` unless ``channels`` holds exactly five ints in
    0..65535. (Values outside 1000..2000 us are legal on the wire, as the
    firmware does no range check; use the mapping helpers to stay in range.)
    """
    values = _validate_channels(channels)
    return _PACKET_STRUCT.pack(HEADER, *values, checksum(values))


def decode_packet(packet: bytes) -> tuple[int, ...]:
    """Decode one complete 14-byte packet; ``ValueError`` on bad header/length/checksum."""
    packet = bytes(packet)
    if len(packet) != PACKET_SIZE:
        raise ValueError(f"a packet is {PACKET_SIZE} bytes, got {len(packet)}")
    header, *rest = _PACKET_STRUCT.unpack(packet)
    if header != HEADER:
        raise ValueError(f"bad header {header.hex()}, expected {HEADER.hex()}")
    values, csum = tuple(rest[:NUM_CHANNELS]), rest[NUM_CHANNELS]
    if checksum(values) != csum:
        raise ValueError(f"bad checksum {csum}, expected {checksum(values)}")
    return values


class PacketParser:
    """Byte-wise streaming parser that behaves like the converter firmware.

    States: hunt for the first ``0xFF``; then a second ``0xFF`` (anything else
    returns to hunting); then collect 12 payload bytes (5 values + checksum);
    then verify the checksum. A packet with a bad checksum is dropped silently
    and the parser returns to hunting *after* the dropped packet (it does not
    rescan the dropped bytes for a header, as a simple byte-wise state machine
    would not). As in the firmware, a stray ``0xFF`` right before a real header
    makes the parser take the real header's second ``0xFF`` as payload; that
    packet is then usually lost to a checksum failure and the parser
    resynchronises on the next header.

    Counters:

    * ``packets_ok``: packets with a valid checksum (returned by :meth:`feed`);
    * ``bad_checksum``: complete packets dropped for a bad checksum;
    * ``bytes_discarded``: bytes skipped while hunting for a header (bytes of
      bad-checksum packets are not included: they are counted by
      ``bad_checksum``, 14 bytes each).
    """

    _HUNT1, _HUNT2, _PAYLOAD = range(3)

    def __init__(self) -> None:
        self.packets_ok = 0
        self.bad_checksum = 0
        self.bytes_discarded = 0
        self._state = self._HUNT1
        self._payload = bytearray()

    def reset(self) -> None:
        """Drop a partial packet and hunt for a header again (counters kept)."""
        self._state = self._HUNT1
        self._payload.clear()

    @property
    def in_packet(self) -> bool:
        """True while part of a packet (header or payload) has been consumed."""
        return self._state != self._HUNT1

    def feed(self, data: bytes) -> list[tuple[int, ...]]:
        """Consume bytes; return the channel tuples of the valid packets completed."""
        out: list[tuple[int, ...]] = []
        for b in bytes(data):
            if self._state == self._HUNT1:
                if b == HEADER_BYTE:
                    self._state = self._HUNT2
                else:
                    self.bytes_discarded += 1
            elif self._state == self._HUNT2:
                if b == HEADER_BYTE:
                    self._state = self._PAYLOAD
                    self._payload.clear()
                else:
                    # the lone 0xFF and this byte were not a header
                    self.bytes_discarded += 2
                    self._state = self._HUNT1
            else:
                self._payload.append(b)
                if len(self._payload) == PAYLOAD_SIZE:
                    *vals, csum = _VALUES_STRUCT.unpack(bytes(self._payload))
                    self._payload.clear()
                    self._state = self._HUNT1
                    if checksum(vals) == csum:
                        self.packets_ok += 1
                        out.append(tuple(vals))
                    else:
                        self.bad_checksum += 1
        return out


# --------------------------------------------------------------------------
# Mapping helpers (normalised command -> pulse width)
# --------------------------------------------------------------------------
def _finite(x: float, name: str) -> float:
    x = float(x)
    if math.isnan(x):
        raise ValueError(f"{name} is NaN")
    return x


def throttle_to_us(throttle: float) -> int:
    """Throttle 0..1 -> 1000..2000 us, linearly; clamped to [0, 1]; rounded.

    0 -> 1000 us (motor off), 1 -> 2000 us (full). NaN raises ``ValueError``
    (a NaN command is a bug upstream, not something to send as "off" silently).
    """
    x = min(1.0, max(0.0, _finite(throttle, "throttle")))
    return int(round(PULSE_MIN_US + x * (PULSE_MAX_US - PULSE_MIN_US)))


def axis_to_us(value: float) -> int:
    """Axis -1..1 -> 1000..2000 us, linearly (0 -> 1500); clamped to [-1, 1]; rounded.

    No sign flipping here: the aircraft's conventions (rudder > 1500 us is yaw
    left, elevator inverted) belong to the caller that knows the airframe.
    NaN raises ``ValueError``.
    """
    x = min(1.0, max(-1.0, _finite(value, "axis value")))
    half = (PULSE_MAX_US - PULSE_MIN_US) / 2
    return int(round(PULSE_CENTER_US + x * half))


def us_to_throttle(us: int) -> float:
    """Inverse of :func:`throttle_to_us` (clamped to 0..1)."""
    x = (us - PULSE_MIN_US) / (PULSE_MAX_US - PULSE_MIN_US)
    return min(1.0, max(0.0, x))


def us_to_axis(us: int) -> float:
    """Inverse of :func:`axis_to_us` (clamped to -1..1)."""
    x = (us - PULSE_CENTER_US) / ((PULSE_MAX_US - PULSE_MIN_US) / 2)
    return min(1.0, max(-1.0, x))


def channels_from_commands(
    throttle: float,
    aileron: float = 0.0,
    elevator: float = 0.0,
    rudder: float = 0.0,
    mode_us: int = MODE_STABILIZED_US,
) -> tuple[int, int, int, int, int]:
    """Build a TAERM channel tuple from normalised commands (no sign conventions applied)."""
    return (
        throttle_to_us(throttle),
        axis_to_us(aileron),
        axis_to_us(elevator),
        axis_to_us(rudder),
        int(mode_us),
    )
