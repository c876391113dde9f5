"""Qualisys motion capture client (Qualisys' own ``qtm_rt`` SDK, asyncio).

URL: ``qtm://HOST[:PORT]?body=NAME[&frames=allframes|frequency:N][&version=1.25][&timeout=5]``
(:mod:`safetaxi.wire.mocap_url`).

Flow (:class:`QtmClient`)::

    client = QtmClient(parse_mocap_url(url), estimator, clock=clock)
    await client.connect()   # qtm_rt.connect + getparameters 6d -> body names
    await client.start()     # streamframes <frames> 6d; every packet -> estimator
    ...
    await client.close()     # streamframes stop + disconnect

Each 6D packet: the QTM timestamp (us) -> seconds; for every body of the
parameters XML (same order as in the component): position mm, rotation from
the nine column-major floats (``R = np.array(m).reshape(3, 3).T``), NaN when
occluded -> ``rotation=None`` -> :meth:`StateEstimator.update`
(which rejects and counts it). Bodies the estimator does not know (not the
own body, not a configured obstacle) are ignored and counted in
``ignored_bodies`` (once per name at connect time, and per sample in the
estimator's ``ignored``).

Time base. QTM timestamps are QTM's clock (microseconds since its measurement
started), not the companion's. With ``clock`` given, samples are re-stamped
into that clock: ``t = t_qtm + offset`` with ``offset = min over packets of
(clock.now() - t_qtm)`` (the smallest observed latency; so dt between samples
is QTM's exact dt, and ``estimator.age(clock.now())`` is the true staleness plus
the minimum transport latency). A QTM timestamp going backwards (a new
measurement in QTM) resets the offset (``timestamp_resets``). Without
``clock``, raw QTM seconds are handed over.

Deferred frames (``deferred=True``, the lockstep clock): a frame is not taken
in when its bytes arrive but at :meth:`QtmClient.take_pending`, which the
companion calls on each TICK before its step. The clock then reads the TICK's
time, whatever tick the frame arrived at, so the re-stamping above does not
depend on how many ticks the harness let pass (it skips idle ones). At most
:data:`MAX_PENDING_FRAMES` wait; beyond that the oldest go (``pending_dropped``).

Malformed input. ``qtm_rt``'s own receiver raises out of ``data_received``
on a packet type it does not know (and the connection dies), and trusts the
size field of each header (a size of 0x7FFFFFF0 makes it wait for 2 GiB while
the socket still looks connected; a size below the header's makes it loop).
After connecting, the client swaps in :class:`GuardedReceiver`, which frames
the same bytes with bounds: a packet of unknown type, or one whose handler
fails, is dropped and counted (``malformed_packets``) and the stream goes on;
a size outside ``[8, MAX_PACKET_BYTES]`` means the framing is lost (a TCP
stream cannot be re-synchronised): counted (``framing_errors``), the
connection is closed and the companion reconnects. Independently of the
socket, the runtime watches the stream's *frame clock*: connected but no
frame for :data:`STALL_S` -> the stream is wedged, it reconnects
(``stalls``).

The module imports nothing from ``hil``; tests use
``hil.emulators.qtm_server.QtmServer``.
"""
from __future__ import annotations

import asyncio
import logging
import math
import xml.etree.ElementTree as ET
from collections import deque
from typing import Any, Callable, Optional
import numpy as np

from companion.estimator import StateEstimator
from safetaxi.wire.mocap_url import MocapUrl, parse_mocap_url

LOG = logging.getLogger(__name__)

__all__ = ["MocapUrl", "MocapError", "QtmClient", "GuardedReceiver", "parse_mocap_url", "body_names_from_xml",
           "MAX_PACKET_BYTES", "STALL_S"]

