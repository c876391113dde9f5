"""Emulation of a Qualisys QTM real-time (RT) server, enough for 6D streaming.

Qualisys' own Python SDK (``qtm-rt``, import ``qtm_rt``) connects to it as to
a real QTM::

    conn = await qtm_rt.connect("127.0.0.1", port=server.port, version="1.25")
    xml = await conn.get_parameters(parameters=["6d"])
    names = [e.text.strip() for e in ET.fromstring(xml).findall("*/Body/Name")]
    await conn.stream_frames(components=["6d"], frames="frequency:100", on_packet=cb)
    ...  # cb(packet): info, bodies = packet.get_6d(); bodies[i] = (position, rotation)
    await conn.stream_frames_stop()

The binary encoding lives in :mod:`safetaxi.wire.qtm_frame`. The
harness owns time: a frame exists only when it calls :meth:`QtmServer.publish`
(or :class:`FramePacer` does, from an injected ``now()``), so lockstep runs
are deterministic. :meth:`QtmServer.publish` must be called from the thread
that runs the server's event loop.

QTM conventions emulated
------------------------
* little-endian port (default 22223); every packet ``uint32 size, uint32 type``;
* on connect the server sends the command packet "QTM RT Interface connected";
* "version X.Y" answers "Version set to X.Y" for 1.8..1.26, else an error
  packet "Version NOT supported"; "version" alone answers "Version is X.Y";
* "qtmversion", "byteorder", "getstate" (answered with an event packet),
  "takecontrol"/"releasecontrol" are answered like QTM does;
* "getparameters all|general|6d ..." answers an XML packet; bodies are listed
  under ``The_6D/Body/Name`` in the order used by every 6D component;
* "streamframes <allframes|frequency:n|frequencydivisor:n> <components>" with
  components among 6D and 6DRes (case-insensitive). QTM sends no command reply
  to it; the stream simply starts. Here the stream starts with the latest
  published frame, or, if there is none yet, a "no more data" packet (what QTM
  sends when no measurement is running). Either one completes ``qtm_rt``'s
  ``stream_frames()``. "frequency:n" is turned into a frame divisor
  ``round(frequency_hz / n)`` of the emulated camera frequency (default
  100 Hz), counted on frame numbers. "streamframes stop" stops (no reply);
* "getcurrentframe <components>" answers one data packet with the latest
  frame, or an error packet "No data available" before the first frame;
* units: positions in millimetres in QTM's global frame; rotation matrices
  column-major on the wire (see ``qtm_frame``); timestamps in microseconds
  (as given to ``publish``); occluded bodies are all-NaN;
* anything else (unknown or malformed command, XML settings, unexpected packet
  type) gets an error packet (``qtm_rt`` raises ``QRTCommandException``); a
  packet header that cannot be valid (size < 8 or huge) gets an error packet and
  that connection is closed. Nothing a client sends stops the server.
* a client whose TCP send buffer backs up beyond ``max_client_buffer`` bytes
  skips frames (counted in ``frames_dropped``) instead of growing memory, as QTM
  drops frames for slow TCP clients.

Held frames (``hold_frames=True``, the lockstep harness and replay): a frame is
queued per client and written at the next :meth:`QtmServer.flush` (or before
anything else sent to that client, so the order on the wire stays). A lockstep
client takes frames on its TICK's time whenever their bytes arrive, so flushing
just before the TICKs changes nothing it computes, and saves a write and a
wake-up of each client per frame.
"""
from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Callable, Mapping, Optional, Sequence

from safetaxi.wire import qtm_frame as qf

LOG = logging.getLogger(__name__)

EMULATED_QTM_VERSION = "QTM Version is 2024.2 (build 0, SAFE-TAXI HIL emulator)"


@dataclass
class _Stream:
    components: tuple[int, ...]
    divisor: int
    last_frame: Optional[int] = None


@dataclass
class _ClientState:
    peer: object = None
    version: str = qf.DEFAULT_VERSION
    stream: Optional[_Stream] = None
    is_master: bool = False
    frames_sent: int = 0
    errors_sent: int = 0


