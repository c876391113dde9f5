"""A companion's PPM converter as the harness reads it: the emulated firmware behind a
pty, each packet's arrival noted for the latency measurement and the recording.

The port owns a :class:`hil.emulators.ppm_converter.PtyPpmConverter` (for its pty and
firmware) but reads the pty's master end itself, so that it can (a) drop bytes while a
fault has the converter unplugged and (b) note each packet's values and arrival time.
"""
from __future__ import annotations

import os
import select
import time
from typing import Callable

from hil.emulators.ppm_converter import PtyPpmConverter
from safetaxi.wire import ppm as ppm_proto

#: packets waiting for their latency match: a packet not shown within a few frames was
#: superseded by a newer one, so older ones are forgotten
PENDING_PACKETS = 20


class ActuatorPort:
    """The PPM converter on a pty, read by the harness each tick (module text)."""

    def __init__(self, now: Callable[[], float]) -> None:
        self.conv = PtyPpmConverter(now=now)
        self.firmware = self.conv.firmware
        self.device = self.conv.device
        self._now = now
        self.parser = ppm_proto.PacketParser()
        self.bytes_received = 0
        self.bytes_dropped = 0
        self.packets: list[tuple[float, tuple[int, ...]]] = []  # (t, values) pending latency match
        self.latencies: list[float] = []
        # every packet the companion wrote (t read, values, whether the converter was unplugged then):
        # the companion's outputs, which recordings keep and replays compare
        self.parser_packets: list[tuple[float, tuple[int, ...], bool]] = []
        self.last_output: tuple[int, ...] = tuple(self.firmware.current_values(now()))

    def _drain(self) -> bytes:
        chunks = []
        fd = self.conv.fileno()
        while True:
            try:
                chunk = os.read(fd, 4096)
            except OSError:  # BlockingIOError included: nothing more to read now
                break
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)

    def read(self, unplugged: bool = False) -> int:
        """Everything the companion wrote so far, to the firmware (or dropped: ``unplugged``)."""
        data = self._drain()
        t = self._now()
        new = [tuple(values) for values in self.parser.feed(data)]
        self.parser_packets.extend((t, v, unplugged) for v in new)
        if data and not unplugged:
            self.bytes_received += len(data)
            self.firmware.receive(data, t)
            for v in new:
                prev = self.packets[-1][1] if self.packets else self.last_output
                if v != prev:  # only a change of the output has a latency to measure
                    self.packets.append((t, v))
                    del self.packets[:-PENDING_PACKETS]
        else:
            if data:
                self.bytes_dropped += len(data)
            self.firmware.advance(t)
        return len(data)

    def collect(self, control_tick: bool, unplugged: bool = False) -> bool:
        """Read what the companion wrote in this tick; False when a control tick's packet is late.

        On a control tick the companion always writes a packet, so an empty
        read waits (bounded) for the pty to deliver it instead of stamping it
        one tick late."""
        if self.read(unplugged) == 0 and control_tick:
            if not self.wait_packet(0.5):
                return False
            self.read(unplugged)
        return True

    def wait_packet(self, timeout_s: float = 0.5) -> bool:
        """Bounded wait until at least one more byte arrives (the pty's flip buffer)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            r, _, _ = select.select([self.conv.fileno()], [], [], max(0.0, end - time.monotonic()))
            if r:
                return True
        return False

    def output(self, t: float) -> tuple[int, ...]:
        """Pulse widths on the PPM output at t; matches pending packets for latency."""
        vals = tuple(self.firmware.pulse_widths(t))
        for i in range(len(self.packets) - 1, -1, -1):
            t_in, pv = self.packets[i]
            if pv == vals and vals != self.last_output:
                self.latencies.append(t - t_in)  # the newest one shown; older ones were superseded
                del self.packets[: i + 1]
                break
        self.last_output = vals
        return vals

    def close(self) -> None:
        self.conv.close()


__all__ = ["ActuatorPort"]
