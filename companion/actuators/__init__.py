"""Actuator buses: :mod:`.base` (the abstract bus), one module per backend
(:mod:`.ppm`, :mod:`.mavlink_rc`, :mod:`.dronecan`, :mod:`.null`), :mod:`.interface`
(open one by URL)."""
from companion.actuators.base import ActuatorBus, ActuatorError  # noqa: F401
from companion.actuators.interface import open_actuators  # noqa: F401

__all__ = ["ActuatorBus", "ActuatorError", "open_actuators"]
