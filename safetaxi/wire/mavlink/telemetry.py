"""The telemetry codec: every MAVLink message the companion sends about itself and what
it tracks, and how a receiver (the SOC, a GCS, the harness) reads them back.

Frames: the companion works in ENU (x East, y North, heading theta CCW from
East). MAVLink wants NED: x_ned = north, y_ned = east, z_ned = -up, yaw =
pi/2 - theta (clockwise from North), wrapped to (-pi, pi].

Sent (companion): HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
custom_mode = the taxi state code), ODOMETRY (to the FC, NED / FRD as ArduPilot
expects), GLOBAL_POSITION_INT (the mocap position scaled and geo-referenced with
pymap3d through ``GeoReference``), LOCAL_POSITION_NED, ATTITUDE,
NAMED_VALUE_FLOAT (:data:`VALUE_NAMES`), STATUSTEXT (split into MAVLink 2 chunks
of 50 characters with a shared ``id``; :class:`StatusTextAssembler` joins them),
COMMAND_ACK, and ADSB_VEHICLE for each tracked obstacle (:func:`adsb_vehicle`: a
stock GCS draws ADS-B traffic on its map). The SOC's own HEARTBEAT is
:func:`soc_heartbeat`.
"""
from __future__ import annotations

import hashlib
import math
from typing import Any, Protocol, Sequence

import numpy as np

from .clearance import GeoReference
from .dialect import mavlink

STATUSTEXT_LEN = 50
ADSB_CALLSIGN_LEN = 8  # ADSB_VEHICLE.callsign is char[9]: 8 characters and the terminator
#: below this speed (m/s, mocap frame) a track's velocity direction is filter noise, so its
#: course over ground (ADSB_VEHICLE.heading) is not flagged valid
ADSB_COURSE_MIN_SPEED = 0.05
#: the companion's NAMED_VALUE_FLOAT telemetry values; ``clearance`` is the id of the clearance
#: it holds (NaN: none; ids are below 2**24, exact in the float), so a SOC whose upload lost its
#: MISSION_ACKs learns from the telemetry which clearance the aircraft took
VALUE_NAMES = ("state", "solve_ms", "min_h", "fallbacks", "sig_rej", "ra_brakes", "deadlines", "clearance")


class TrackedBody(Protocol):
    """What :func:`adsb_vehicle` reports of a tracked body (ENU m, m/s, s)."""

    name: str
    position: Sequence[float]
    velocity: Sequence[float]
    age: float


def yaw_ned(theta_enu: float) -> float:
    y = math.pi / 2 - float(theta_enu)
    return math.atan2(math.sin(y), math.cos(y))


def _q_from_yaw(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def heartbeat(state_code: int, *, moving: bool, failsafe: bool) -> Any:
    status = (mavlink.MAV_STATE_CRITICAL if failsafe else
              mavlink.MAV_STATE_ACTIVE if moving else mavlink.MAV_STATE_STANDBY)
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(state_code), status, 3)


def odometry(t_us: int, x: np.ndarray, velocity: np.ndarray, yaw_rate_enu: float = 0.0,
             quality: int = 100) -> Any:
    """ODOMETRY (external navigation for the autopilot's EKF): position north / east / down of the
    mocap origin (MAV_FRAME_LOCAL_FRD, as ArduPilot takes it), velocity in body FRD (forward speed),
    angular rates in body FRD (planar: roll and pitch rates 0, yaw rate = minus the ENU heading
    rate); covariances unknown (MAVLink: NaN in their first element); estimator MOCAP."""
    px, py, th, v = (float(a) for a in x)
    yaw = yaw_ned(th)
    unknown = [math.nan] + [0.0] * 20
    return mavlink.MAVLink_odometry_message(
        int(t_us) & 0xFFFFFFFFFFFFFFFF, mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD,
        py, px, 0.0, _q_from_yaw(yaw), v, 0.0, 0.0, 0.0, 0.0, _finite(-float(yaw_rate_enu)),
        unknown, unknown, 0, mavlink.MAV_ESTIMATOR_TYPE_MOCAP, int(quality))


