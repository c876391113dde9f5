"""MAVSDK-style link URLs -> what ``pymavlink.mavutil.mavlink_connection`` takes.

Accepted forms (``scheme://rest`` and ``scheme:rest`` are the same)::

    udpin://0.0.0.0:14540    udpin:0.0.0.0:14540    udpin://:14540  (host defaults to 0.0.0.0)
    udpout://127.0.0.1:14551 udpout:127.0.0.1:14551
    udp://0.0.0.0:14540      (legacy MAVSDK/pymavlink meaning: listen -> udpin)
    tcp://host:5760          tcpout://host:5760  (connect)
    tcpin://0.0.0.0:5760     (listen)
    serial:/dev/ttyACM1:921600    serial:///dev/ttyACM1:921600
    serial:///dev/ttyACM1?baud=921600    serial:COM3:57600

Rules: listening schemes (udpin, tcpin) may leave the host empty and may use
port 0 (an ephemeral port, handy in tests); sending schemes (udpout, tcp)
need a concrete host (not 0.0.0.0) and a port 1..65535. Serial links need an
absolute device path (or a Windows ``COMn``) and an explicit baud rate.
IPv6 literals are refused: pymavlink's UDP/TCP classes are IPv4-only.
Anything else raises ``ValueError`` naming the URL and the problem.

A ``udpin`` link owns its port alone: pymavlink binds it with ``SO_REUSEADDR``, which on Linux
lets a second such socket bind the same port (at port 0 the kernel itself hands one out that
another holds), and each datagram then reaches only one of them -- two emulators on one port,
one of them deaf. :meth:`LinkUrl.open` puts a socket bound without it in its place, so a
port in use is an ``OSError`` (EADDRINUSE) at open.
"""
from __future__ import annotations

import re
import socket
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs

_SCHEMES = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcp",
    "tcpout": "tcp",
    "tcpin": "tcpin",
    "serial": "serial",
}
_LISTEN = {"udpin", "tcpin"}
_HOST_RE = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$")
_MIN_BAUD, _MAX_BAUD = 300, 20_000_000


@dataclass(frozen=True)
class LinkUrl:
    scheme: str  # normalised: udpin, udpout, tcp, tcpin, serial
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    @classmethod
    def parse(cls, url: str) -> "LinkUrl":
        return parse_link_url(url)

    @property
    def is_listening(self) -> bool:
        return self.scheme in _LISTEN

    def to_pymavlink(self) -> str:
        """The device string for ``mavutil.mavlink_connection``.

        For serial links this is ``"<device>,<baud>"`` (pymavlink's serial
        class splits it); :meth:`connection_kwargs` passes the baud as an
        integer instead, which is what :meth:`open` uses.
        """
        if self.scheme == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.scheme}:{self.host}:{self.port}"

    def connection_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``mavutil.mavlink_connection``."""
        if self.scheme == "serial":
            return {"device": self.device, "baud": self.baud}
        return {"device": self.to_pymavlink()}

    def open(self, **kwargs: Any) -> Any:
        """Open the link with pymavlink (MAVLink 2 dialect), e.g.
        ``url.open(source_system=1, source_component=191)``."""
        from .dialect import mavutil

        conn = mavutil.mavlink_connection(**self.connection_kwargs(), **kwargs)
        if self.scheme == "udpin":
            _bind_exclusive(conn, self.host, self.port)
        return conn

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.scheme}://{self.host}:{self.port}"


def _bind_exclusive(conn: Any, host: str | None, port: int | None) -> None:
    """Replace pymavlink's ``SO_REUSEADDR`` socket of a udpin link with one bound alone."""
    conn.port.close()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host or "0.0.0.0", port or 0))
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    conn.port, conn.fd = sock, sock.fileno()


def _fail(url: str, problem: str) -> ValueError:
    return ValueError(f"bad MAVLink link URL {url!r}: {problem}")


def _parse_port(url: str, text: str, listening: bool) -> int:
    if not text:
        raise _fail(url, "missing port (expected host:port)")
    if not text.isdigit():
        raise _fail(url, f"port {text!r} is not a number")
    port = int(text)
    low = 0 if listening else 1
    if not low <= port <= 65535:
        raise _fail(url, f"port {port} out of range {low}..65535")
    return port