class _Session(asyncio.Protocol):
    """One client connection."""

    def __init__(self, server: "QtmServer") -> None:
        self._server = server
        self._reader = qf.PacketReader()
        self.held: list[bytes] = []  # frames waiting for a flush (hold_frames)
        self.held_bytes = 0
        self.transport: Optional[asyncio.Transport] = None
        self.state = _ClientState()

    # ------------------------------------------------------------ asyncio
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.state.peer = transport.get_extra_info("peername")
        self._server._sessions.add(self)
        self.send(qf.encode_command(qf.WELCOME_MESSAGE))

    def connection_lost(self, exc: Optional[Exception]) -> None:
        self._server._sessions.discard(self)
        self._server._notify()
        self.transport = None

    def data_received(self, data: bytes) -> None:
        try:
            packets = self._reader.feed(data)
        except ValueError as e:
            self.error(f"Parse error: {e}")
            LOG.warning("closing QTM client %s: %s", self.state.peer, e)
            if self.transport is not None:
                self.transport.close()
            return
        for ptype, payload in packets:
            try:
                self._server.commands_received += 1
                self._handle(ptype, payload)
            except Exception:  # never let one client's packet take the server down
                LOG.exception("error handling packet from %s", self.state.peer)
                self.error("Internal error in QTM emulator")

    # ------------------------------------------------------------ output
    def send(self, packet: bytes) -> bool:
        t = self.transport
        if t is None or t.is_closing():
            return False
        if self.held:
            packet = b"".join(self.held) + packet
            self.held.clear()
            self.held_bytes = 0
        t.write(packet)
        return True

    def hold(self, packet: bytes) -> bool:
        t = self.transport
        if t is None or t.is_closing():
            return False
        self.held.append(packet)
        self.held_bytes += len(packet)
        return True

    def flush(self) -> None:
        if self.held:
            self.send(b"")

    def error(self, text: str) -> None:
        self.state.errors_sent += 1
        self._server.errors_sent += 1
        self.send(qf.encode_error(text))

    def reply(self, text: str) -> None:
        self.send(qf.encode_command(text))

    # ------------------------------------------------------------ commands
    def _handle(self, ptype: int, payload: bytes) -> None:
        if ptype == qf.PacketType.COMMAND:
            self._command(qf.decode_text(payload))
        elif ptype == qf.PacketType.XML:
            self.error("Setting parameters failed: not supported by the QTM emulator")
        else:
            self.error(f"Parse error: unexpected packet type {ptype}")

    def _command(self, text: str) -> None:
        words = text.split()
        if not words:
            self.error("Parse error: empty command")
            return
        cmd, args = words[0].lower(), words[1:]
        handler = getattr(self, f"_cmd_{cmd}", None)
        if handler is None or not cmd.isalpha():
            self.error(f"Parse error: command not understood: {text[:80]!r}")
            return
        handler(args)

    def _cmd_version(self, args: list[str]) -> None:
        if not args:
            self.reply(f"Version is {self.state.version}")
            return
        v = args[0]
        try:
            major, minor = (int(x) for x in v.split("."))
        except ValueError:
            self.error("Version NOT supported")
            return
        if not qf.MIN_VERSION <= (major, minor) <= qf.MAX_VERSION:
            self.error("Version NOT supported")
            return
        self.state.version = f"{major}.{minor}"
        self.reply(f"Version set to {self.state.version}")

    def _cmd_qtmversion(self, args: list[str]) -> None:
        self.reply(EMULATED_QTM_VERSION)

    def _cmd_byteorder(self, args: list[str]) -> None:
        self.reply("Byte order is little endian")

    def _cmd_getstate(self, args: list[str]) -> None:
        self.send(qf.encode_event(self._server.state))

    def _cmd_takecontrol(self, args: list[str]) -> None:
        pw = self._server.password
        if pw is not None and (not args or args[0] != pw):
            self.error("Wrong or missing password")
            return
        self.state.is_master = True
        self.reply("You are now master")

    def _cmd_releasecontrol(self, args: list[str]) -> None:
        self.state.is_master = False
        self.reply("You are now a regular client")

    _PARAMETER_NAMES = {
        "all", "general", "3d", "6d", "analog", "force", "gazevector", "eyetracker",
        "image", "skeleton", "skeleton:global", "calibration", "timecode", "2d",
    }

    def _cmd_getparameters(self, args: list[str]) -> None:
        names = {a.lower() for a in args}
        if not names or not names <= self._PARAMETER_NAMES:
            bad = sorted(names - self._PARAMETER_NAMES) or ["(none)"]
            self.error(f"Parse error: unknown parameter(s) {' '.join(bad)}")
            return
        everything = "all" in names
        xml = qf.parameters_xml(
            self._server.bodies,
            frequency_hz=self._server.frequency_hz,
            include_general=everything or "general" in names,
            include_6d=everything or "6d" in names,
            version=self.state.version,
        )
        self.send(qf.encode_xml(xml))

    def _parse_components(self, args: list[str]) -> Optional[tuple[int, ...]]:
        comps: list[int] = []
        for a in args:
            name = a.lower()
            if name in qf.COMPONENT_NAMES:
                ctype = qf.COMPONENT_NAMES[name]
                if ctype not in comps:
                    comps.append(ctype)
            elif name in qf.KNOWN_UNSUPPORTED_COMPONENTS:
                self.error(f"Component {a} not available in the QTM emulator (6D, 6DRes only)")
                return None
            else:
                self.error(f"Parse error: unknown component {a[:40]!r}")
                return None
        if not comps:
            self.error("Parse error: no component given")
            return None
        return tuple(comps)

    def _cmd_getcurrentframe(self, args: list[str]) -> None:
        comps = self._parse_components(args)
        if comps is None:
            return
        latest = self._server._latest
        if latest is None:
            self.error("No data available")
            return
        ts, fn, bodies = latest
        self.send(qf.encode_6d_frame(ts, fn, bodies, comps))

    def _cmd_streamframes(self, args: list[str]) -> None:
        if not args:
            self.error("Parse error: streamframes needs arguments")
            return
        if args[0].lower() == "stop":
            self.state.stream = None
            self._server._notify()
            return
        spec = args[0].lower()
        rest = args[1:]
        if spec == "allframes":
            divisor = 1
        elif spec.startswith("frequency:") or spec.startswith("frequencydivisor:"):
            key, _, num = spec.partition(":")
            try:
                n = float(num) if key == "frequency" else int(num)
            except ValueError:
                self.error(f"Parse error: bad frame rate {args[0]!r}")
                return
            if not n > 0:
                self.error(f"Parse error: bad frame rate {args[0]!r}")
                return
            if key == "frequency":
                divisor = max(1, round(self._server.frequency_hz / n))
            else:
                divisor = int(n)
        else:
            self.error(f"Parse error: bad frame selection {args[0][:40]!r}")
            return
        if rest and rest[0].lower().startswith("udp"):
            self.error("UDP streaming not supported by the QTM emulator")
            return
        comps = self._parse_components(rest)
        if comps is None:
            return
        stream = _Stream(components=comps, divisor=divisor)
        self.state.stream = stream
        latest = self._server._latest
        if latest is None:
            self.send(qf.encode_no_more_data())
        else:
            ts, fn, bodies = latest
            if self.send(qf.encode_6d_frame(ts, fn, bodies, comps)):
                stream.last_frame = fn
                self.state.frames_sent += 1
        self._server._notify()


