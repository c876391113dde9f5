"""One MAVLink 2 UDP endpoint for every aircraft, each with its own signing key.

pymavlink's ``mavutil`` UDP connection has one parser and so one signing key
for all peers. The SOC needs a key per aircraft (a stolen key of one aircraft
must not let anyone command the others), so the endpoint owns the UDP socket
and keeps one pymavlink ``MAVLink`` codec per aircraft system id, each with
its own :class:`safetaxi.wire.mavlink.signing.SigningPolicy` (the companion's
policy: HMAC checked first, replay table persisted per aircraft in the SOC's
signing state file, nothing accepted unsigned, MAVLink 1 refused).

Demultiplexing: a datagram goes to the codec of the system id in its first
packet's header (a MAVLink packet never spans datagrams; a datagram holds the
packets of one sender). Datagrams from unknown system ids are dropped and
counted (we have no key to check them). An aircraft's reply address is the
source of its last datagram that held at least one correctly signed packet,
so an unsigned, forged or replayed packet can never redirect our commands.

``forward`` (optional) gets the accepted packets of each datagram, joined,
byte for byte as received (``soc.gcs``: a stock GCS beside the SOC); rejected
packets are never forwarded.

Every datagram's processing time (parse + forward + the caller's handler) is
kept for the benchmark (``processing_ms``).
"""
from __future__ import annotations

import asyncio
import collections
import logging
import socket
import time
from typing import Any, Callable

from safetaxi.wire.mavlink.dialect import COMP_MISSIONPLANNER, mavlink
from safetaxi.wire.mavlink.signing import SigningPolicy, SigningStateStore
from safetaxi.wire.mavlink.url import LinkUrl

log = logging.getLogger("soc.mavlink")

Handler = Callable[["AircraftLink", Any, float], None]


SAVE_INTERVAL_S = 5.0  # SigningPolicy's default persist interval
_GOLDEN = (5 ** 0.5 - 1) / 2

class _Writer:
    def __init__(self, link: "AircraftLink") -> None:
        self.link = link

    def write(self, buf: bytes) -> None:
        self.link._write(bytes(buf))


class AircraftLink:
    """The SOC's end of one aircraft's link (codec + signing + reply address)."""

    def __init__(self, aircraft_id: str, system_id: int, key: bytes, *, soc_system: int,
                 store: SigningStateStore | None, endpoint: "MavlinkEndpoint", persist_phase_s: float = 0.0) -> None:
        self.aircraft_id = aircraft_id
        self.system_id = int(system_id)
        self.endpoint = endpoint
        self.mav = mavlink.MAVLink(_Writer(self), srcSystem=soc_system, srcComponent=COMP_MISSIONPLANNER)
        self.mav.robust_parsing = True
        self.policy = SigningPolicy(key, link_name=f"aircraft-{self.system_id}", state_store=store,
                                    unsigned_whitelist=(), link_id=1, persist_phase_s=persist_phase_s)
        self.policy.attach_mav(self.mav)
        self.address: tuple[str, int] | None = None
        self.received = 0
        self.sent = 0
        self.bad_data = 0
        self.send_errors = 0

    def _write(self, buf: bytes) -> None:
        if self.address is None:
            raise ConnectionError(f"aircraft {self.aircraft_id} has not been heard from yet")
        self.endpoint.sendto(buf, self.address)

    def parse(self, data: bytes) -> list[Any]:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        out: list[Any] = []
        try:
            m = mav.parse_char(data)
            while m is not None:
                out.append(m)
                m = mav.parse_char(b"")
        except Exception as exc:  # a parser error must not stop the SOC
            self.bad_data += 1
            log.debug("aircraft %s: parse error %r", self.aircraft_id, exc)
        good = []
        for m in out:
            if m.get_type() == "BAD_DATA":
                self.bad_data += 1
            else:
                good.append(m)
        self.received += len(good)
        return good

    def send(self, msg: Any) -> bool:
        try:
            self.mav.send(msg)
            self.sent += 1
            return True
        except Exception as exc:
            self.send_errors += 1
            log.warning("aircraft %s: send %s failed: %s", self.aircraft_id, msg.get_type(), exc)
            return False

    def stats(self) -> dict[str, Any]:
        return {"received": self.received, "sent": self.sent, "bad_data": self.bad_data,
                "send_errors": self.send_errors, "address": list(self.address) if self.address else None,
                "signing": self.policy.stats.as_dict()}


def _header_sysid(data: bytes) -> int | None:
    if len(data) >= 10 and data[0] == mavlink.PROTOCOL_MARKER_V2:
        return data[5]
    if len(data) >= 8 and data[0] == mavlink.PROTOCOL_MARKER_V1:
        return data[3]
    return None


