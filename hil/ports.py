"""Loopback UDP ports for the programs the harness starts, which bind them a moment later.

Picking a port with ``bind(0)`` and handing it to a child races: until the child binds it
(its start-up, a second or more), any ``bind(0)`` on the machine may be handed the same port,
and with several HIL runs side by side (a campaign on several workers, a test suite beside
it) that happens. So ports come from a range below the kernel's ephemeral range
(``/proc/sys/net/ipv4/ip_local_port_range``; ``bind(0)`` never hands those out), each one
reserved by an exclusive ``flock`` on ``<tmp>/safetaxi-ports/<port>.lock`` that this process
holds (the kernel drops it when the process ends), and checked free by binding it once. Two
harnesses on one machine never pick the same port; a reservation is released
``HOLD`` picks later, long after its child bound it (a bound port fails the check).
"""
from __future__ import annotations

import fcntl
import os
import random
import socket
import tempfile
from collections import OrderedDict
from pathlib import Path
from typing import IO

EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")
RESERVED_SPAN = 12_000  # ports below the ephemeral range the harness picks from
LOWEST = 1024
HOLD = 256  # reservations kept at once (bounded open files)
ATTEMPTS = 500
LOCK_DIR = Path(tempfile.gettempdir()) / "safetaxi-ports"

_held: "OrderedDict[int, IO[str]]" = OrderedDict()
_rng = random.Random(int.from_bytes(os.urandom(8), "little"))


def reserved_range() -> tuple[int, int] | None:
    """The ports to pick from (inclusive), or None when the ephemeral range leaves none."""
    try:
        first = int(EPHEMERAL_RANGE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        first = 32768  # Linux's default
    lo, hi = max(LOWEST, first - RESERVED_SPAN), first - 1
    return (lo, hi) if hi - lo >= 1000 else None


def free_udp_port() -> int:
    """A loopback UDP port nobody holds, reserved for this process (module text)."""
    span = reserved_range()
    if span is not None:
        LOCK_DIR.mkdir(parents=True, exist_ok=True)
        for _ in range(ATTEMPTS):
            port = _rng.randint(*span)
            if port not in _held and _reserve(port):
                return port
    return _any_port()  # no reserved range on this host: the kernel's pick


def _reserve(port: int) -> bool:
    lock = open(LOCK_DIR / f"{port}.lock", "a")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        return False
    if not _bindable(port):
        lock.close()
        return False
    _held[port] = lock
    while len(_held) > HOLD:
        _held.popitem(last=False)[1].close()
    return True


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _any_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


__all__ = ["free_udp_port", "reserved_range"]
