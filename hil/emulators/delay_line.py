"""A FIFO that holds items until a due time on an injected clock: the
emulators' link-delay fault.

Each item is due at ``max(now + delay, due time of the item before it)``, so
an item never overtakes an earlier one -- a link that delays packets does
not reorder them, also when the delay shrinks or ends while packets are
still held.
"""
from __future__ import annotations

from collections import deque
from typing import Any


class DelayLine:
    def __init__(self) -> None:
        self._q: deque[tuple[float, Any]] = deque()
        self._last_due = float("-inf")
        self.delayed = 0  # items that were held (delay > 0 or behind a held one)

    def __len__(self) -> int:
        return len(self._q)

    def push(self, now: float, delay: float, item: Any) -> None:
        due = max(float(now) + max(0.0, float(delay)), self._last_due)
        self._last_due = due
        if due > now:
            self.delayed += 1
        self._q.append((due, item))

    def pop_due(self, now: float) -> list[Any]:
        """Every held item due by ``now``, in order."""
        out = []
        while self._q and self._q[0][0] <= now + 1e-9:
            out.append(self._q.popleft()[1])
        return out


def send_due(line: DelayLine, now: float, send: Any) -> int:
    """Send every held message due by ``now`` with ``send(msg)``; returns how many went out
    (a send that raises ``OSError``, e.g. no peer yet, loses that message, as a link would)."""
    sent = 0
    for msg in line.pop_due(now):
        try:
            send(msg)
        except OSError:
            continue
        sent += 1
    return sent


__all__ = ["DelayLine", "send_due"]