class QtmServer:
    """Asyncio QTM RT server emulation streaming 6D / 6DRes frames.

    ``bodies``: rigid-body names in QTM's order. ``port=0`` binds an ephemeral
    port; read the bound one from :attr:`port` after :meth:`start`.
    ``frequency_hz``: the emulated camera frequency (reported in the "general"
    parameters and used to turn "frequency:n" into a frame divisor).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = qf.DEFAULT_PORT,
        bodies: Sequence[str] = (),
        *,
        frequency_hz: float = 100.0,
        password: Optional[str] = None,
        max_client_buffer: int = 1 << 20,
        hold_frames: bool = False,
    ) -> None:
        names = list(bodies)
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate body names: {names}")
        if any(not isinstance(n, str) or not n.strip() for n in names):
            raise ValueError(f"body names must be non-empty strings: {names}")
        self.host = host
        self._requested_port = int(port)
        self.bodies: list[str] = names
        self.frequency_hz = float(frequency_hz)
        self.password = password
        self.max_client_buffer = int(max_client_buffer)
        self.hold_frames = hold_frames
        self.state: int = qf.Event.CONNECTED
        self._server: Optional[asyncio.base_events.Server] = None
        self._sessions: set[_Session] = set()
        self._latest: Optional[tuple[int, int, list[qf.Body6D]]] = None
        self._changed: Optional[asyncio.Condition] = None
        self.commands_received = 0
        self.errors_sent = 0
        self.frames_published = 0
        self.frames_sent = 0
        self.frames_dropped = 0

    # ------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        if self._server is not None:
            raise RuntimeError("server already started")
        loop = asyncio.get_running_loop()
        self._changed = asyncio.Condition()
        self._server = await loop.create_server(
            lambda: _Session(self), self.host, self._requested_port
        )

    @property
    def port(self) -> int:
        """The bound TCP port (after :meth:`start`)."""
        if self._server is None or not self._server.sockets:
            raise RuntimeError("server not started")
        return self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        """Stop listening and close every client connection."""
        server, self._server = self._server, None
        if server is None:
            return
        server.close()
        for s in list(self._sessions):
            if s.transport is not None:
                s.transport.close()
        await server.wait_closed()
        self._sessions.clear()

    async def __aenter__(self) -> "QtmServer":
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # ------------------------------------------------------------ introspection
    @property
    def client_count(self) -> int:
        return len(self._sessions)

    @property
    def streaming_client_count(self) -> int:
        return sum(1 for s in self._sessions if s.state.stream is not None)

    def _notify(self) -> None:
        cond = self._changed
        if cond is None:
            return

        async def _wake() -> None:
            async with cond:
                cond.notify_all()

        try:
            asyncio.get_running_loop().create_task(_wake())
        except RuntimeError:
            pass

    async def wait_for_streaming_clients(self, n: int = 1) -> None:
        """Wait until at least ``n`` clients are streaming (wrap in ``wait_for``)."""
        assert self._changed is not None, "server not started"
        async with self._changed:
            await self._changed.wait_for(lambda: self.streaming_client_count >= n)

    # ------------------------------------------------------------ frames
    def flush(self) -> None:
        """Write every client's held frames (``hold_frames``)."""
        for s in list(self._sessions):
            s.flush()

    def send_event(self, event: int) -> None:
        """Set QTM's state and broadcast the event packet to every client (as QTM does)."""
        self.state = qf.Event(event)
        for s in list(self._sessions):
            s.send(qf.encode_event(self.state))

    def send_raw(self, data: bytes) -> int:
        """Send ``data`` as it is to every streaming client (malformed-input tests); returns how many."""
        n = 0
        for s in list(self._sessions):
            if s.state.stream is not None and s.send(bytes(data)):
                n += 1
        return n

    def publish(
        self,
        frame_number: int,
        timestamp_us: int,
        poses: Mapping[str, qf.PoseInput],
    ) -> int:
        """Publish one camera frame to every streaming client; return clients sent to.

        ``poses`` maps body name -> ``(position_mm (3,), rotation (3, 3))``
        (``R[row][col]``, body -> global), optionally with a third element, the
        residual in mm (6DRes; default 0), or ``None`` for occluded. A body
        missing from ``poses`` is occluded too. An unknown name raises
        ``ValueError``. Each stream gets the components it asked for, subject
        to its frame divisor.
        """
        bodies = qf.bodies_from_poses(self.bodies, poses)
        fn, ts = int(frame_number), int(timestamp_us)
        qf.encode_data_packet(ts, fn, [])  # validates ranges before any client sees it
        self._latest = (ts, fn, bodies)
        self.frames_published += 1
        cache: dict[tuple[int, ...], bytes] = {}
        sent = 0
        for s in list(self._sessions):
            st = s.state.stream
            if st is None or s.transport is None or s.transport.is_closing():
                continue
            if st.last_frame is not None and st.divisor > 1 and 0 <= fn - st.last_frame < st.divisor:
                continue
            if st.last_frame is not None and fn == st.last_frame:
                continue  # already sent (e.g. as the stream's first frame)
            if s.transport.get_write_buffer_size() + s.held_bytes > self.max_client_buffer:
                self.frames_dropped += 1
                continue
            pkt = cache.get(st.components)
            if pkt is None:
                pkt = cache[st.components] = qf.encode_6d_frame(ts, fn, bodies, st.components)
            if (s.hold(pkt) if self.hold_frames else s.send(pkt)):
                st.last_frame = fn
                s.state.frames_sent += 1
                self.frames_sent += 1
                sent += 1
        return sent


