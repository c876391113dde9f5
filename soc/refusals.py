"""Refusals in the audit trail, aggregated so that a flood cannot fill the disk.

Everything the SOC refuses -- an unauthenticated or cross-origin request, a
failed login, a MAVLink packet its signing policy rejected, a telemetry value
out of range -- is audited, but not one row each: per ``(kind, source,
reason)`` and interval (``interval_s``), the first refusal is written at once
with its details (an operator sees it without delay) and the rest are counted;
when the interval ends one summary row holds the count (``count``,
``aggregated: true``, ``first`` / ``last`` time). A flood of any size thus
writes at most two rows per key per interval, and at most ``max_keys`` keys
are kept per interval: the refusals of further keys go to one overflow key
per kind (source ``"*"``, reason ``"other"``). Every text from the outside
(a username, a path) is cut to :data:`TEXT_MAX` characters first.

Bound, with the defaults (10 s, 16 keys): at most 2 x 16 + 2 rows of each
kind per 10 s, whatever the attacker sends.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any, Callable

from .db import AuditLog

TEXT_MAX = 64  # characters of an outside text kept in a row
OVERFLOW = ("*", "other")


def clip(text: Any, n: int = TEXT_MAX) -> str:
    s = str(text)
    return s if len(s) <= n else s[:n] + f"...(+{len(s) - n})"


@dataclass
class _Count:
    first: float
    last: float
    count: int = 1
    details: dict[str, Any] = field(default_factory=dict)
    operator: str = ""
    aircraft: str = ""


class RefusalLog:
    def __init__(self, audit: AuditLog, *, clock: Callable[[], float], interval_s: float = 10.0,
                 max_keys: int = 16) -> None:
        self.audit = audit
        self.clock = clock
        self.interval_s = interval_s
        self.max_keys = max_keys
        self._open: dict[tuple[str, str, str], _Count] = {}
        self._since = clock()
        self._lock = threading.Lock()
        self.total = 0

    def refuse(self, kind: str, source: str, reason: str, *, operator: str = "", aircraft: str = "",
               details: dict[str, Any] | None = None, n: int = 1) -> None:
        """Count ``n`` refusals (``kind``: an audit kind, e.g. ``refused``, ``login``)."""
        if n <= 0:
            return
        now = self.clock()
        self.flush(now)
        source, reason = clip(source), clip(reason, 200)
        key = (kind, source, reason)
        with self._lock:
            self.total += n
            cur = self._open.get(key)
            if cur is None and sum(1 for k in self._open if k[0] == kind) >= self.max_keys:
                key = (kind, *OVERFLOW)
                cur = self._open.get(key)
            if cur is not None:
                cur.count += n
                cur.last = now
                return
            det = {"source": key[1], "reason": key[2], **(details or {})}
            # the first row holds the first n (a counter's step, e.g. rejected packets since the last look)
            self._open[key] = _Count(now, now, 1, det, clip(operator), clip(aircraft))
        self.audit.append(kind, operator=clip(operator), aircraft=clip(aircraft), details={**det, "count": n})

    def flush(self, now: float | None = None, *, force: bool = False) -> int:
        """Write the summary rows of an interval that has ended; returns how many."""
        now = self.clock() if now is None else now
        with self._lock:
            if not force and now - self._since < self.interval_s:
                return 0
            done, self._open, self._since = self._open, {}, now
        n = 0
        for (kind, _source, _reason), c in done.items():
            if c.count > 1:  # the first one has its own row
                self.audit.append(kind, operator=c.operator, aircraft=c.aircraft, details={
                    **c.details, "count": c.count - 1, "aggregated": True, "first": c.first, "last": c.last,
                    "interval_s": self.interval_s})
                n += 1
        return n


class CounterWatch:
    """Turns ever-growing counters (a signing policy's rejections per reason, packets from
    unknown systems) into refusals: each call refuses what was added since the last one."""

    def __init__(self) -> None:
        self._seen: dict[tuple[str, str], int] = {}

    def delta(self, source: str, reason: str, total: int) -> int:
        key = (source, reason)
        d = total - self._seen.get(key, 0)
        self._seen[key] = total
        return max(0, d)


__all__ = ["RefusalLog", "CounterWatch", "clip", "TEXT_MAX"]