def gps_global_origin(target_system: int, geo: GeoReference, t_us: int) -> Any:
    """SET_GPS_GLOBAL_ORIGIN: the EKF origin an autopilot needs to turn external navigation into a
    global position (the mocap origin; altitude MSL, mm)."""
    return mavlink.MAVLink_set_gps_global_origin_message(
        int(target_system), int(round(geo.lat0 * 1e7)), int(round(geo.lon0 * 1e7)),
        int(round(geo.msl0 * 1000)), int(t_us) & 0xFFFFFFFFFFFFFFFF)


def message_interval_command(target_system: int, message_id: int, rate_hz: float,
                             target_component: int = 1) -> Any:
    """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL: ``message_id`` every 1/rate_hz s (param2 in us)."""
    return mavlink.MAVLink_command_long_message(
        int(target_system), int(target_component), mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
        float(message_id), float(round(1e6 / rate_hz)), 0.0, 0.0, 0.0, 0.0, 0.0)


def global_position_int(time_boot_ms: int, geo: GeoReference, x: np.ndarray,
                        velocity: np.ndarray) -> Any:
    px, py, th, _v = (float(a) for a in x)
    lat, lon = geo.to_geodetic(px, py)
    ve, vn = (float(velocity[0]) * geo.scale, float(velocity[1]) * geo.scale)
    hdg = int(round(math.degrees(yaw_ned(th)) * 100)) % 36000
    return mavlink.MAVLink_global_position_int_message(
        time_boot_ms & 0xFFFFFFFF, int(round(lat * 1e7)), int(round(lon * 1e7)),
        int(round(geo.msl0 * 1000)), 0, _i16(vn * 100), _i16(ve * 100), 0, hdg)


def local_position_ned(time_boot_ms: int, x: np.ndarray, velocity: np.ndarray) -> Any:
    return mavlink.MAVLink_local_position_ned_message(
        time_boot_ms & 0xFFFFFFFF, float(x[1]), float(x[0]), 0.0,
        float(velocity[1]), float(velocity[0]), 0.0)


def attitude(time_boot_ms: int, theta: float, yaw_rate_enu: float = 0.0) -> Any:
    return mavlink.MAVLink_attitude_message(time_boot_ms & 0xFFFFFFFF, 0.0, 0.0, yaw_ned(theta),
                                            0.0, 0.0, -float(yaw_rate_enu))


def named_value_float(time_boot_ms: int, name: str, value: float) -> Any:
    if len(name) > 10:
        raise ValueError(f"NAMED_VALUE_FLOAT name {name!r} longer than 10 characters")
    return mavlink.MAVLink_named_value_float_message(time_boot_ms & 0xFFFFFFFF, name.encode("ascii"),
                                                     float(value))


class StatusText:
    """STATUSTEXT builder: texts over 50 characters go out as MAVLink 2 chunks."""

    def __init__(self, prefix: str = "") -> None:
        self.prefix = prefix
        self._id = 0

    def build(self, severity: int, text: str) -> list[Any]:
        raw = (self.prefix + text).encode("ascii", "replace")[:4 * STATUSTEXT_LEN]
        if len(raw) <= STATUSTEXT_LEN:
            return [mavlink.MAVLink_statustext_message(int(severity), raw, 0, 0)]
        self._id = self._id % 65535 + 1
        chunks = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
        if len(chunks[-1]) == STATUSTEXT_LEN:
            chunks.append(b"")  # a full last chunk needs a terminating empty one
        return [mavlink.MAVLink_statustext_message(int(severity), c, self._id, k)
                for k, c in enumerate(chunks)]


def command_ack(command: int, result: int, target_system: int, target_component: int,
                result_param2: int = 0) -> Any:
    return mavlink.MAVLink_command_ack_message(int(command), int(result), 0, int(result_param2),
                                               int(target_system), int(target_component))


