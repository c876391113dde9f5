"""A MAVLink 2 datagram's header, read without decoding the packet (MAVLink 2 framing:
``STX 0xFD, len, incompat_flags, compat_flags, seq, sysid, compid, msgid`` (24 bits,
little-endian), the payload, a 2-byte CRC and, with incompat flag 0x01, a 13-byte signature).

For a peer that only counts some messages (the HIL's SOC side counts the telemetry it does not
read): nothing here checks the CRC or the signature, so what it says is a claim, not a
verified packet; read a packet whose content matters through the dialect's parser.
"""
from __future__ import annotations

from typing import Optional

STX_V2 = 0xFD
_HEADER = 10  # bytes before the payload
_CRC = 2
_SIGNATURE = 13
_SIGNED = 0x01


def peek(datagram: bytes) -> Optional[tuple[int, int, int]]:
    """``(system id, component id, message id)`` of a datagram that is exactly one MAVLink 2
    packet, else None (MAVLink 1, several packets, truncated: the caller parses it)."""
    if len(datagram) < _HEADER + _CRC or datagram[0] != STX_V2:
        return None
    size = _HEADER + datagram[1] + _CRC + (_SIGNATURE if datagram[2] & _SIGNED else 0)
    if size != len(datagram):
        return None
    return datagram[5], datagram[6], datagram[7] | datagram[8] << 8 | datagram[9] << 16


__all__ = ["peek", "STX_V2"]
