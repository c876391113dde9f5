"""Lockstep clock channel: one codec, one follower (:class:`LockstepFollower`, the
programs' side: the companion, the SOC) and one driver (:class:`LockstepDriver`, the
owner of time: the HIL harness, the process-test rig).

The harness owns simulation time. It sends ``TICK(seq, t_us)`` datagrams over
UDP to the companion's ``lockstep://HOST:PORT`` (the companion binds that
address). ``t_us`` is the simulation time in integer microseconds **on the
Unix time scale** (so the clearance's absolute slot times compare directly
with it; a harness that wants reproducible runs starts at a fixed Unix time,
one that wants realistic ones starts at the wall time).

On a TICK the companion

1. sets its :class:`SimClock` to ``t_us``;
2. processes every input that reached it before the TICK (mocap frames, MAVLink
   on every link, in a fixed order: mocap, FC, SOC);
3. runs everything that is due at ``t`` (control step, telemetry, heartbeats,
   timeouts), sending its outputs (actuator packets, MAVLink);
4. answers ``DONE(seq, t_us)`` to the TICK's sender address.

So the harness publishes its inputs for time t, sends ``TICK(t)``, waits for
``DONE``, and then reads the outputs: no wall-clock sleep decides an outcome.

Wire format (little-endian, 18 bytes)::

    magic  4s  b"STLK"
    kind   B   1 = TICK, 2 = DONE
    flags  B   TICK: 0. DONE: 0 = processed, 1 = duplicate (already processed,
               answered again), 2 = rejected (time went backwards)
    seq    I   uint32, strictly increasing per run (wraps are not supported)
    t_us   q   int64 microseconds

Rules: a TICK with the last processed seq is answered again with flag 1 and
not re-processed (a lost DONE is recovered by re-sending the TICK); a TICK
with an older seq, or a new seq whose time is before the current time, is
answered with flag 2 and ignored. Anything that does not decode is ignored
(and counted). Time may stand still (``t_us`` equal to the last one).
"""
from __future__ import annotations

import asyncio
import enum
import logging
import socket
import struct
import time
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Optional
from urllib.parse import urlsplit

log = logging.getLogger("safetaxi.lockstep")

MAGIC = b"STLK"
_FMT = struct.Struct("<4sBBIq")
SIZE = _FMT.size


class Kind(enum.IntEnum):
    TICK = 1
    DONE = 2


class DoneFlag(enum.IntEnum):
    PROCESSED = 0
    DUPLICATE = 1
    REJECTED = 2


class LockstepError(ValueError):
    pass


@dataclass(frozen=True)
class Message:
    kind: Kind
    seq: int
    t_us: int
    flags: int = 0

    @property
    def t(self) -> float:
        return self.t_us / 1e6


def encode(kind: Kind, seq: int, t_us: int, flags: int = 0) -> bytes:
    if not 0 <= int(seq) <= 0xFFFFFFFF:
        raise LockstepError(f"seq {seq} out of range 0..2^32-1")
    if not -(2**63) <= int(t_us) < 2**63:
        raise LockstepError(f"t_us {t_us} out of int64 range")
    return _FMT.pack(MAGIC, int(kind), int(flags), int(seq), int(t_us))


def encode_tick(seq: int, t_us: int) -> bytes:
    return encode(Kind.TICK, seq, t_us)


def encode_done(seq: int, t_us: int, flags: int = DoneFlag.PROCESSED) -> bytes:
    return encode(Kind.DONE, seq, t_us, flags)


def decode(data: bytes) -> Message:
    if len(data) != SIZE:
        raise LockstepError(f"lockstep datagram of {len(data)} bytes, expected {SIZE}")
    magic, kind, flags, seq, t_us = _FMT.unpack(data)
    if magic != MAGIC:
        raise LockstepError(f"bad magic {magic!r}")
    try:
        k = Kind(kind)
    except ValueError:
        raise LockstepError(f"unknown kind {kind}") from None
    return Message(k, seq, t_us, flags)


