"""MAVLink routing between the links of one system (mavlink.io, "Routing"), and re-signing.

The routing rules, as the MAVLink guide states them and mavlink-router and
MAVProxy apply them:

* every link remembers the systems and components it has heard (the source
  ids of the packets it accepted): the routing table;
* a packet without a target, or with ``target_system`` 0, is a broadcast: it
  goes to every other link;
* a packet addressed to (system S, component C) goes to every other link on
  which (S, C) was heard; C = 0 means any component of S; a packet whose
  addressee was never heard is not resent;
* a packet never goes back out on the link it came in on;
* a link may be limited to the packets of one source system (mavlink-router's
  per-endpoint source filter): the SOC's endpoint tells aircraft apart by the
  system id in the header, so a GCS's own packets have no business there;
* the program processes a packet itself when it is a broadcast or addressed
  to its own (system, component) or to its system with component 0.

:class:`RoutingTable` is that logic, pure (links are named by strings).
:func:`resign` gives a forwarded MAVLink 2 packet the signature of the link it
leaves on: header, payload and CRC unchanged (the sender's system, component
and sequence number stay), the old signature replaced by one made with that
link's key, link id and timestamp (MAVLink 2 signing: SHA-256 of key, header,
payload, CRC, link id and timestamp, first 6 bytes). A router that cannot
re-sign would pass the signature of one link to another, which checks it with
its own key and replay table.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

from .dialect import mavlink

SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)


def target_of(msg: Any) -> tuple[int, int]:
    """(target_system, target_component) of a message; (0, 0) for a broadcast or a message
    without target fields."""
    return int(getattr(msg, "target_system", 0) or 0), int(getattr(msg, "target_component", 0) or 0)


@dataclass
class RoutingTable:
    """The routing table of one system (module text)."""

    system_id: int
    component_id: int
    heard: dict[str, set[tuple[int, int]]] = field(default_factory=dict)
    only_system: dict[str, int] = field(default_factory=dict)

    def add_link(self, name: str, *, only_system: int | None = None) -> None:
        self.heard.setdefault(name, set())
        if only_system is not None:
            self.only_system[name] = int(only_system)

    def learn(self, link: str, src_system: int, src_component: int) -> None:
        if (src_system, src_component) != (self.system_id, self.component_id):
            self.heard.setdefault(link, set()).add((int(src_system), int(src_component)))

    def is_local(self, target: tuple[int, int]) -> bool:
        ts, tc = target
        return ts == 0 or (ts == self.system_id and tc in (0, self.component_id))

    def links_for(self, link_in: str, src_system: int, target: tuple[int, int]) -> list[str]:
        """The links a packet of ``src_system`` that came in on ``link_in`` goes out on."""
        ts, tc = target
        out = []
        for name, heard in self.heard.items():
            if name == link_in or self.only_system.get(name, src_system) != src_system:
                continue
            if ts == 0 or any(s == ts and (tc == 0 or c == tc) for s, c in heard):
                out.append(name)
        return out

    def route(self, link_in: str, msg: Any) -> tuple[bool, list[str]]:
        """Learn the sender of an accepted message and say where it goes:
        (process it here?, links to forward it on)."""
        src = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        self.learn(link_in, *src)
        if src == (self.system_id, self.component_id):
            return False, []  # our own packet looped back: never again
        target = target_of(msg)
        if target[0] == self.system_id and target[1] == self.component_id:
            return True, []
        return self.is_local(target), self.links_for(link_in, src[0], target)

    def known(self) -> dict[str, list[tuple[int, int]]]:
        return {k: sorted(v) for k, v in self.heard.items()}


def resign(raw: bytes | bytearray, key: bytes, link_id: int, timestamp: int) -> bytes:
    """A MAVLink 2 packet signed for another link (module text); ``ValueError`` for MAVLink 1
    (it cannot be signed) or a buffer that is not one whole MAVLink 2 packet."""
    buf = bytes(raw)
    if not buf or buf[0] != mavlink.PROTOCOL_MARKER_V2 or len(buf) < mavlink.HEADER_LEN_V2 + 2:
        raise ValueError("not a MAVLink 2 packet")
    body_len = mavlink.HEADER_LEN_V2 + buf[1] + 2  # header (incl. STX) + payload + CRC
    signed = bool(buf[2] & mavlink.MAVLINK_IFLAG_SIGNED)
    if len(buf) != body_len + (SIGNATURE_LEN if signed else 0):
        raise ValueError("not one whole MAVLink 2 packet")
    head = bytearray(buf[:body_len])
    head[2] |= mavlink.MAVLINK_IFLAG_SIGNED
    head += bytes([link_id & 0xFF]) + int(timestamp).to_bytes(6, "little")
    return bytes(head) + hashlib.sha256(bytes(key) + bytes(head)).digest()[:6]


__all__ = ["RoutingTable", "target_of", "resign", "SIGNATURE_LEN"]
