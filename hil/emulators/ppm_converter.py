"""Emulation of the Arduino PPM converter (serial in, PPM out).

Two layers:

* :class:`PpmFirmware`: a pure state machine driven by explicit time (seconds,
  the harness's simulation clock; it never reads a wall clock). It models:

  - the serial receive buffer: bytes handed to :meth:`PpmFirmware.receive`
    at time ``t`` wait in a 64-byte buffer (the Arduino ``HardwareSerial`` RX
    buffer) until the firmware's first loop poll strictly after ``t`` (bytes
    arriving at a poll instant just miss that poll, whatever the call order);
    bytes arriving while the buffer is full are lost (counted in
    ``rx_overflow_bytes``);
  - the loop: every ``poll_interval`` (20 ms) after boot the firmware drains
    the buffer through the byte-wise parser
    (:class:`safetaxi.wire.ppm.PacketParser`); the last valid packet of a
    poll sets the channel values; then the watchdog is checked: once more than
    1.0 s has passed since the poll that accepted the last valid packet it
    switches to the failsafe values (one ``watchdog_trips`` per switch);
  - PPM output: a frame starts every 22 ms after boot and carries the values
    the firmware held at the frame's start (a poll falling on the same instant
    is applied first).

  Consequently a command becomes visible on the PPM output 0..20 ms (poll)
  plus 0..22 ms (frame) after its last byte arrived, as on the hardware.

  Times are converted to integer microseconds internally so that poll, frame
  and watchdog boundaries are exact (no float drift). Time must not go
  backwards between calls that advance the state (``receive``, ``advance``,
  ``current_values``); ``pulse_widths`` and ``frames_between`` may look back
  over the recent frame history (``history_frames`` frames, ~90 s).

  Before the first valid packet the boot values are output; the watchdog only
  arms with the first valid packet (``watchdog_armed_at_boot=True`` makes the
  boot values give way to the failsafe values 1 s after boot instead).

* :class:`PtyPpmConverter`: the firmware behind a pseudo-terminal. A client
  (the companion) opens :attr:`PtyPpmConverter.device` (e.g. ``/dev/pts/5``)
  with pyserial at 57600 baud as if it were the Arduino's USB serial port. The
  harness calls :meth:`PtyPpmConverter.poll` (lockstep) or registers
  :meth:`PtyPpmConverter.fileno` with a selector/event loop; every chunk read
  is stamped with the injected ``now()`` and fed to the firmware. Baud-rate
  pacing is not emulated (a pty moves bytes as fast as they are written).
"""
from __future__ import annotations

import bisect
import collections
import errno
import os
import tty
from dataclasses import dataclass
from typing import Callable, Deque, Optional

from safetaxi.wire import ppm

RX_BUFFER_SIZE = 64  # Arduino HardwareSerial receive buffer, bytes


def _to_us(t: float) -> int:
    return int(round(float(t) * 1e6))


@dataclass(frozen=True)
class PpmFrame:
    """One PPM output frame: start time (s) and the five driven pulse widths (us)."""

    t_start: float
    values: tuple[int, ...]