class FramePacer:
    """Optional helper: publish frames at ``rate_hz`` on an injected clock.

    Frame ``k`` is due at ``start + k / rate_hz`` (computed in integer
    microseconds); its timestamp is ``k / rate_hz`` in microseconds since
    ``start`` and its frame number ``first_frame + k``. Each :meth:`step` call
    publishes every frame that has become due by ``now()`` (none if the clock
    did not advance), asking ``poses(t)`` for the poses at the frame's time
    ``t`` (seconds on the injected clock).
    """

    def __init__(
        self,
        server: QtmServer,
        rate_hz: float,
        now: Callable[[], float],
        poses: Callable[[float], Mapping[str, qf.PoseInput]],
        *,
        first_frame: int = 1,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self._server = server
        self._period_us = 1e6 / float(rate_hz)
        self._now = now
        self._poses = poses
        self._start_us = int(round(now() * 1e6))
        self._k = 0
        self._first = int(first_frame)

    def step(self) -> int:
        """Publish all frames due by ``now()``; return how many were published."""
        now_us = int(round(self._now() * 1e6))
        n = 0
        while True:
            offset_us = int(round(self._k * self._period_us))
            if self._start_us + offset_us > now_us:
                break
            t = (self._start_us + offset_us) / 1e6
            self._server.publish(self._first + self._k, offset_us, self._poses(t))
            self._k += 1
            n += 1
        return n
