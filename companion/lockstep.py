"""Lockstep clock channel: one codec for the companion and the harness.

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

import enum
import socket
import struct
from dataclasses import dataclass
from urllib.parse import urlsplit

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
    """A :class:`companion.clock.Clock` whose time is the last accepted TICK.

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


class LockstepDriver:
    """The harness's side: send TICKs to a companion and wait for its DONE.

    Blocking, bounded: each :meth:`tick` re-sends its TICK every ``resend_s``
    until the DONE arrives or ``timeout_s`` passes (then ``TimeoutError``).
    """

    def __init__(self, host: str, port: int, *, timeout_s: float = 5.0, resend_s: float = 0.25) -> None:
        self.addr = (host, int(port))
        self.timeout_s = float(timeout_s)
        self.resend_s = float(resend_s)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.seq = 0
        self.t_us: int | None = None

    def tick(self, t_us: int, timeout_s: float | None = None) -> Message:
        import select
        import time

        self.seq += 1
        pkt = encode_tick(self.seq, int(t_us))
        limit = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            self.sock.sendto(pkt, self.addr)
            resend_at = time.monotonic() + self.resend_s
            while True:
                now = time.monotonic()
                if now >= limit:
                    raise TimeoutError(f"no DONE for TICK seq {self.seq} t_us {t_us}")
                ready, _, _ = select.select([self.sock], [], [], max(0.0, min(resend_at, limit) - now))
                if not ready:
                    if time.monotonic() >= resend_at:
                        break
                    continue
                data, _ = self.sock.recvfrom(64)
                try:
                    msg = decode(data)
                except LockstepError:
                    continue
                if msg.kind is Kind.DONE and msg.seq == self.seq:
                    self.t_us = int(t_us)
                    return msg

    def close(self) -> None:
        self.sock.close()


__all__ = ["MAGIC", "SIZE", "Kind", "DoneFlag", "LockstepError", "Message", "encode", "encode_tick",
           "encode_done", "decode", "parse_lockstep_url", "SimClock", "LockstepDriver"]