class PpmFirmware:
    """Pure, time-explicit model of the converter firmware (see module docstring)."""

    def __init__(
        self,
        boot_time: float = 0.0,
        *,
        poll_interval: float = ppm.SERIAL_POLL_S,
        frame_period: float = ppm.PPM_FRAME_S,
        watchdog_timeout: float = ppm.WATCHDOG_TIMEOUT_S,
        rx_buffer_size: int = RX_BUFFER_SIZE,
        watchdog_armed_at_boot: bool = False,
        history_frames: int = 4096,
    ) -> None:
        if poll_interval <= 0 or frame_period <= 0 or watchdog_timeout <= 0:
            raise ValueError("poll_interval, frame_period and watchdog_timeout must be > 0")
        self._boot_us = _to_us(boot_time)
        self._poll_us = _to_us(poll_interval)
        self._frame_us = _to_us(frame_period)
        self._watchdog_us = _to_us(watchdog_timeout)
        self._rx_size = int(rx_buffer_size)
        self._parser = ppm.PacketParser()

        self._values: tuple[int, ...] = tuple(ppm.BOOT_VALUES)
        self._last_valid_us: Optional[int] = self._boot_us if watchdog_armed_at_boot else None
        self._failsafe = False
        self._rx: Deque[tuple[int, int]] = collections.deque()  # (arrival_us, byte) in the UART buffer
        self._in_flight: Deque[tuple[int, bytes]] = collections.deque()  # not yet in the UART buffer
        self._now_us = self._boot_us  # state is exact up to and including this instant
        self._next_poll_us = self._boot_us
        self._next_frame_us = self._boot_us
        self._frames: Deque[tuple[int, tuple[int, ...]]] = collections.deque(maxlen=history_frames)

        self.watchdog_trips = 0
        self.rx_overflow_bytes = 0
        self.frames_output = 0
        self.polls = 0
        self.last_valid_packet_time: Optional[float] = None
        self._advance_to(self._boot_us)

    # ---------------------------------------------------------------- counters
    @property
    def valid_packets(self) -> int:
        return self._parser.packets_ok

    @property
    def bad_checksums(self) -> int:
        return self._parser.bad_checksum

    @property
    def bytes_discarded(self) -> int:
        return self._parser.bytes_discarded

    @property
    def in_failsafe(self) -> bool:
        return self._failsafe

    @property
    def time(self) -> float:
        """Time (s) up to which the state has been advanced."""
        return self._now_us / 1e6

    # ---------------------------------------------------------------- inputs
    def receive(self, data: bytes, t: float) -> None:
        """Bytes arrive on the serial line at time ``t`` (s); seen by the first poll after ``t``."""
        t_us = _to_us(t)
        if t_us < self._now_us:
            raise ValueError(f"time went backwards: receive at {t} < {self.time}")
        data = bytes(data)
        if data:
            self._in_flight.append((t_us, data))
        self._advance_to(t_us)

    def advance(self, t: float) -> None:
        """Run the firmware up to and including time ``t`` (s)."""
        t_us = _to_us(t)
        if t_us < self._now_us:
            raise ValueError(f"time went backwards: {t} < {self.time}")
        self._advance_to(t_us)

    # ---------------------------------------------------------------- outputs
    def current_values(self, t: float) -> tuple[int, ...]:
        """The firmware's channel values at ``t`` (after the polls up to ``t``)."""
        self.advance(t)
        return self._values

    def pulse_widths(self, t: float) -> tuple[int, ...]:
        """Pulse widths (us, TAERM) of the PPM frame being output at time ``t``.

        Boot values until the first valid packet has been polled and a frame
        has started since; then the latest valid packet's values; after 1.0 s
        without a valid packet the failsafe values. Advances the state to ``t``
        when ``t`` is in the future; a past ``t`` is looked up in the history.
        """
        t_us = _to_us(t)
        if t_us >= self._now_us:
            self._advance_to(t_us)
        if t_us < self._boot_us:
            raise ValueError(f"t={t} is before boot ({self._boot_us / 1e6})")
        if self._frames and self._frames[-1][0] <= t_us:  # the usual case: the current frame
            return self._frames[-1][1]
        starts = [s for s, _ in self._frames]
        i = bisect.bisect_right(starts, t_us) - 1
        if i < 0:
            raise ValueError(f"t={t} is older than the kept frame history")
        return self._frames[i][1]

    def frames_between(self, t0: float, t1: float) -> list[PpmFrame]:
        """PPM frames whose start lies in ``[t0, t1)`` (advances the state to ``t1``).

        Frames start at ``boot_time + k * 22 ms``; over a 100 ms control period
        this yields 4 or 5 frames. Raises ``ValueError`` when ``t0`` is older
        than the kept history.
        """
        t0_us, t1_us = _to_us(t0), _to_us(t1)
        if t1_us < t0_us:
            raise ValueError("t1 < t0")
        if t1_us > self._now_us:
            self._advance_to(t1_us)
        if len(self._frames) == self._frames.maxlen and t0_us < self._frames[0][0]:
            raise ValueError(f"t0={t0} is older than the kept frame history")
        return [PpmFrame(s / 1e6, v) for s, v in self._frames if t0_us <= s < t1_us]

    # ---------------------------------------------------------------- internals
    def _advance_to(self, t_us: int) -> None:
        """Process every poll and frame start at or before ``t_us``, in time order."""
        while True:
            nxt = min(self._next_poll_us, self._next_frame_us)
            if nxt > t_us:
                break
            if self._next_poll_us <= self._next_frame_us:  # poll first on a tie
                self._poll(self._next_poll_us)
                self._next_poll_us += self._poll_us
            else:
                self._frames.append((self._next_frame_us, self._values))
                self.frames_output += 1
                self._next_frame_us += self._frame_us
        self._now_us = max(self._now_us, t_us)

    def _poll(self, p_us: int) -> None:
        self.polls += 1
        # bytes that have arrived by now enter the UART buffer (overflow drops them)
        while self._in_flight and self._in_flight[0][0] < p_us:
            arr, chunk = self._in_flight.popleft()
            room = self._rx_size - len(self._rx)
            if room < len(chunk):
                self.rx_overflow_bytes += len(chunk) - max(room, 0)
                chunk = chunk[: max(room, 0)]
            self._rx.extend((arr, b) for b in chunk)
        if self._rx:
            data = bytes(b for _, b in self._rx)
            self._rx.clear()
            packets = self._parser.feed(data)
            if packets:
                self._values = packets[-1]
                self._last_valid_us = p_us
                self.last_valid_packet_time = p_us / 1e6
                self._failsafe = False
        if (
            not self._failsafe
            and self._last_valid_us is not None
            and p_us - self._last_valid_us > self._watchdog_us
        ):
            self._failsafe = True
            self._values = tuple(ppm.FAILSAFE_VALUES)
            self.watchdog_trips += 1


