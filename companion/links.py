"""The companion's MAVLink links (pymavlink) and the messages it sends on them.

* :class:`MavLink` -- one pymavlink connection opened from a config URL
  (``companion.mavlink.url``) as system ``system_id``, component
  ``MAV_COMP_ID_ONBOARD_COMPUTER`` (191), with MAVLink 2 signing attached
  through :class:`companion.mavlink.signing.SigningPolicy` before the first
  packet is read: every outgoing packet is signed; unsigned, wrongly signed,
  replayed and MAVLink 1 packets are rejected by the policy, counted in
  ``policy.stats`` and logged (logger ``companion.mavlink.signing``); on the
  FC link the FC's unsigned HEARTBEAT (and a SiK radio's RADIO_STATUS) are the
  only exceptions (``fc_link_whitelist``), on the SOC link there are none.
  :meth:`MavLink.receive` drains the socket without blocking and never raises:
  garbage becomes BAD_DATA (counted in ``bad_data``) and any error of the
  parser or the socket is caught, counted and logged.
* :class:`FcStatus` -- what the FC's heartbeat says (armed, mode, signed?).
* builders for what goes out: HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER,
  MAV_AUTOPILOT_INVALID, 1 Hz), ODOMETRY (to the FC, NED / FRD as ArduPilot
  expects), and the SOC telemetry: GLOBAL_POSITION_INT (the mocap position
  scaled and geo-referenced with pymap3d through ``GeoReference``),
  LOCAL_POSITION_NED, ATTITUDE, NAMED_VALUE_FLOAT and STATUSTEXT (split into
  MAVLink 2 chunks of 50 characters with a shared ``id``), and ADSB_VEHICLE
  for each tracked obstacle (:func:`adsb_vehicle`: a stock GCS draws ADS-B
  traffic on its map, so QGroundControl or MAVProxy beside the SOC see the
  obstacles as the aircraft see them).

Frames: the companion works in ENU (x East, y North, heading theta CCW from
East). MAVLink wants NED: x_ned = north, y_ned = east, z_ned = -up, yaw =
pi/2 - theta (clockwise from North), wrapped to (-pi, pi].
"""
from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from .estimator import Obstacle
from .mavlink.clearance import GeoReference
from .mavlink.dialect import COMP_AUTOPILOT, COMP_ONBOARD_COMPUTER, mavlink
from .mavlink.signing import SigningPolicy, SigningStateStore, UnsignedAllow
from .mavlink.url import LinkUrl

log = logging.getLogger("companion.links")

MAX_MESSAGES_PER_DRAIN = 2000
STATUSTEXT_LEN = 50
ADSB_CALLSIGN_LEN = 8  # ADSB_VEHICLE.callsign is char[9]: 8 characters and the terminator
#: below this speed (m/s, mocap frame) a track's velocity direction is filter noise, so its
#: course over ground (ADSB_VEHICLE.heading) is not flagged valid
ADSB_COURSE_MIN_SPEED = 0.05


def yaw_ned(theta_enu: float) -> float:
    y = math.pi / 2 - float(theta_enu)
    return math.atan2(math.sin(y), math.cos(y))


