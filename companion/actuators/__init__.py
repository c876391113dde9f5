"""Actuator backends; see :mod:`companion.actuators.base`."""
from companion.actuators.base import (  # noqa: F401
    ActuatorBus,
    ActuatorError,
    NullActuators,
    open_actuators,
)

__all__ = ["ActuatorBus", "ActuatorError", "NullActuators", "open_actuators"]
