"""Open an actuator backend by URL (python-can's ``can.Bus(interface=...)``).

URLs (:func:`open_actuators`)::

    ppm:/dev/ttyACM0?baud=57600&mode=2000          companion.actuators.ppm
    mavlink-rc:?sysid=1&compid=1&throttle=3&rudder=4&rudder_sign=-1
                                                   companion.actuators.mavlink_rc
                                                   (needs connection=<pymavlink conn>)
    dronecan:virtual:CHANNEL?node=N&esc=0&actuator=0
    dronecan:udp_multicast:239.74.163.2?node=N     companion.actuators.dronecan
    null:                                          NullActuators (records, sends nothing)

Each backend module is imported only when its scheme is opened, so the flight
install needs no DroneCAN stack for a PPM aircraft.
"""
from __future__ import annotations

from typing import Any

from companion.actuators.base import ActuatorBus


def open_actuators(url: str, **deps: Any) -> ActuatorBus:
    """Open the actuator backend named by ``url`` (see module docstring).

    ``deps`` are handed to the backend: ``serial=`` (an open pyserial-like
    object) for ``ppm:``, ``connection=`` (pymavlink connection, required) for
    ``mavlink-rc:``, ``bus=`` (an open python-can bus) for ``dronecan:``.
    Raises ``ValueError`` naming the URL for a malformed or unknown URL.
    """
    if not isinstance(url, str) or ":" not in url:
        raise ValueError(f"actuator URL {url!r}: expected 'scheme:...' "
                         "(ppm:, mavlink-rc:, dronecan:, null:)")
    scheme = url.split(":", 1)[0].lower()
    if scheme == "ppm":
        from companion.actuators.ppm import PpmActuators
        return PpmActuators.from_url(url, **deps)
    if scheme == "mavlink-rc":
        from companion.actuators.mavlink_rc import MavlinkRcActuators
        return MavlinkRcActuators.from_url(url, **deps)
    if scheme == "dronecan":
        from companion.actuators.dronecan import DroneCanActuators
        return DroneCanActuators.from_url(url, **deps)
    if scheme == "null":
        rest = url.split(":", 1)[1]
        if rest.strip("/"):
            raise ValueError(f"actuator URL {url!r}: 'null:' takes no arguments")
        if deps:
            raise ValueError(f"actuator URL {url!r}: unexpected arguments {sorted(deps)}")
        from companion.actuators.null import NullActuators
        return NullActuators()
    raise ValueError(f"actuator URL {url!r}: unknown scheme {scheme!r} "
                     "(expected ppm:, mavlink-rc:, dronecan: or null:)")


__all__ = ["open_actuators"]