#: the largest QTM RT packet accepted: a 6D frame of 1,000 bodies is ~80 kB, a parameters
#: XML of a large system a few MB
MAX_PACKET_BYTES = 16 * 2**20
#: deferred frames kept between two takes: 1 s at QTM's highest streaming rate in the harness
MAX_PENDING_FRAMES = 1000
#: a connected stream with no frame for this long (the companion's clock) is wedged
STALL_S = 2.0


class MocapError(RuntimeError):
    """Cannot connect / QTM refused / own body not defined."""


class GuardedReceiver:
    """``qtm_rt``'s packet framing with bounds (see module text); same handlers, same parsing."""

    def __init__(self, protocol: Any, on_malformed: Callable[[str], None],
                 on_framing_lost: Callable[[str], None]) -> None:
        self._protocol = protocol  # qtm_rt.protocol.QTMProtocol: its pending requests
        self._inner = protocol._receiver  # qtm_rt.receiver.Receiver: its handlers and _parse_received
        self._buf = bytearray(self._inner._received_data)
        self.on_malformed = on_malformed
        self.on_framing_lost = on_framing_lost
        self.lost = False

    def data_received(self, data: bytes) -> None:
        from qtm_rt.packet import QRTPacketType, RTheader

        answers = (QRTPacketType.PacketError, QRTPacketType.PacketCommand, QRTPacketType.PacketXML)
        if self.lost:
            return
        self._buf += data
        h = RTheader.size
        pos = 0
        while len(self._buf) - pos >= h:
            size, ptype = RTheader.unpack_from(self._buf, pos)
            if not h <= size <= MAX_PACKET_BYTES:
                self.lost = True
                self._buf.clear()
                self.on_framing_lost(f"packet size {size} outside [{h}, {MAX_PACKET_BYTES}]")
                return
            if len(self._buf) - pos < size:
                break
            payload = bytes(self._buf[pos + h:pos + size])
            pos += size
            try:
                kind = QRTPacketType(ptype)
            except ValueError:
                kind = None
            if kind not in self._inner._handlers:
                self.on_malformed(f"unknown packet type {ptype}")
                continue
            if kind in answers and not self._protocol.request_queue:
                self.on_malformed(f"{kind.name} answering no request")  # qtm_rt would log each one
                continue
            try:
                self._inner._parse_received(payload, ptype)
            except Exception as exc:  # one bad packet must not end the stream
                self.on_malformed(f"type {ptype}: {exc!r}")
        del self._buf[:pos]


def body_names_from_xml(xml: Any) -> list[str]:
    """6D body names in component order from a QTM parameters document (bytes or str)."""
    root = ET.fromstring(xml)
    return [(e.text or "").strip() for e in root.findall("*/Body/Name")]


def rotation_from_matrix9(m: Any) -> Optional[np.ndarray]:
    """QTM's nine column-major floats -> 3x3 ``R[row][col]``; ``None`` if any is NaN."""
    vals = [float(v) for v in m]  # plain floats, not numpy: every body of every frame
    if len(vals) != 9:
        raise ValueError(f"a QTM rotation matrix has 9 values, got {len(vals)}")
    if not all(map(math.isfinite, vals)):
        return None
    return np.array(vals).reshape(3, 3).T


