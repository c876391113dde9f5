"""Shared helpers for the MAVLink tests: real UDP links and bounded polling."""
from __future__ import annotations

import select
import socket
from typing import Any, Callable

from safetaxi.wire.mavlink.dialect import mavlink
from safetaxi.wire.mavlink.url import parse_link_url


class Links:
    """Opens pymavlink UDP connections on 127.0.0.1 and closes them all."""

    def __init__(self) -> None:
        self._open: list[Any] = []

    def listen(self, system: int, component: int) -> Any:
        conn = parse_link_url("udpin://127.0.0.1:0").open(source_system=system, source_component=component)
        self._open.append(conn)
        return conn

    def send_to(self, rx: Any, system: int, component: int) -> Any:
        port = rx.port.getsockname()[1]
        conn = parse_link_url(f"udpout:127.0.0.1:{port}").open(source_system=system, source_component=component)
        self._open.append(conn)
        return conn

    def raw_socket(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._open.append(s)
        return s

    def close_all(self) -> None:
        while self._open:
            try:
                self._open.pop().close()
            except OSError:
                pass


def pump(conn: Any, n: int = 1, attempts: int = 40, timeout: float = 0.05) -> list[Any]:
    """Receive until ``n`` messages (BAD_DATA included) arrived, with a bounded
    number of short select() waits; returns what arrived."""
    got: list[Any] = []
    for _ in range(attempts):
        if len(got) >= n:
            break
        ready, _, _ = select.select([conn.port], [], [], timeout)
        if not ready:
            continue
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            got.append(m)
    return got


def real(msgs: list[Any]) -> list[Any]:
    return [m for m in msgs if m.get_type() != "BAD_DATA"]


class Wire:
    """Carries messages between in-memory endpoints through real MAVLink 2
    packing and parsing, so received messages have real source ids."""

    def __init__(self) -> None:
        self._enc: dict[tuple[int, int], Any] = {}
        self._dec = mavlink.MAVLink(None, 0, 0)
        self._dec.robust_parsing = False

    def carry(self, src: tuple[int, int], msg: Any) -> Any:
        enc = self._enc.setdefault(src, mavlink.MAVLink(None, *src))
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        out = self._dec.parse_buffer(buf)
        assert out is not None and len(out) == 1, out
        return out[0]


Drop = Callable[[str, Any], bool]
