"""Open an actuator backend by URL (python-can's ``can.Bus(interface=...)``).

URLs (:func:`open_actuators`)::

    ppm:/dev/ttyACM0?baud=57600&mode=2000          companion.actuators.ppm
    mavlink-rc:?throttle=3&rudder=1&rudder_sign=-1      companion.actuators.mavlink_rc
                                                   (needs connection=<FC link>, target_system=,
                                                   clock=)
    dronecan:virtual:CHANNEL?node=N&esc=0&actuator=0
    dronecan:udp_multicast:239.74.163.2?node=N     companion.actuators.dronecan
    null:                                          NullActuators (records, sends nothing)

The URL is parsed and checked once, by
:func:`safetaxi.wire.actuator_url.parse_actuator_url` (the config reader's
check and the opening are the same). Each backend module is imported only
when its scheme is opened, so the flight install needs no DroneCAN stack for a
PPM aircraft.
"""
from __future__ import annotations

from typing import Any

from companion.actuators.base import ActuatorBus
from safetaxi.wire.actuator_url import ActuatorUrl, parse_actuator_url


def open_actuators(url: "str | ActuatorUrl", **deps: Any) -> ActuatorBus:
    """Open the actuator backend named by ``url`` (see module docstring), a string or
    what :func:`~safetaxi.wire.actuator_url.parse_actuator_url` made of one (the config's).

    ``deps`` are handed to the backend: ``serial=`` (an open pyserial-like
    object) for ``ppm:``, ``connection=`` (pymavlink connection, required) for
    ``mavlink-rc:`` (with ``target_system=``, the aircraft's system id, and ``clock=``), ``bus=`` (an open python-can bus) for ``dronecan:``.
    Raises ``ValueError`` naming the URL for a malformed or unknown URL.
    """
    spec = parse_actuator_url(url) if isinstance(url, str) else url
    if spec.scheme == "ppm":
        from companion.actuators.ppm import PpmActuators
        return PpmActuators.from_url(spec, **deps)
    if spec.scheme == "mavlink-rc":
        from companion.actuators.mavlink_rc import MavlinkRcActuators
        return MavlinkRcActuators.from_url(spec, **deps)
    if spec.scheme == "dronecan":
        from companion.actuators.dronecan import DroneCanActuators
        return DroneCanActuators.from_url(spec, **deps)
    if deps:
        raise ValueError(f"actuator URL {spec.url!r}: unexpected arguments {sorted(deps)}")
    from companion.actuators.null import NullActuators
    return NullActuators()


__all__ = ["open_actuators", "parse_actuator_url"]
