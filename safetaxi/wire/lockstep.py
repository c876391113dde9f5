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
4. answers ``DONE(seq, t_us, next_us)`` to the TICK's sender address.

So the harness publishes its inputs for time t, sends ``TICK(t)``, waits for
``DONE``, and then reads the outputs: no wall-clock sleep decides an outcome.

Idle ticks. ``next_us`` in a DONE is the earliest time at which the follower
has something due if no input reaches it (its next control step, telemetry,
heartbeat, timeout); ``next_us <= t_us`` means "every tick". A driver given
the members it sent input to (``tick(..., wake=...)``) TICKs only those and
the ones whose ``next_us`` has come: a follower would have done nothing at the
others, so skipping them changes no output. Inputs a follower takes on its
TICK's time whatever they arrived with (the companion's mocap frames) need no
wake-up. The follower rounds its due time down (``next_us`` one microsecond
early at least), so float rounding can cost a TICK, never skip one that is due.

Wire format (little-endian, 26 bytes)::

    magic    4s  b"STLK"
    kind     B   1 = TICK, 2 = DONE
    flags    B   TICK: 0. DONE: 0 = processed, 1 = duplicate (already processed,
                 answered again), 2 = rejected (time went backwards)
    seq      I   uint32, strictly increasing per run (wraps are not supported)
    t_us     q   int64 microseconds
    next_us  q   DONE: int64 microseconds (above); TICK: 0

