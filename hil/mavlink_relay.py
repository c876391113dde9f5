"""A UDP relay on one aircraft's SOC link, between its companion and the real SOC.

The companion's ``[links] soc`` points at the relay (``udpout:127.0.0.1:<port>``);
the relay forwards every datagram to the SOC's MAVLink endpoint unchanged (MAVLink 2,
signed end to end: the relay holds no key) and the SOC's answers back to the
companion. It exists for two reasons:

* faults on the SOC link (``link_loss`` / ``link_delay`` with ``link = "soc"``)
  apply to the real SOC exactly as to the scripted operator: a datagram the
  fault drops is gone, one it delays is held (in order) until due;
* the harness sees the aircraft's taxi state as the SOC sees it (the companion's
  ``NAMED_VALUE_FLOAT state`` telemetry), for the run's result and the fault checks.

Lockstep: nothing moves on its own. The harness calls :meth:`step` between the
companions' ticks and the SOC's: what the companions sent during tick k reaches
the SOC before its tick k+1, what the SOC sent then reaches the companions before
theirs. Directions are named as on the scripted operator: ``in`` = companion ->
SOC, ``out`` = SOC -> companion.
"""
from __future__ import annotations

import socket
from collections import Counter
from typing import Any, Callable, Optional

from safetaxi.wire.mavlink.dialect import mavlink, state_name
from safetaxi.wire.mavlink.header import peek

from .emulators.delay_line import DelayLine

_MAX_DATAGRAM = 65535
_READ = frozenset({mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, mavlink.MAVLINK_MSG_ID_STATUSTEXT})


class MavlinkRelay:
    def __init__(self, aircraft_id: str, system_id: int, soc_addr: tuple[str, int], *,
                 drop: Optional[Callable[[str, float], bool]] = None,
                 delay: Optional[Callable[[str, float], float]] = None) -> None:
        self.aircraft_id = aircraft_id
        self.system_id = int(system_id)
        self.soc_addr = (soc_addr[0], int(soc_addr[1]))
        self.drop = drop
        self.delay = delay
        self._held = {"in": DelayLine(), "out": DelayLine()}
        self._up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the companion sends here
        self._up.bind(("127.0.0.1", 0))
        self._up.setblocking(False)
        self._down = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the SOC answers here
        self._down.bind(("127.0.0.1", 0))
        self._down.setblocking(False)
        self._companion: Optional[tuple[str, int]] = None
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.received: Counter = Counter()  # message types from the companion
        self.telemetry: Counter = Counter()  # = received (the key the result's rates use)
        self.forwarded = Counter()  # "in" / "out" datagrams
        self.dropped = Counter()
        self.states: list[tuple[float, int]] = []  # (harness Unix time, state code), changes only
        self.texts: list[tuple[float, str]] = []  # (harness Unix time, STATUSTEXT)
        #: ``tap(direction, datagram)`` sees what the companion sent (before a fault drops it) and
        #: what reached it from the SOC, as a pymavlink connection's hooks would (the recorder)
        self.tap: Optional[Callable[[str, bytes], None]] = None

    @property
    def port(self) -> int:
        return int(self._up.getsockname()[1])

    @property
    def sent_to_companion(self) -> int:
        return self.forwarded["out"]

    def _drain(self, sock: socket.socket) -> list[tuple[bytes, tuple[str, int]]]:
        out = []
        while True:
            try:
                out.append(sock.recvfrom(_MAX_DATAGRAM))
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ICMP port unreachable from a restarted peer: nothing to forward
                return out

    def step(self, now: float) -> None:
        """Forward what arrived since the last step and what a delay held until now, both
        ways (``now``: harness Unix time)."""
        for data, addr in self._drain(self._up):
            self._companion = addr
            self._observe(data, now)
            if self.tap is not None:
                self.tap("in", data)
            self._enqueue("in", data, now)
        for data, _addr in self._drain(self._down):
            if self._companion is not None:
                self._enqueue("out", data, now)
        for data in self._held["in"].pop_due(now):
            self._send(self._down, data, self.soc_addr, "in")
        for data in self._held["out"].pop_due(now):
            if self.tap is not None:
                self.tap("out", data)
            self._send(self._up, data, self._companion, "out")

    def _enqueue(self, direction: str, data: bytes, now: float) -> None:
        if self.drop is not None and self.drop(direction, now):
            self.dropped[direction] += 1
            return
        self._held[direction].push(now, self.delay(direction, now) if self.delay else 0.0, data)

    def _send(self, sock: socket.socket, data: bytes, addr: tuple[str, int], direction: str) -> None:
        try:
            sock.sendto(data, addr)
            self.forwarded[direction] += 1
        except OSError:
            self.dropped[f"{direction}_send_error"] += 1

    def _observe(self, data: bytes, t: float) -> None:
        # Only the state and the STATUSTEXTs are read; everything else is counted from its
        # MAVLink 2 header, not decoded: the harness's Python parsing of every telemetry
        # packet is time the whole lockstep run waits for.
        head = peek(data)
        if head is not None and head[2] not in _READ:
            cls = mavlink.mavlink_map.get(head[2])
            if cls is not None and head[0] == self.system_id:
                self.received[cls.msgname] += 1
                self.telemetry[cls.msgname] += 1
            return
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # robust parsing: a bad datagram is the SOC's to reject, not ours
            return
        for m in msgs:
            mtype = m.get_type()
            if mtype == "BAD_DATA" or m.get_srcSystem() != self.system_id \
                    or m.get_srcComponent() != mavlink.MAV_COMP_ID_ONBOARD_COMPUTER:
                continue  # the companion's own telemetry (its autopilot's routed packets aside)
            self.received[mtype] += 1
            self.telemetry[mtype] += 1
            if mtype == "STATUSTEXT":
                self.texts.append((t, m.text.rstrip("\x00")))
            if mtype == "NAMED_VALUE_FLOAT" and m.name == "state":
                code = int(round(m.value))
                if not self.states or self.states[-1][1] != code:
                    self.states.append((t, code))

    def summary(self, time_offset: float = 0.0) -> dict[str, Any]:
        """Counts, and the states in ``time - time_offset`` (the scenario time when given its epoch)."""
        return {"received": dict(sorted(self.received.items())), "forwarded": dict(self.forwarded),
                "dropped_in": self.dropped["in"], "dropped_out": self.dropped["out"],
                "delayed_in": self._held["in"].delayed, "delayed_out": self._held["out"].delayed,
                "statustexts": [[round(t - time_offset, 3), text] for t, text in self.texts],
                "states": [[round(t - time_offset, 3), state_name(c)] for t, c in self.states]}

    def close(self) -> None:
        self._up.close()
        self._down.close()


__all__ = ["MavlinkRelay"]
