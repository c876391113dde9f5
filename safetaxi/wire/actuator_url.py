"""Actuator URLs (the companion's ``[links] actuators``), parsed and checked once.

::

    ppm:/dev/ttyACM0?baud=57600&mode=2000&write_timeout=0.05   the PPM converter
    mavlink-rc:?throttle=3&rudder=1&rudder_sign=-1&servo_throttle=3&servo_rudder=1
                                                               RC_CHANNELS_OVERRIDE to the autopilot
    dronecan:INTERFACE:CHANNEL?node=N&esc=0&actuator=0&priority=16&bitrate=B&fd=0
                                                               DroneCAN on a python-can bus
    null:                                                      nothing sent (dry runs)

:func:`parse_actuator_url` checks everything that can be checked without
opening a device: the syntax, every option and its range, the RC channel
mapping, the DroneCAN node, and that the python-can interface exists. The
config reader calls it (so ``companion --check`` refuses what start-up
would) and the backends open what it returns
(``companion.actuators.open_actuators``); the backends' own constructors
check their arguments with the same :class:`RcMapping` / :class:`DroneCanNode`.
Every problem is a ``ValueError`` naming the URL. Nothing heavy is imported
(python-can only for a ``dronecan:`` URL, to list its interfaces).
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Any, Union
from urllib.parse import parse_qs

from . import ppm

SCHEMES = ("ppm", "mavlink-rc", "dronecan", "null")
RC_CHANNELS = 18  # RC_CHANNELS_OVERRIDE carries chan1..chan18
SERVO_OUTPUTS = 16  # SERVO_OUTPUT_RAW reports servo1..servo16
#: ArduPilot's RCn_MIN / RCn_TRIM / RCn_MAX defaults (us): the range of an RC input
RC_MIN_US, RC_TRIM_US, RC_MAX_US = 1100, 1500, 1900
_USE = "use ppm:/dev/ttyX?baud=N, mavlink-rc:?..., dronecan:IFACE:CHANNEL?node=N or null:"


def parse_query(url: str, query: str, allowed: dict[str, type]) -> dict[str, Any]:
    """Parse ``a=1&b=x`` with per-key types; ``ValueError`` naming the URL on any problem."""
    out: dict[str, Any] = {}
    try:
        pairs = parse_qs(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise ValueError(f"actuator URL {url!r}: malformed query {query!r}") from None
    for key, vals in pairs.items():
        if key not in allowed:
            raise ValueError(f"actuator URL {url!r}: unknown option {key!r} "
                             f"(allowed: {', '.join(sorted(allowed)) or 'none'})")
        if len(vals) != 1:
            raise ValueError(f"actuator URL {url!r}: option {key!r} given more than once")
        typ = allowed[key]
        try:
            out[key] = typ(vals[0])
        except (TypeError, ValueError):
            raise ValueError(f"actuator URL {url!r}: option {key}={vals[0]!r} is not a valid "
                             f"{typ.__name__}") from None
    return out


@dataclass(frozen=True)
class RcMapping:
    """Which RC inputs (1-based) carry throttle and steering, and which servo outputs (1-based,
    SERVO_OUTPUT_RAW) show their effect; defaults: ArduPilot Rover's RCMAP_THROTTLE 3,
    RCMAP_ROLL 1 (steering), SERVO3 Throttle, SERVO1 GroundSteering."""

    throttle: int = 3
    rudder: int = 1
    rudder_sign: int = -1
    servo_throttle: int = 3
    servo_rudder: int = 1

    def __post_init__(self) -> None:
        for name, c, top in (("throttle", self.throttle, RC_CHANNELS), ("rudder", self.rudder, RC_CHANNELS),
                             ("servo_throttle", self.servo_throttle, SERVO_OUTPUTS),
                             ("servo_rudder", self.servo_rudder, SERVO_OUTPUTS)):
            if not 1 <= int(c) <= top:
                raise ValueError(f"{name} channel {c} outside 1..{top}")
        if self.throttle == self.rudder:
            raise ValueError(f"throttle and rudder are both RC channel {self.throttle}")
        if self.servo_throttle == self.servo_rudder:
            raise ValueError(f"servo_throttle and servo_rudder are both servo output {self.servo_throttle}")
        if self.rudder_sign not in (1, -1):
            raise ValueError(f"rudder_sign must be +1 or -1, got {self.rudder_sign!r}")


@dataclass(frozen=True)
class DroneCanNode:
    """Our DroneCAN node and the indices we command."""

    node_id: int
    esc_index: int = 0
    actuator_id: int = 0
    priority: int = 16

    def __post_init__(self) -> None:
        if not 1 <= int(self.node_id) <= 127:
            raise ValueError(f"DroneCAN node id {self.node_id} outside 1..127")
        if not 0 <= int(self.esc_index) <= 19:
            raise ValueError(f"ESC index {self.esc_index} outside 0..19 (RawCommand holds 20)")
        if not 0 <= int(self.actuator_id) <= 255:
            raise ValueError(f"actuator id {self.actuator_id} outside 0..255")
        if not 0 <= int(self.priority) <= 31:
            raise ValueError(f"priority {self.priority} outside 0..31")


@dataclass(frozen=True)
class PpmUrl:
    url: str
    device: str
    baud: int = ppm.BAUD_RATE
    mode: int = ppm.MODE_STABILIZED_US
    write_timeout: float = 0.05
    scheme = "ppm"

    def __str__(self) -> str:
        return self.url


@dataclass(frozen=True)
class MavlinkRcUrl:
    url: str
    mapping: RcMapping = RcMapping()
    scheme = "mavlink-rc"

    def __str__(self) -> str:
        return self.url


@dataclass(frozen=True)
class DroneCanUrl:
    url: str
    interface: str
    channel: str
    node: DroneCanNode
    bitrate: int | None = None
    fd: bool = False
    scheme = "dronecan"

    def __str__(self) -> str:
        return self.url


@dataclass(frozen=True)
class NullUrl:
    url: str = "null:"
    scheme = "null"

    def __str__(self) -> str:
        return self.url


ActuatorUrl = Union[PpmUrl, MavlinkRcUrl, DroneCanUrl, NullUrl]


def _ppm(url: str, rest: str) -> PpmUrl:
    if rest.startswith("//"):
        rest = rest[2:]
    device, _, query = rest.partition("?")
    if not device:
        raise ValueError(f"actuator URL {url!r}: missing serial device (e.g. ppm:/dev/ttyACM0)")
    if not device.startswith("/"):
        raise ValueError(f"actuator URL {url!r}: ppm needs an absolute device path, e.g. ppm:/dev/ttyACM0?baud=57600")
    opts = parse_query(url, query, {"baud": int, "mode": int, "write_timeout": float})
    baud = opts.get("baud", ppm.BAUD_RATE)
    if not 300 <= baud <= 4_000_000:
        raise ValueError(f"actuator URL {url!r}: baud {baud} out of range")
    mode = opts.get("mode", ppm.MODE_STABILIZED_US)
    if not ppm.PULSE_MIN_US <= mode <= ppm.PULSE_MAX_US:
        raise ValueError(f"actuator URL {url!r}: mode {mode} us outside 1000..2000")
    wt = opts.get("write_timeout", 0.05)
    if not 0 < wt <= 10:
        raise ValueError(f"actuator URL {url!r}: write_timeout must be in (0, 10] s")
    return PpmUrl(url, device, baud, mode, wt)


def _mavlink_rc(url: str, rest: str) -> MavlinkRcUrl:
    if rest.startswith("//"):
        rest = rest[2:]
    path, _, query = rest.partition("?")
    if path.strip("/"):
        raise ValueError(f"actuator URL {url!r}: mavlink-rc takes options only "
                         "(the link is the FC connection), e.g. mavlink-rc:?rudder=1")
    o = parse_query(url, query, {"throttle": int, "rudder": int, "rudder_sign": int, "servo_throttle": int,
                                 "servo_rudder": int})
    try:
        mapping = RcMapping(**o)
    except ValueError as e:
        raise ValueError(f"actuator URL {url!r}: {e}") from None
    return MavlinkRcUrl(url, mapping)


def _dronecan(url: str, rest: str) -> DroneCanUrl:
    rest, _, query = rest.partition("?")
    interface, sep, channel = rest.partition(":")
    if not interface or not sep or not channel:
        raise ValueError(f"actuator URL {url!r}: expected dronecan:INTERFACE:CHANNEL?node=N "
                         "(e.g. dronecan:virtual:taxi?node=42)")
    o = parse_query(url, query, {"node": int, "esc": int, "actuator": int, "priority": int, "bitrate": int, "fd": int})
    if "node" not in o:
        raise ValueError(f"actuator URL {url!r}: missing node=N (our DroneCAN node id 1..127)")
    try:
        node = DroneCanNode(o["node"], o.get("esc", 0), o.get("actuator", 0), o.get("priority", 16))
    except ValueError as e:
        raise ValueError(f"actuator URL {url!r}: {e}") from None
    if o.get("fd", 0) not in (0, 1):
        raise ValueError(f"actuator URL {url!r}: fd must be 0 or 1")
    if "bitrate" in o and not 1_000 <= o["bitrate"] <= 10_000_000:
        raise ValueError(f"actuator URL {url!r}: bitrate {o['bitrate']} outside 1000..10000000")
    for package in ("can", "dronecan"):
        if importlib.util.find_spec(package) is None:
            raise ValueError(f"actuator URL {url!r}: the {package!r} package is not installed")
    from can.interfaces import VALID_INTERFACES

    if interface not in VALID_INTERFACES:
        raise ValueError(f"actuator URL {url!r}: {interface!r} is not a python-can interface "
                         f"(one of {', '.join(sorted(VALID_INTERFACES))})")
    return DroneCanUrl(url, interface, channel, node, o.get("bitrate"), bool(o.get("fd", 0)))


def parse_actuator_url(url: str) -> ActuatorUrl:
    """Parse and check an actuator URL (module text); ``ValueError`` naming it and the problem."""
    if not isinstance(url, str) or ":" not in url:
        raise ValueError(f"actuator URL {url!r}: expected 'scheme:...' ({_USE})")
    url = url.strip()
    scheme, _, rest = url.partition(":")
    scheme = scheme.lower()
    if scheme == "ppm":
        return _ppm(url, rest)
    if scheme == "mavlink-rc":
        return _mavlink_rc(url, rest)
    if scheme == "dronecan":
        return _dronecan(url, rest)
    if scheme == "null":
        if rest.strip("/"):
            raise ValueError(f"actuator URL {url!r}: 'null:' takes no arguments")
        return NullUrl(url)
    raise ValueError(f"actuator URL {url!r}: unsupported, unknown scheme {scheme!r} ({_USE})")


__all__ = ["SCHEMES", "RC_CHANNELS", "SERVO_OUTPUTS", "RC_MIN_US", "RC_TRIM_US", "RC_MAX_US", "ActuatorUrl", "PpmUrl", "MavlinkRcUrl", "DroneCanUrl", "NullUrl", "RcMapping",
           "DroneCanNode", "parse_actuator_url", "parse_query"]