def _q_from_yaw(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


class MavLink:
    """One MAVLink link of the companion (``name`` = ``"fc"`` or ``"soc"``)."""

    def __init__(self, name: str, url: LinkUrl, *, system_id: int, key: bytes,
                 state_store: SigningStateStore | None, whitelist: Iterable[UnsignedAllow] = (),
                 link_id: int = 1) -> None:
        self.name = name
        self.url = url
        self.system_id = int(system_id)
        self.policy = SigningPolicy(key, link_name=name, state_store=state_store,
                                    unsigned_whitelist=whitelist, link_id=link_id)
        self.conn: Any = None
        self.bad_data = 0
        self.errors = 0
        self.received = 0
        self.sent = 0
        self.send_errors = 0
        self.truncated = 0  # datagrams that ended inside a packet (UDP)

    def open(self) -> None:
        self.conn = self.url.open(source_system=self.system_id, source_component=COMP_ONBOARD_COMPUTER)
        self.conn.first_byte = False  # never let the first packet re-select the wire version
        self.conn.mav.robust_parsing = True
        self.policy.attach(self.conn)

    def fileno(self) -> int | None:
        port = getattr(self.conn, "port", None)
        try:
            return port.fileno() if port is not None else None
        except (OSError, ValueError, AttributeError):
            return None

    @property
    def datagrams(self) -> bool:
        return self.url.scheme in ("udpin", "udpout")

    def _reset_parser(self) -> None:
        mav = self.conn.mav
        if mav.buf_len() > 0:
            self.truncated += 1
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def _receive_datagrams(self) -> list[Any]:
        """UDP: every datagram is parsed on its own. A MAVLink packet never spans
        datagrams, so a truncated packet at the end of one (garbage) must not
        swallow the start of the next (a real command)."""
        out: list[Any] = []
        for _ in range(MAX_MESSAGES_PER_DRAIN):
            try:
                data = self.conn.recv()
            except Exception as exc:
                self.errors += 1
                if self.errors <= 10 or self.errors % 100 == 0:
                    log.warning("link %s: receive error (%d so far): %r", self.name, self.errors, exc)
                break
            if not data:
                break
            self._reset_parser()
            msgs: list[Any] = []
            try:
                m = self.conn.mav.parse_char(data)
                while m is not None:
                    msgs.append(m)
                    m = self.conn.mav.parse_char(b"")
            except Exception as exc:  # a parser error must not stop the program
                self.errors += 1
                if self.errors <= 10 or self.errors % 100 == 0:
                    log.warning("link %s: parse error (%d so far): %r", self.name, self.errors, exc)
            self._reset_parser()
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.bad_data += 1
                    continue
                try:
                    self.conn.post_message(m)
                except Exception:
                    pass
                self.received += 1
                out.append(m)
        return out

    def receive(self) -> list[Any]:
        """Every message waiting (BAD_DATA filtered out and counted); never raises."""
        out: list[Any] = []
        if self.conn is None:
            return out
        if self.datagrams:
            return self._receive_datagrams()
        for _ in range(MAX_MESSAGES_PER_DRAIN):
            try:
                msg = self.conn.recv_msg()
            except Exception as exc:  # a parser or socket error must not stop the program
                self.errors += 1
                if self.errors <= 10 or self.errors % 100 == 0:
                    log.warning("link %s: receive error (%d so far): %r", self.name, self.errors, exc)
                try:  # drop whatever the parser held
                    self.conn.mav.buf = bytearray()
                    self.conn.mav.buf_index = 0
                except Exception:
                    pass
                continue
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                self.bad_data += 1
                continue
            self.received += 1
            out.append(msg)
        return out

    def send(self, msg: Any) -> bool:
        if self.conn is None:
            return False
        try:
            self.conn.mav.send(msg)
            self.sent += 1
            return True
        except Exception as exc:  # e.g. ECONNREFUSED on a udpout whose peer is down
            self.send_errors += 1
            if self.send_errors <= 10 or self.send_errors % 100 == 0:
                log.warning("link %s: send %s failed (%d so far): %r", self.name,
                            msg.get_type(), self.send_errors, exc)
            return False

    def maybe_persist(self, now: float) -> None:
        try:
            self.policy.maybe_persist(now)
        except Exception as exc:
            log.error("link %s: cannot persist signing state: %s", self.name, exc)

    def close(self) -> None:
        try:
            self.policy.close()
        except Exception as exc:
            log.error("link %s: cannot persist signing state: %s", self.name, exc)
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:
                pass
            self.conn = None


@dataclass
class FcStatus:
    """The flight controller as its HEARTBEAT shows it."""

    system_id: int
    last_heartbeat: float | None = None
    signed: bool | None = None
    armed: bool | None = None
    mode: int | None = None
    autopilot: int | None = None
    heartbeats: int = 0
    changes: list[str] = field(default_factory=list)

    def on_heartbeat(self, msg: Any, now: float) -> bool:
        """Feed a HEARTBEAT; True if it was the FC's (system_id, component 1)."""
        if msg.get_srcSystem() != self.system_id or msg.get_srcComponent() != COMP_AUTOPILOT:
            return False
        if int(msg.type) in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
            return False
        armed = bool(int(msg.base_mode) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        signed = bool(getattr(msg, "_signed", False))
        if armed != self.armed and self.armed is not None:
            self.changes.append("FC armed" if armed else "FC disarmed")
        if self.mode is not None and int(msg.custom_mode) != self.mode:
            self.changes.append(f"FC mode {int(msg.custom_mode)}")
        if signed != self.signed:
            if not signed:
                self.changes.append("FC heartbeat unsigned")
        self.armed, self.mode, self.signed = armed, int(msg.custom_mode), signed
        self.autopilot = int(msg.autopilot)
        self.last_heartbeat = now
        self.heartbeats += 1
        return True


# ----------------------------------------------------------------- builders
def heartbeat(state_code: int, *, moving: bool, failsafe: bool) -> Any:
    status = (mavlink.MAV_STATE_CRITICAL if failsafe else
              mavlink.MAV_STATE_ACTIVE if moving else mavlink.MAV_STATE_STANDBY)
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(state_code), status, 3)


def odometry(t_us: int, x: np.ndarray, velocity: np.ndarray, quality: int = 100) -> Any:
    """ODOMETRY: position in MAV_FRAME_LOCAL_FRD-style local NED, velocity in body FRD."""
    px, py, th, v = (float(a) for a in x)
    yaw = yaw_ned(th)
    nan21 = [math.nan] * 21
    return mavlink.MAVLink_odometry_message(
        int(t_us) & 0xFFFFFFFFFFFFFFFF, mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD,
        py, px, 0.0, _q_from_yaw(yaw), v, 0.0, 0.0, 0.0, 0.0, math.nan,
        nan21, nan21, 0, mavlink.MAV_ESTIMATOR_TYPE_VISION, int(quality))


def global_position_int(time_boot_ms: int, geo: GeoReference, x: np.ndarray,
                        velocity: np.ndarray) -> Any:
    px, py, th, _v = (float(a) for a in x)
    lat, lon = geo.to_geodetic(px, py)
    ve, vn = (float(velocity[0]) * geo.scale, float(velocity[1]) * geo.scale)
    hdg = int(round(math.degrees(yaw_ned(th)) * 100)) % 36000
    return mavlink.MAVLink_global_position_int_message(
        time_boot_ms & 0xFFFFFFFF, int(round(lat * 1e7)), int(round(lon * 1e7)),
        int(round(geo.h0 * 1000)), 0, _i16(vn * 100), _i16(ve * 100), 0, hdg)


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


def adsb_vehicle(geo: GeoReference, obstacle: Obstacle) -> Any:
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


def _i16(v: float) -> int:
    if not math.isfinite(v):
        return 0
    return max(-32768, min(32767, int(round(v))))


__all__ = ["MavLink", "FcStatus", "StatusText", "heartbeat", "odometry", "global_position_int",
           "local_position_ned", "attitude", "named_value_float", "command_ack", "adsb_vehicle",
           "adsb_icao", "adsb_callsign", "yaw_ned"]
