"""Actuator buses (python-can style): one abstract interface, one module per backend.

Every backend takes normalised commands::

    throttle  0..1     (0 = idle / motor off)
    rudder   -1..1     (+1 = full left, i.e. positive phi / CCW; see
                        :mod:`companion.calibration`)

:meth:`ActuatorBus.send` clamps both into range and raises ``ValueError`` on
NaN (a NaN command is a bug upstream: send :meth:`ActuatorBus.send_safe`
instead). :meth:`ActuatorBus.send_safe` = throttle idle (0), rudder neutral
(0). Sending after :meth:`ActuatorBus.close` raises :class:`ActuatorError`; so
does an I/O failure of the backend (the runtime treats it as a failsafe
condition).

None of the backends has a timer of its own: the caller sends at its control
rate (10 Hz). Receivers have their own timeouts (PPM converter: failsafe
after 1.0 s without a valid packet; ArduPilot RC override: RC_OVERRIDE_TIME,
default 3 s), so send at >= 2 Hz even when the command does not change.

Backends are opened by URL: :func:`companion.actuators.interface.open_actuators`.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Optional

__all__ = ["ActuatorBus", "ActuatorError", "clamp_command"]


class ActuatorError(RuntimeError):
    """The backend could not deliver a command (closed, I/O error)."""


def clamp_command(throttle: float, rudder: float) -> tuple[float, float]:
    """Clamp to throttle 0..1, rudder -1..1; ``ValueError`` on NaN."""
    t, r = float(throttle), float(rudder)
    if math.isnan(t) or math.isnan(r):
        raise ValueError(f"NaN actuator command (throttle={t!r}, rudder={r!r})")
    return min(1.0, max(0.0, t)), min(1.0, max(-1.0, r))


class ActuatorBus(ABC):
    """Abstract actuator bus. Subclasses implement :meth:`_send` and :meth:`_close`."""

    #: the URL scheme this backend serves (for messages)
    scheme = ""

    def __init__(self) -> None:
        self.commands_sent = 0
        self.last_command: Optional[tuple[float, float]] = None
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def send(self, throttle: float, rudder: float) -> None:
        """Send one command (clamped; see module docstring)."""
        if self._closed:
            raise ActuatorError(f"{type(self).__name__} is closed")
        t, r = clamp_command(throttle, rudder)
        self._send(t, r)
        self.commands_sent += 1
        self.last_command = (t, r)

    def send_safe(self) -> None:
        """Throttle idle (0), rudder neutral (0)."""
        self.send(0.0, 0.0)

    def close(self) -> None:
        """Release the bus (idempotent). Does not send anything by itself unless the
        backend documents it; call :meth:`send_safe` first."""
        if self._closed:
            return
        self._closed = True
        self._close()

    @abstractmethod
    def _send(self, throttle: float, rudder: float) -> None:
        """Deliver a clamped command."""

    def _close(self) -> None:
        pass

    def __enter__(self) -> "ActuatorBus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
