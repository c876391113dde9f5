"""``null:``: the virtual backend (python-can's ``virtual``): sends nothing, records everything."""
from __future__ import annotations

from companion.actuators.base import ActuatorBus


class NullActuators(ActuatorBus):
    """Sends nothing; keeps every command in :attr:`history` (dry runs, tests)."""

    scheme = "null"

    def __init__(self) -> None:
        super().__init__()
        self.history: list[tuple[float, float]] = []

    def _send(self, throttle: float, rudder: float) -> None:
        self.history.append((throttle, rudder))


__all__ = ["NullActuators"]