class QtmClient:
    """Streams 6D frames from QTM into a :class:`StateEstimator` (see module docstring).

    ``on_frame(t, frame_number, samples)`` (optional) is called after each frame has
    been handed to the estimator, e.g. to wake the control loop.
    """

    def __init__(
        self,
        url: MocapUrl | str,
        estimator: StateEstimator,
        *,
        clock: Any = None,
        on_frame: Optional[Callable[[float, int, list], None]] = None,
        on_disconnect: Optional[Callable[[Optional[BaseException]], None]] = None,
        deferred: bool = False,
    ) -> None:
        self.url = parse_mocap_url(url) if isinstance(url, str) else url
        if self.url.body != estimator.own_body:
            raise ValueError(f"mocap body {self.url.body!r} != estimator own body {estimator.own_body!r}")
        self.estimator = estimator
        self.clock = clock
        self.on_frame = on_frame
        self._on_disconnect_cb = on_disconnect
        self.conn: Any = None
        self.body_names: list[str] = []
        self.ignored_bodies: set[str] = set()
        self.streaming = False
        self.connected = False
        self.disconnects = 0
        self.frames = 0
        self.samples_accepted = 0
        self.samples_rejected = 0
        self.callback_errors = 0
        self.timestamp_resets = 0
        self.malformed_packets = 0
        self.framing_errors = 0
        self.stalls = 0
        self.own_streak = 0  # consecutive frames with a valid own pose (reset by a bad one or a stall)
        self.last_frame_at: Optional[float] = None  # the companion's clock at the last frame
        self._warned = 0
        self.last_frame_number: Optional[int] = None
        self.last_qtm_time: Optional[float] = None
        self.offset: Optional[float] = None
        self.deferred = deferred
        self._pending: deque[Any] = deque(maxlen=MAX_PENDING_FRAMES)
        self.pending_dropped = 0

    # ------------------------------------------------------------ lifecycle
    async def connect(self) -> list[str]:
        """Connect and read the 6D body names; ``MocapError`` on failure."""
        import qtm_rt

        u = self.url
        conn = await qtm_rt.connect(u.host, port=u.port, version=u.version,
                                    on_disconnect=self._disconnected, timeout=u.timeout)
        if conn is None:
            raise MocapError(f"cannot connect to QTM at {u.host}:{u.port} (protocol {u.version})")
        self.conn = conn
        self.connected = True
        protocol = conn._protocol  # qtm-rt 3.1.0 (pinned): the receiver it frames packets with
        protocol._receiver = GuardedReceiver(protocol, self._malformed, self._framing_lost)
        try:
            xml = await asyncio.wait_for(conn.get_parameters(parameters=["6d"]), u.timeout)
            names = body_names_from_xml(xml)
        except Exception as e:
            await self.close()
            raise MocapError(f"QTM at {u.host}:{u.port}: cannot read 6D parameters: {e}") from e
        if u.body not in names:
            await self.close()
            raise MocapError(f"QTM at {u.host}:{u.port}: body {u.body!r} not defined "
                             f"(6D bodies: {names})")
        self.body_names = names
        known = self.estimator.known_bodies
        self.ignored_bodies = {n for n in names if n not in known}
        missing = sorted(set(self.estimator.tracks) - set(names))
        if missing:
            LOG.warning("configured obstacle bodies not defined in QTM: %s", missing)
        return names

    async def start(self) -> None:
        """Start streaming 6D frames (``MocapError`` if QTM refuses)."""
        if self.conn is None:
            raise MocapError("not connected")
        try:
            await self.conn.stream_frames(components=["6d"], frames=self.url.frames,
                                          on_packet=self._on_packet)
        except Exception as e:
            raise MocapError(f"QTM refused streamframes: {e}") from e
        self.streaming = True

    async def stop(self) -> None:
        if self.conn is not None and self.streaming and self.connected:
            try:
                await asyncio.wait_for(self.conn.stream_frames_stop(), self.url.timeout)
            except Exception:  # disconnected meanwhile
                pass
        self.streaming = False

    async def close(self) -> None:
        await self.stop()
        conn, self.conn = self.conn, None
        if conn is not None and conn.has_transport():
            conn.disconnect()
        self.connected = False

    async def __aenter__(self) -> "QtmClient":
        await self.connect()
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def _malformed(self, why: str) -> None:
        self.malformed_packets += 1
        self._warn(f"QTM packet dropped: {why} ({self.malformed_packets} so far)")

    def _framing_lost(self, why: str) -> None:
        self.framing_errors += 1
        self._warn(f"QTM stream framing lost: {why}: reconnecting")
        if self.conn is not None and self.conn.has_transport():
            self.conn.disconnect()

    def _warn(self, text: str) -> None:
        self._warned += 1
        if self._warned <= 10 or self._warned % 100 == 0:  # a flood of bad packets is no flood of lines
            LOG.warning("%s", text)

    def stalled(self, now: float) -> bool:
        """Connected and streaming, but no frame for :data:`STALL_S` (the first one included)."""
        if not (self.connected and self.streaming):
            return False
        if self.last_frame_at is None:
            self.last_frame_at = now  # the stream started: its clock starts now
        return now - self.last_frame_at > STALL_S

    async def restart(self) -> None:
        """Drop a wedged stream (the caller reconnects)."""
        self.stalls += 1
        self.own_streak = 0
        self.last_frame_at = None
        await self.close()

    def _disconnected(self, exc: Optional[BaseException]) -> None:
        self.connected = False
        self.streaming = False
        self.disconnects += 1
        if self._on_disconnect_cb is not None:
            self._on_disconnect_cb(exc)

    # ------------------------------------------------------------ data
    def _time(self, t_qtm: float) -> float:
        if self.last_qtm_time is not None and t_qtm < self.last_qtm_time:
            self.timestamp_resets += 1
            self.offset = None
        self.last_qtm_time = t_qtm
        if self.clock is None:
            return t_qtm
        lat = float(self.clock.now()) - t_qtm
        if self.offset is None or lat < self.offset:
            self.offset = lat
        return t_qtm + self.offset

    def _on_packet(self, packet: Any) -> None:
        if self.deferred:
            if len(self._pending) == MAX_PENDING_FRAMES:
                self.pending_dropped += 1
            self._pending.append(packet)
            return
        self._take(packet)

    def take_pending(self) -> None:
        """Take in the deferred frames, oldest first (a no-op unless ``deferred``). The newest
        one has the smallest latency of the batch: it sets the offset before any is stamped,
        so that the older ones get their capture times too, not the time of the take."""
        batch = list(self._pending)
        self._pending.clear()
        if batch and self.clock is not None:
            stamps = [p.timestamp / 1e6 for p in batch]
            last = self.last_qtm_time
            if all(b > a for a, b in zip(stamps, stamps[1:])) and (last is None or stamps[0] >= last):
                lat = float(self.clock.now()) - stamps[-1]  # (a QTM time reset inside: stamped one by one)
                if self.offset is None or lat < self.offset:
                    self.offset = lat
        for packet in batch:
            self._take(packet)

    def _take(self, packet: Any) -> None:
        try:
            self.handle_packet(packet)
        except Exception as exc:  # never let one bad packet kill the SDK's protocol
            self.callback_errors += 1
            if self.callback_errors == 1:  # the traceback once, then counted
                LOG.exception("error handling a QTM packet")
            else:
                self._warn(f"error handling a QTM packet ({self.callback_errors} so far): {exc!r}")

    def handle_packet(self, packet: Any) -> None:
        """Process one ``qtm_rt`` packet (public for replay / tests)."""
        got = packet.get_6d()
        if got is None or got[0] is None:
            return
        _info, bodies = got
        t = self._time(packet.timestamp / 1e6)
        if self.clock is not None:
            self.last_frame_at = float(self.clock.now())
        self.frames += 1
        self.last_frame_number = packet.framenumber
        est = self.estimator
        samples = []
        for name, (pos, rot) in zip(self.body_names, bodies):
            position = (pos.x, pos.y, pos.z)
            r = rotation_from_matrix9(rot.matrix)
            if r is None or not all(math.isfinite(v) for v in position):
                r = None
            samples.append((name, position, r))
            ok = est.update(name, t, position, r)
            if ok:
                self.samples_accepted += 1
            elif name in est.known_bodies:
                self.samples_rejected += 1
            if name == est.own_body:
                self.own_streak = self.own_streak + 1 if ok else 0
        if self.on_frame is not None:
            self.on_frame(t, packet.framenumber, samples)
