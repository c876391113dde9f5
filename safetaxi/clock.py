"""Clock sources.

Every timeout in the companion (mocap staleness, link loss, solver deadline
bookkeeping) reads one ``Clock`` so the same code runs on wall time on the
aircraft and on simulation time in lockstep HIL. Times are seconds (float).
"""
from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Current time in seconds."""
        ...


class MonotonicClock:
    """Wall clock for deployment: ``time.monotonic`` (never jumps backwards)."""

    def now(self) -> float:
        return time.monotonic()


class ManualClock:
    """A clock advanced explicitly: simulation time for lockstep runs and tests."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def set(self, t: float) -> None:
        if t < self._t:
            raise ValueError(f"simulation time cannot go backwards ({t} < {self._t})")
        self._t = float(t)

    def advance(self, dt: float) -> None:
        self.set(self._t + dt)