class MavlinkEndpoint(asyncio.DatagramProtocol):
    def __init__(self, url: LinkUrl, *, soc_system: int, store: SigningStateStore | None,
                 handler: Handler, clock: Callable[[], float] = time.monotonic,
                 forward: Callable[[bytes], None] | None = None) -> None:
        self.url = url
        self.forward = forward
        self.soc_system = soc_system
        self.store = store
        self.handler = handler
        self.clock = clock
        self.links: dict[int, AircraftLink] = {}
        self.transport: asyncio.DatagramTransport | None = None
        self.unknown_system = collections.Counter()
        self.garbage = 0
        self.handler_errors: collections.Counter[str] = collections.Counter()
        self.datagrams = 0
        self.processing_ms: collections.deque[float] = collections.deque(maxlen=20000)
        #: in lockstep, datagrams wait here for the next TICK (``drain``): then every
        #: message is handled at a simulation time that does not depend on when the
        #: kernel happened to deliver it, and a run is reproducible
        self.deferred: list[tuple[bytes, tuple[str, int]]] | None = None
        self._sock: socket.socket | None = None

    def add_aircraft(self, aircraft_id: str, system_id: int, key: bytes) -> AircraftLink:
        # Golden-ratio phases spread the links' periodic signing-state saves evenly over
        # the save interval, however many aircraft there are.
        phase = (len(self.links) * _GOLDEN) % 1.0 * SAVE_INTERVAL_S
        link = AircraftLink(aircraft_id, system_id, key, soc_system=self.soc_system, store=self.store,
                            endpoint=self, persist_phase_s=phase)
        self.links[int(system_id)] = link
        return link

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        except OSError:
            pass
        sock.bind((self.url.host or "0.0.0.0", int(self.url.port or 0)))
        sock.setblocking(False)
        self._sock = sock
        self.transport, _ = await loop.create_datagram_endpoint(lambda: self, sock=sock)

    @property
    def port(self) -> int:
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])

    def sendto(self, buf: bytes, addr: tuple[str, int]) -> None:
        if self.transport is None:
            raise ConnectionError("endpoint closed")
        self.transport.sendto(buf, addr)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:  # type: ignore[override]
        if self.deferred is not None:
            self.deferred.append((data, addr))
            return
        self._process(data, addr)

    def drain(self) -> int:
        """Handle every deferred datagram and everything still in the socket, in arrival
        order; returns how many. (The transport reads one datagram per loop pass, so
        waiting for it would leave a tick's later datagrams to the next tick.)"""
        pending, self.deferred = self.deferred or [], []
        while self._sock is not None:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on the socket
                continue
            pending.append((data, addr))
        for data, addr in pending:
            self._process(data, addr)
        return len(pending)

    def _process(self, data: bytes, addr: tuple[str, int]) -> None:
        t0 = time.perf_counter()
        self.datagrams += 1
        sysid = _header_sysid(data)
        if sysid is None:
            self.garbage += 1
            return
        link = self.links.get(sysid)
        if link is None:
            self.unknown_system[sysid] += 1
            if self.unknown_system[sysid] in (1, 100, 1000):
                log.warning("MAVLink from unknown system %d at %s:%d dropped (%d so far)", sysid, *addr,
                            self.unknown_system[sysid])
            return
        msgs = link.parse(data)
        if not msgs:
            return
        link.address = (addr[0], int(addr[1]))
        if self.forward is not None:
            self.forward(b"".join(m.get_msgbuf() for m in msgs))
        now = self.clock()
        for m in msgs:
            try:
                self.handler(link, m, now)
            except Exception as exc:  # a value no range check caught: counted, its traceback logged once
                self.handler_errors[m.get_type()] += 1
                n = self.handler_errors[m.get_type()]
                if n == 1:
                    log.exception("error handling %s from aircraft %s", m.get_type(), link.aircraft_id)
                elif n % 1000 == 0:
                    log.error("error handling %s from aircraft %s (%d so far): %r", m.get_type(),
                              link.aircraft_id, n, exc)
        self.processing_ms.append((time.perf_counter() - t0) * 1000.0)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable
        log.debug("endpoint error: %s", exc)

    def persist(self, now: float) -> None:
        for link in self.links.values():
            try:
                link.policy.advance_clock(time.time())
                link.policy.maybe_persist(now)
            except Exception as exc:
                log.error("cannot persist signing state of aircraft %s: %s", link.aircraft_id, exc)

    def close(self) -> None:
        for link in self.links.values():
            try:
                link.policy.close()
            except Exception as exc:
                log.error("cannot persist signing state of aircraft %s: %s", link.aircraft_id, exc)
        if self.transport is not None:
            self.transport.close()
            self.transport = None
            self._sock = None


__all__ = ["AircraftLink", "MavlinkEndpoint"]