Rules: a TICK with the last processed seq is answered again with flag 1 and
not re-processed (a lost DONE is recovered by re-sending the TICK); a TICK
with an older seq, or a new seq whose time is before the current time, is
answered with flag 2 and ignored (both with the last ``next_us``). Sequence
numbers need not be consecutive: a follower skipped at idle ticks sees gaps. Anything that does not decode is ignored
(and counted). Time may stand still (``t_us`` equal to the last one).
"""
from __future__ import annotations

import asyncio
import enum
import logging
import math
import socket
import struct
import time
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Iterable, Optional
from urllib.parse import urlsplit

log = logging.getLogger("safetaxi.lockstep")

MAGIC = b"STLK"
_FMT = struct.Struct("<4sBBIqq")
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
    next_us: int = 0

    @property
    def t(self) -> float:
        return self.t_us / 1e6


def encode(kind: Kind, seq: int, t_us: int, flags: int = 0, next_us: int = 0) -> bytes:
    if not 0 <= int(seq) <= 0xFFFFFFFF:
        raise LockstepError(f"seq {seq} out of range 0..2^32-1")
    for name, v in (("t_us", t_us), ("next_us", next_us)):
        if not -(2**63) <= int(v) < 2**63:
            raise LockstepError(f"{name} {v} out of int64 range")
    return _FMT.pack(MAGIC, int(kind), int(flags), int(seq), int(t_us), int(next_us))


def encode_tick(seq: int, t_us: int) -> bytes:
    return encode(Kind.TICK, seq, t_us)


def encode_done(seq: int, t_us: int, flags: int = DoneFlag.PROCESSED, next_us: int | None = None) -> bytes:
    """``next_us`` None: every tick (``t_us``)."""
    return encode(Kind.DONE, seq, t_us, flags, t_us if next_us is None else next_us)


def due_us(t: float, now_us: int) -> int:
    """A due time (s, on the clock) as a DONE's ``next_us``: rounded down, a microsecond
    early at least, never before ``now_us`` (a time already due: every tick)."""
    if not math.isfinite(t):  # NaN (a broken deadline) ticks every time, as an overdue one does
        return 2**63 - 1 if t == math.inf else now_us
    return max(now_us, min(2**63 - 1, math.floor(t * 1e6) - 1))


def decode(data: bytes) -> Message:
    if len(data) != SIZE:
        raise LockstepError(f"lockstep datagram of {len(data)} bytes, expected {SIZE}")
    magic, kind, flags, seq, t_us, next_us = _FMT.unpack(data)
    if magic != MAGIC:
        raise LockstepError(f"bad magic {magic!r}")
    try:
        k = Kind(kind)
    except ValueError:
        raise LockstepError(f"unknown kind {kind}") from None
    return Message(k, seq, t_us, flags, next_us)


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
    answer DONE to the TICK's sender, with ``next_due()`` (s on the clock; None or no
    ``next_due``: every tick) as its ``next_us``. ``on_tick`` may be a coroutine function
    (awaited before the DONE goes out). :meth:`run` runs until cancelled; undecodable
    datagrams and non-TICKs are counted in :attr:`bad` and ignored."""

    def __init__(self, host: str, port: int, clock: SimClock,
                 on_tick: Callable[[float, bool], Awaitable[None] | None],
                 next_due: Callable[[], Optional[float]] | None = None) -> None:
        self.clock = clock
        self.on_tick = on_tick
        self.next_due = next_due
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
        next_us: int | None = None  # as last answered: a duplicate or rejected TICK changes nothing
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
                    due = self.next_due() if self.next_due is not None else None
                    next_us = None if due is None else due_us(due, msg.t_us)
                try:
                    self.sock.sendto(encode_done(msg.seq, msg.t_us, flag, next_us), addr)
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
    """The owner of simulation time (the harness, a test rig): TICK the members, wait for
    their DONEs (asyncio). A TICK is re-sent every ``resend_s`` to the members that have not
    answered (a lost datagram either way is recovered, see the module text); after
    ``timeout_s`` (wall time: the bound on a member that hangs) :class:`LockstepTimeout`.
    Members can leave (a killed process) and join (its restart) between ticks. Which
    members a tick goes to: every one, or (``wake`` given) the idle-tick rule of the module
    text; :attr:`ticks_sent` and :attr:`ticks_skipped` count TICKs per member."""

    def __init__(self, members: list[tuple[str, int]] = (), *, timeout_s: float = 20.0,
                 resend_s: float = 0.25) -> None:
        self.members = [(h, int(p)) for h, p in members]
        self.timeout_s = float(timeout_s)
        self.resend_s = float(resend_s)
        self.seq = 0
        self.bad = 0
        self.resends = 0
        self.rejected = 0
        self.ticks_sent = 0
        self.ticks_skipped = 0
        self._next_us: dict[tuple[str, int], int] = {}  # each member's last DONE's next_us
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
        self._next_us.pop(member, None)

    def join(self, member: tuple[str, int]) -> None:
        """A (re)started member: from the next tick on it gets TICKs and its DONE is awaited
        (the first after its start-up: the caller gives that tick a start-up timeout)."""
        a = (member[0], int(member[1]))
        self.members.append(a)
        self._next_us.pop(a, None)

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
        self._next_us[a] = msg.next_us
        self._waiting.discard(a)
        self._done[a] = msg
        if not self._waiting and self._event is not None:
            self._event.set()

    def targets(self, t_us: int, wake: Optional[Iterable[tuple[str, int]]] = None) -> list[tuple[str, int]]:
        """The members a tick at ``t_us`` goes to (see :meth:`tick`)."""
        if wake is None:
            return list(self.members)
        woken = set(wake)
        return [a for a in self.members if a in woken or self._next_us.get(a, t_us) <= t_us]

    async def tick(self, t_us: int, timeout_s: float | None = None, *,
                   on_wait: Callable[[], None] | None = None,
                   while_waiting: Callable[[], None] | None = None,
                   wake: Optional[Iterable[tuple[str, int]]] = None) -> dict[tuple[str, int], Message]:
        """TICK the members (every one; with ``wake``, the members given there, the ones that
        never answered and the ones whose ``next_us`` has come), run ``while_waiting()`` (work
        that does not need this tick's outputs, done while the members compute), then wait for
        their DONEs; ``on_wait()`` runs at each re-send (e.g. a liveness check that raises).
        Returns the DONE of each member ticked."""
        self.seq += 1
        t_us = int(t_us)
        pkt = encode_tick(self.seq, t_us)
        targets = self.targets(t_us, wake)
        self.ticks_sent += len(targets)
        self.ticks_skipped += len(self.members) - len(targets)
        self._waiting = set(targets)
        self._done = {}
        self._event = asyncio.Event()
        for a in targets:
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
           "encode_tick", "encode_done", "due_us", "decode", "parse_lockstep_url", "SimClock", "LockstepFollower",
           "LockstepDriver"]