class PtyPpmConverter:
    """The firmware behind a pseudo-terminal that a client opens like a serial port.

    ``now`` is the time source (seconds) used to stamp received bytes, e.g.
    ``ManualClock().now`` in lockstep runs. Use as a context manager, or call
    :meth:`close`; both fds (master and the emulator's own slave fd, kept open
    so the pty survives a client closing and reopening it) are closed then.
    """

    def __init__(self, now: Callable[[], float], firmware: Optional[PpmFirmware] = None) -> None:
        self._now = now
        self.firmware = firmware if firmware is not None else PpmFirmware(boot_time=now())
        self.bytes_received = 0
        self._master: Optional[int] = None
        self._slave: Optional[int] = None
        master, slave = os.openpty()
        try:
            tty.setraw(slave)  # no echo, no line editing, no CR/LF translation
            os.set_blocking(master, False)
            self.device: str = os.ttyname(slave)
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        self._master, self._slave = master, slave

    # ---------------------------------------------------------------- lifecycle
    def __enter__(self) -> "PtyPpmConverter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._master is None

    def close(self) -> None:
        """Close both pty fds (idempotent)."""
        for name in ("_master", "_slave"):
            fd = getattr(self, name, None)
            if fd is not None:
                setattr(self, name, None)
                try:
                    os.close(fd)
                except OSError:
                    pass

    def __del__(self) -> None:  # last resort; close() explicitly
        try:
            self.close()
        except Exception:
            pass

    def fileno(self) -> int:
        """The master fd: readable when the client has written bytes."""
        if self._master is None:
            raise ValueError("converter is closed")
        return self._master

    # ---------------------------------------------------------------- I/O
    def poll(self) -> int:
        """Read whatever the client wrote (non-blocking), feed it to the firmware.

        All bytes read in one call are stamped with one ``now()``. Returns the
        number of bytes read (0 when nothing was waiting).
        """
        if self._master is None:
            raise ValueError("converter is closed")
        chunks = []
        while True:
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                break
            except OSError as e:
                if e.errno == errno.EIO:  # no slave open; cannot happen while we hold ours
                    break
                raise
            if not chunk:
                break
            chunks.append(chunk)
        data = b"".join(chunks)
        t = self._now()
        if data:
            self.bytes_received += len(data)
            self.firmware.receive(data, t)
        else:
            self.firmware.advance(t)
        return len(data)

    def pulse_widths(self) -> tuple[int, ...]:
        """Pulse widths being output now (``now()``), after reading pending input."""
        self.poll()
        return self.firmware.pulse_widths(self._now())