def parse_lockstep_url(src: str) -> tuple[str, int]:
    """``lockstep://HOST:PORT`` -> (host, port); ``ValueError`` naming the problem."""
    u = urlsplit(src.strip())
    try:
        port = u.port
    except ValueError:
        port = None
    if u.scheme != "lockstep" or not u.hostname or port is None or u.path or u.query:
        raise ValueError(f"{src!r}: expected lockstep://HOST:PORT")
    return u.hostname, int(port)


class SimClock:
    """A :class:`safetaxi.clock.Clock` whose time is the last accepted TICK.

    ``now()`` is ``start`` (seconds) before the first tick."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._t_us: int | None = None
        self.last_seq: int | None = None
        self.ticks = 0
        self.rejected = 0
        self.duplicates = 0

    def now(self) -> float:
        return self._t

    @property
    def started(self) -> bool:
        return self._t_us is not None

    def accept(self, tick: Message) -> DoneFlag:
        """Apply a TICK; returns what DONE should say (only PROCESSED means run)."""
        if self.last_seq is not None:
            if tick.seq == self.last_seq:
                self.duplicates += 1
                return DoneFlag.DUPLICATE
            if tick.seq < self.last_seq:
                self.rejected += 1
                return DoneFlag.REJECTED
        if self._t_us is not None and tick.t_us < self._t_us:
            self.rejected += 1
            return DoneFlag.REJECTED
        self._t_us = tick.t_us
        self._t = tick.t_us / 1e6
        self.last_seq = tick.seq
        self.ticks += 1
        return DoneFlag.PROCESSED


class LockstepFollower:
    """A program's side: bind ``lockstep://HOST:PORT``, apply every TICK to a :class:`SimClock`,
    run ``on_tick(now, first)`` for each one to process (``first``: the clock's first time),
    answer DONE to the TICK's sender. ``on_tick`` may be a coroutine function (awaited
    before the DONE goes out). :meth:`run` runs until cancelled; undecodable datagrams
    and non-TICKs are counted in :attr:`bad` and ignored."""

    def __init__(self, host: str, port: int, clock: SimClock,
                 on_tick: Callable[[float, bool], Awaitable[None] | None]) -> None:
        self.clock = clock
        self.on_tick = on_tick
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, int(port)))
        self.sock.setblocking(False)
        self.port = int(self.sock.getsockname()[1])
        self.bad = 0

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[bytes, Any]] = asyncio.Queue()

        def readable() -> None:  # one persistent reader: no per-TICK reader set-up
            while True:
                try:
                    queue.put_nowait(self.sock.recvfrom(256))
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:
                    return

        loop.add_reader(self.sock.fileno(), readable)
        try:
            while True:
                data, addr = await queue.get()
                try:
                    msg = decode(data)
                except LockstepError:
                    self.bad += 1
                    continue
                if msg.kind is not Kind.TICK:
                    self.bad += 1
                    continue
                first = not self.clock.started
                flag = self.clock.accept(msg)
                if flag is DoneFlag.PROCESSED:
                    done = self.on_tick(self.clock.now(), first)
                    if done is not None:
                        await done
                try:
                    self.sock.sendto(encode_done(msg.seq, msg.t_us, flag), addr)
                except OSError as exc:
                    log.warning("lockstep: cannot answer DONE: %s", exc)
        finally:
            loop.remove_reader(self.sock.fileno())

    def close(self) -> None:
        self.sock.close()


class LockstepTimeout(TimeoutError):
    """No DONE from some members within the tick's timeout (``waiting``: their addresses)."""

    def __init__(self, seq: int, t_us: int, waiting: list[tuple[str, int]], timeout_s: float) -> None:
        super().__init__(f"no DONE for TICK seq {seq} (t_us {t_us}) from {sorted(waiting)} within {timeout_s:g} s")
        self.seq, self.t_us, self.waiting = seq, t_us, waiting