def _parse_network(url: str, scheme: str, rest: str) -> LinkUrl:
    listening = scheme in _LISTEN
    if "?" in rest or "#" in rest:
        raise _fail(url, "network links take no query or fragment")
    if rest.startswith("["):
        raise _fail(url, "IPv6 addresses are not supported by pymavlink's UDP/TCP links")
    if "/" in rest:
        raise _fail(url, "unexpected '/' (expected host:port)")
    if ":" not in rest:
        raise _fail(url, "missing port (expected host:port)")
    host, _, port_text = rest.rpartition(":")
    if ":" in host:
        raise _fail(url, f"too many ':' in {rest!r} (expected host:port)")
    port = _parse_port(url, port_text, listening)
    if not host:
        if not listening:
            raise _fail(url, f"{scheme} needs a destination host")
        host = "0.0.0.0"
    elif not _HOST_RE.match(host):
        raise _fail(url, f"invalid host {host!r}")
    if not listening and host == "0.0.0.0":
        raise _fail(url, f"{scheme} cannot send to the wildcard address 0.0.0.0")
    return LinkUrl(scheme=scheme, host=host, port=port)


def _parse_baud(url: str, text: str) -> int:
    if not text.isdigit():
        raise _fail(url, f"baud rate {text!r} is not a positive integer")
    baud = int(text)
    if not _MIN_BAUD <= baud <= _MAX_BAUD:
        raise _fail(url, f"baud rate {baud} out of range {_MIN_BAUD}..{_MAX_BAUD}")
    return baud


def _parse_serial(url: str, rest: str) -> LinkUrl:
    baud_text: str | None = None
    if "#" in rest:
        raise _fail(url, "serial links take no fragment")
    if "?" in rest:
        rest, _, query = rest.partition("?")
        params = parse_qs(query, keep_blank_values=True, strict_parsing=False)
        unknown = sorted(set(params) - {"baud"})
        if unknown:
            raise _fail(url, f"unknown query parameter(s) {', '.join(unknown)} (only 'baud')")
        values = params.get("baud", [])
        if len(values) != 1:
            raise _fail(url, "give exactly one baud=<rate>")
        baud_text = values[0]
    device = rest
    head, sep, tail = rest.rpartition(":")
    if sep and tail.isdigit():
        if not head:
            raise _fail(url, "missing serial device")
        if baud_text is not None:
            raise _fail(url, "baud rate given twice (':rate' and '?baud=')")
        device, baud_text = head, tail
    if not device:
        raise _fail(url, "missing serial device")
    if not (device.startswith("/") or re.fullmatch(r"COM[0-9]+", device, re.IGNORECASE)):
        raise _fail(
            url,
            f"serial device {device!r} must be an absolute path like /dev/ttyACM1 "
            "(for a path use serial:///dev/... or serial:/dev/...)",
        )
    if baud_text is None:
        raise _fail(url, "missing baud rate (serial:/dev/ttyX:57600 or ?baud=57600)")
    return LinkUrl(scheme="serial", device=device, baud=_parse_baud(url, baud_text))


def parse_link_url(url: str) -> LinkUrl:
    """Parse a link URL (see the module text); ``ValueError`` if it is bad."""
    if not isinstance(url, str):
        raise ValueError(f"bad MAVLink link URL {url!r}: not a string")
    text = url.strip()
    if not text:
        raise _fail(url, "empty")
    m = re.match(r"^([A-Za-z][A-Za-z0-9_]*):(.*)$", text)
    if not m:
        raise _fail(url, "missing scheme (udpin:, udpout:, udp:, tcp:, tcpin:, serial:)")
    raw_scheme, rest = m.group(1).lower(), m.group(2)
    scheme = _SCHEMES.get(raw_scheme)
    if scheme is None:
        raise _fail(url, f"unsupported scheme {raw_scheme!r} (use one of {', '.join(sorted(_SCHEMES))})")
    if rest.startswith("//"):
        rest = rest[2:]
    if scheme == "serial":
        return _parse_serial(url, rest)
    return _parse_network(url, scheme, rest)


__all__ = ["LinkUrl", "parse_link_url"]