def adsb_icao(name: str) -> int:
    """The 24-bit ICAO address of a tracked body: the first three bytes of SHA-256 of its
    name (UTF-8), big-endian. Stable across restarts and aircraft (every companion that
    tracks ``box1`` reports the same address, so the SOC merges their reports), and unique
    for the full name even where two callsigns (8 characters) are not."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:3], "big")


def adsb_callsign(name: str) -> bytes:
    """ADSB_VEHICLE.callsign of a body: its name, non-ASCII characters as '?', cut to 8."""
    return name.encode("ascii", "replace")[:ADSB_CALLSIGN_LEN]


def adsb_vehicle(geo: GeoReference, obstacle: TrackedBody) -> Any:
    """ADSB_VEHICLE for one tracked obstacle (ENU m and m/s in, MAVLink units out).

    ICAO_address = :func:`adsb_icao`; callsign = :func:`adsb_callsign`; lat / lon
    (degE7) = the geo-referenced (scaled) position; altitude (mm, GEOMETRIC) = the
    origin's height, as GLOBAL_POSITION_INT has it (everything taxis on one plane);
    hor_velocity (cm/s) = the filtered speed, scaled; heading (cdeg) = course over
    ground, flagged valid only at ADSB_COURSE_MIN_SPEED or more; ver_velocity 0, not
    flagged (not estimated); emitter SERVICE_SURFACE (a body on the movement area,
    moving or not); tslc = whole seconds since its last mocap sample; squawk 0.
    """
    px, py = (float(v) for v in obstacle.position)
    ve, vn = (float(v) for v in obstacle.velocity)
    if not all(math.isfinite(v) for v in (px, py, ve, vn, obstacle.age)):
        raise ValueError(f"obstacle {obstacle.name!r}: non-finite position, velocity or age")
    lat, lon = geo.to_geodetic(px, py)
    speed = math.hypot(ve, vn)
    flags = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
             | mavlink.ADSB_FLAGS_VALID_VELOCITY | mavlink.ADSB_FLAGS_VALID_CALLSIGN)
    course = 0
    if speed >= ADSB_COURSE_MIN_SPEED:
        flags |= mavlink.ADSB_FLAGS_VALID_HEADING
        course = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000  # CW from North
    return mavlink.MAVLink_adsb_vehicle_message(
        adsb_icao(obstacle.name), int(round(lat * 1e7)), int(round(lon * 1e7)),
        mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC, int(round(geo.h0 * 1000)), course,
        min(65535, int(round(speed * geo.scale * 100))), 0, adsb_callsign(obstacle.name),
        mavlink.ADSB_EMITTER_TYPE_SERVICE_SURFACE, min(255, int(max(0.0, obstacle.age))), flags, 0)


def _finite(v: float) -> float:
    return v if math.isfinite(v) else 0.0


def _i16(v: float) -> int:
    if not math.isfinite(v):
        return 0
    return max(-32768, min(32767, int(round(v))))


def soc_heartbeat() -> Any:
    """The SOC's HEARTBEAT: a ground control station, no autopilot."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE, 3)


def heading_enu(yaw: float) -> float:
    """A NED yaw (rad, CW from North) as an ENU heading (CCW from East), wrapped to (-pi, pi]."""
    y = math.pi / 2 - float(yaw)
    return math.atan2(math.sin(y), math.cos(y))


def text_of(field: Any) -> str:
    """A MAVLink char[] field as text (pymavlink gives str or bytes), NULs stripped."""
    s = field if isinstance(field, str) else bytes(field).decode("ascii", "replace")
    return s.rstrip("\x00")


class StatusTextAssembler:
    """Joins STATUSTEXT chunks (MAVLink 2 ``id`` / ``chunk_seq``) as :class:`StatusText` splits them."""

    MAX_CHUNKS = 4

    def __init__(self) -> None:
        self._chunks: dict[int, list[str]] = {}

    def feed(self, msg: Any) -> str | None:
        """The whole text once complete, else None (a chunk of a longer text)."""
        text = text_of(msg.text)
        mid = int(getattr(msg, "id", 0) or 0)
        if not mid:
            return text
        parts = self._chunks.setdefault(mid, [])
        parts.append(text)
        if len(text) >= STATUSTEXT_LEN and len(parts) < self.MAX_CHUNKS:
            return None
        return "".join(self._chunks.pop(mid))


__all__ = ["VALUE_NAMES", "TrackedBody", "StatusText", "StatusTextAssembler", "heartbeat", "odometry",
           "global_position_int", "local_position_ned", "gps_global_origin", "message_interval_command", "attitude", "named_value_float", "command_ack",
           "adsb_vehicle", "adsb_icao", "adsb_callsign", "yaw_ned", "heading_enu", "soc_heartbeat", "text_of"]
