"""Stock ground control stations beside the SOC (``[mavlink] gcs``).

Each configured ``udpout://HOST:PORT`` gets a copy of every MAVLink packet the
SOC accepted from an aircraft (correctly signed with that aircraft's key), byte
for byte as received -- still signed: a GCS without the keys parses signed
MAVLink 2 (it only cannot verify it), so QGroundControl or MAVProxy see each
aircraft under its own system id (HEARTBEAT, GLOBAL_POSITION_INT, ATTITUDE,
ADSB_VEHICLE of its tracked obstacles, STATUSTEXT, ...) as if connected to it.
The SOC adds its own HEARTBEAT (MAV_TYPE_GCS, system ``[soc] system_id``,
component 190, unsigned: the GCS has no key to check, and it carries no
command) so the GCS lists the SOC as a system too.

One direction only: nothing a GCS sends is read (a GCS's commands to the
aircraft are out of scope; they would need the aircraft's keys). A send that
fails (full socket buffer, no route) drops that copy, counted in ``dropped``:
a GCS must never stall or stop the SOC.
"""
from __future__ import annotations

import logging
import socket
from typing import Any, Sequence

from safetaxi.wire.mavlink.dialect import COMP_MISSIONPLANNER, mavlink
from safetaxi.wire.mavlink.url import LinkUrl

log = logging.getLogger("soc.gcs")


class _Writer:
    def __init__(self, out: "GcsOutput") -> None:
        self.out = out

    def write(self, buf: bytes) -> None:
        self.out.forward(bytes(buf))


class GcsOutput:
    """The sending socket to every GCS. Each address is resolved once, here (not per
    packet); ``OSError`` naming the URL when a host does not resolve."""

    def __init__(self, urls: Sequence[LinkUrl], soc_system: int) -> None:
        self.urls = tuple(urls)
        self.addresses: list[tuple[str, int]] = []
        self.mav = mavlink.MAVLink(_Writer(self), srcSystem=soc_system, srcComponent=COMP_MISSIONPLANNER)
        self.sent = 0
        self.dropped = 0
        self._sock: socket.socket | None = None
        for u in self.urls:
            try:
                ip = socket.gethostbyname(str(u.host))
            except OSError as exc:
                raise OSError(f"[mavlink] gcs {u}: cannot resolve {u.host!r}: {exc}") from None
            self.addresses.append((ip, int(u.port or 0)))
        # a socket of its own, not the aircraft endpoint's: what a GCS sends back (its own
        # HEARTBEAT) then never reaches the aircraft demultiplexer
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        self._sock = sock

    def forward(self, data: bytes) -> None:
        if self._sock is None or not data:
            return
        for addr in self.addresses:
            try:
                self._sock.sendto(data, addr)
                self.sent += 1
            except OSError as exc:
                self.dropped += 1
                if self.dropped in (1, 100, 10000):
                    log.warning("GCS %s:%d: send failed (%d dropped so far): %s", *addr, self.dropped, exc)

    def send(self, msg: Any) -> None:
        """One of the SOC's own messages to every GCS, unsigned (its HEARTBEAT)."""
        self.mav.send(msg)

    def stats(self) -> dict[str, Any]:
        return {"gcs": [f"{h}:{p}" for h, p in self.addresses], "sent": self.sent, "dropped": self.dropped}

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


__all__ = ["GcsOutput"]