class _DoneProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: "LockstepDriver") -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.owner._on_datagram(data, addr)


class LockstepDriver:
    """The owner of simulation time (the harness, a test rig): TICK every member, wait for
    every DONE (asyncio). A TICK is re-sent every ``resend_s`` to the members that have not
    answered (a lost datagram either way is recovered, see the module text); after
    ``timeout_s`` (wall time: the bound on a member that hangs) :class:`LockstepTimeout`.
    Members can leave (a killed process) and join (its restart) between ticks."""

    def __init__(self, members: list[tuple[str, int]] = (), *, timeout_s: float = 20.0,
                 resend_s: float = 0.25) -> None:
        self.members = [(h, int(p)) for h, p in members]
        self.timeout_s = float(timeout_s)
        self.resend_s = float(resend_s)
        self.seq = 0
        self.bad = 0
        self.resends = 0
        self.rejected = 0
        self._waiting: set[tuple[str, int]] = set()
        self._done: dict[tuple[str, int], Message] = {}
        self._event: Optional[asyncio.Event] = None
        self.transport: Any = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(lambda: _DoneProtocol(self),
                                                                local_addr=("127.0.0.1", 0))

    def leave(self, member: tuple[str, int]) -> None:
        """A member that is gone (a killed process): no TICK goes to it, no DONE is awaited."""
        self.members.remove(member)

    def join(self, member: tuple[str, int]) -> None:
        """A (re)started member: from the next tick on it gets TICKs and its DONE is awaited
        (the first after its start-up: the caller gives that tick a start-up timeout)."""
        self.members.append((member[0], int(member[1])))

    def _on_datagram(self, data: bytes, addr: tuple) -> None:
        try:
            msg = decode(data)
        except LockstepError:
            self.bad += 1
            return
        a = (addr[0], int(addr[1]))
        if msg.kind is not Kind.DONE or msg.seq != self.seq or a not in self._waiting:
            return
        if msg.flags == DoneFlag.REJECTED:
            self.rejected += 1
        self._waiting.discard(a)
        self._done[a] = msg
        if not self._waiting and self._event is not None:
            self._event.set()

    async def tick(self, t_us: int, timeout_s: float | None = None, *,
                   on_wait: Callable[[], None] | None = None,
                   while_waiting: Callable[[], None] | None = None) -> dict[tuple[str, int], Message]:
        """TICK every member, run ``while_waiting()`` (work that does not need this tick's
        outputs, done while the members compute), then wait for every DONE; ``on_wait()`` runs
        at each re-send (e.g. a liveness check that raises). Returns each member's DONE."""
        self.seq += 1
        pkt = encode_tick(self.seq, int(t_us))
        self._waiting = set(self.members)
        self._done = {}
        self._event = asyncio.Event()
        for a in self.members:
            self.transport.sendto(pkt, a)
        if while_waiting is not None:
            while_waiting()
        limit_s = self.timeout_s if timeout_s is None else float(timeout_s)
        limit = time.monotonic() + limit_s
        while self._waiting:
            # asyncio.wait, not wait_for: on Python 3.11 wait_for loses a cancellation
            # (Ctrl-C) that arrives just as the event is set, and the run would go on.
            waiter = asyncio.ensure_future(self._event.wait())
            try:
                done, _ = await asyncio.wait({waiter}, timeout=self.resend_s)
            finally:
                waiter.cancel()
            if not done:
                if on_wait is not None:
                    on_wait()
                if time.monotonic() > limit:
                    raise LockstepTimeout(self.seq, int(t_us), sorted(self._waiting), limit_s)
                for a in list(self._waiting):
                    self.resends += 1
                    self.transport.sendto(pkt, a)
        return dict(self._done)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None


__all__ = ["MAGIC", "SIZE", "Kind", "DoneFlag", "LockstepError", "LockstepTimeout", "Message", "encode",
           "encode_tick", "encode_done", "decode", "parse_lockstep_url", "SimClock", "LockstepFollower",
           "LockstepDriver"]
