"""Emulation of the aircraft's autopilot as a MAVLink peer: ArduPilot Rover, or PX4 where it differs.

Component 1 of the aircraft's system (``system_id``; the companion is component
191 of the same system). What a companion computer or a ground station sees
over MAVLink 2, after ArduPilot Rover's documentation (parameter names are
ArduPilot's; :attr:`params`, readable and settable over the parameter protocol):

* HEARTBEAT at 1 Hz **in the injected time** (``MAV_TYPE_GROUND_ROVER``,
  ``MAV_AUTOPILOT_ARDUPILOTMEGA``, ``custom_mode`` = the Rover mode number,
  :data:`ROVER_MODES`; ``base_mode`` custom-mode-enabled [+ armed];
  ``system_status`` STANDBY disarmed, ACTIVE armed);
* telemetry streams, each at its rate (:data:`DEFAULT_RATES_HZ`; deadlines
  without drift; ``MAV_CMD_SET_MESSAGE_INTERVAL`` changes them, as
  ArduPilot's does): SYS_STATUS (sensor bits incl. ``PREARM_CHECK`` healthy
  when arming would pass), GLOBAL_POSITION_INT (alt MSL, relative_alt above
  home) / LOCAL_POSITION_NED / ATTITUDE / VFR_HUD from the external navigation
  (the EKF's output: only while ODOMETRY is fresh, global ones once the EKF
  origin is set), HOME_POSITION (home = the first position after the origin),
  SERVO_OUTPUT_RAW (the outputs, below), RC_CHANNELS (the RC inputs);
* external navigation (``EK3_SRC1_POSXY`` = 6, ExternalNav): ODOMETRY with
  ``frame_id`` MAV_FRAME_LOCAL_FRD and ``child_frame_id`` MAV_FRAME_BODY_FRD,
  others ignored (counted); SET_GPS_GLOBAL_ORIGIN sets the EKF origin once
  (answered with GPS_GLOBAL_ORIGIN; later ones only answered);
* arming checks (``ARMING_CHECK`` 1): the board's safety switch
  (``BRD_SAFETY_DEFLT`` 1: on, never pressed here), fresh external navigation
  and an EKF origin; a refused arm sends ``STATUSTEXT "PreArm: ..."`` and ``COMMAND_ACK``
  FAILED; ``param2`` = 21196 forces it; ``arming_checks=False`` is
  ``ARMING_CHECK`` 0;
* modes: ``MAV_CMD_DO_SET_MODE`` (custom-mode flag in param1, mode in param2)
  and SET_MODE; a mode that needs a position estimate (AUTO, GUIDED, LOITER,
  RTL, SMART_RTL, FOLLOW, CIRCLE, DOCK) is refused without one, an unknown one
  too (FAILED, as ArduPilot's ``_set_mode_common``); without the custom flag
  UNSUPPORTED;
* RC override: RC_CHANNELS_OVERRIDE addressed to this system (routing: another
  target is not processed here) and sent by system ``SYSID_MYGCS`` (default
  255, ArduPilot's); from anyone else it is dropped silently (counted in
  ``stats.rc_refused``), as ArduPilot does. Each channel's override lasts
  ``RC_OVERRIDE_TIME`` s (3; -1 never expires, 0 disables overrides).
  ``RCMAP_ROLL`` (1) is steering, ``RCMAP_THROTTLE`` (3) throttle, scaled with
  ``RCn_MIN/TRIM/MAX``; an override of any other channel moves nothing;
* outputs: in MANUAL / ACRO / STEERING the steering input drives the servo
  whose ``SERVOn_FUNCTION`` is 26 (GroundSteering, SERVO1) and, armed, the
  throttle input the one with 70 (Throttle, SERVO3), each scaled to
  ``SERVOn_MIN/TRIM/MAX``; disarmed the throttle output sits at trim, in every
  other mode (HOLD, no mission to drive) both do; no input = trim;
* commands answered with COMMAND_ACK to the sender: ARM_DISARM, DO_SET_MODE,
  REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES (AUTOPILOT_VERSION),
  SET_MESSAGE_INTERVAL, GET_HOME_POSITION; anything else UNSUPPORTED;
* parameters: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE;
* MAVLink 2 signing with the aircraft's key (``key``; ``None``: not set up,
  everything unsigned accepted, what a stock GCS talks to); SETUP_SIGNING
  addressed to it installs a new key and initial timestamp (all zeros: signing
  off), signed once signing is on (the signing policy drops it unsigned).

``profile="px4"``: PX4 where it differs -- ``MAV_AUTOPILOT_PX4``; custom_mode
= main mode << 16 | sub mode << 24 (:data:`PX4_MODES`; DO_SET_MODE param2
main, param3 sub); no SYSID_MYGCS (any sender's override addressed here is
taken); OFFBOARD only while setpoints (SET_POSITION_TARGET_LOCAL_NED,
SET_ATTITUDE_TARGET) arrive at 2 Hz or more, else TEMPORARILY_REJECTED, and
leaving OFFBOARD to HOLD when they stop for 0.5 s; a refused arm is DENIED.

What it does not emulate (the remaining differences) is listed in
``docs/harness_design.md``, "The autopilot emulator".

Time: the emulator never reads a clock; :meth:`step` takes ``now`` (s) and
does everything due then. Faults: ``drop(direction, now)`` -> True drops a
packet (``"in"`` / ``"out"``); ``delay(direction, now)`` -> seconds to hold
it (:class:`hil.emulators.delay_line.DelayLine`, order kept).
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from safetaxi.wire.mavlink.dialect import COMP_AUTOPILOT, FORCE_DISARM_MAGIC, mavlink
from safetaxi.wire.mavlink.signing import SigningPolicy
from safetaxi.wire.mavlink.url import parse_link_url

from .delay_line import DelayLine, send_due

#: ArduPilot Rover flight modes (``custom_mode``).
ROVER_MODES = {0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW", 7: "SIMPLE",
               8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL", 15: "GUIDED", 16: "INITIALISING"}
MODE_MANUAL, MODE_ACRO, MODE_STEERING, MODE_HOLD, MODE_GUIDED = 0, 1, 3, 4, 15
_NEEDS_POSITION = {5, 6, 8, 9, 10, 11, 12, 15}
_RC_DRIVES = {MODE_MANUAL, MODE_ACRO, MODE_STEERING}
#: PX4 (main mode, sub mode) -> name; custom_mode = main << 16 | sub << 24
PX4_MODES = {(1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 3): "HOLD", (4, 4): "MISSION",
             (4, 5): "RTL", (6, 0): "OFFBOARD"}
PX4_MANUAL, PX4_HOLD, PX4_OFFBOARD = (1, 0), (4, 3), (6, 0)
HEARTBEAT_PERIOD_S = 1.0
RC_OVERRIDE_TIMEOUT_S = 3.0
ODOMETRY_TIMEOUT_S = 0.5
UINT16_MAX = 65535
FUNCTION_STEERING, FUNCTION_THROTTLE = 26, 70  # SERVOn_FUNCTION: GroundSteering, Throttle
FIRMWARE_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255  # "4.5.7 official"
#: streams and their default rates (Hz) -- ArduPilot's SRx_ groups send these
DEFAULT_RATES_HZ = {"SYS_STATUS": 1.0, "GLOBAL_POSITION_INT": 4.0, "LOCAL_POSITION_NED": 4.0, "ATTITUDE": 4.0,
                    "VFR_HUD": 4.0, "HOME_POSITION": 0.5, "SERVO_OUTPUT_RAW": 2.0, "RC_CHANNELS": 2.0}
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            | mavlink.MAV_SYS_STATUS_PREARM_CHECK)


def default_params(system_id: int) -> dict[str, float]:
    """The ArduPilot Rover parameters the emulator acts on, at ArduPilot's defaults."""
    p = {"SYSID_THISMAV": float(system_id), "SYSID_MYGCS": 255.0, "RC_OVERRIDE_TIME": RC_OVERRIDE_TIMEOUT_S,
         "RCMAP_ROLL": 1.0, "RCMAP_THROTTLE": 3.0, "ARMING_CHECK": 1.0, "BRD_SAFETY_DEFLT": 0.0,
         "EK3_SRC1_POSXY": 6.0,
         "EK3_SRC1_YAW": 6.0, "VISO_TYPE": 1.0}
    for n in range(1, 17):
        p.update({f"RC{n}_MIN": 1100.0, f"RC{n}_TRIM": 1500.0, f"RC{n}_MAX": 1900.0,
                  f"SERVO{n}_MIN": 1100.0, f"SERVO{n}_TRIM": 1500.0, f"SERVO{n}_MAX": 1900.0,
                  f"SERVO{n}_FUNCTION": 0.0})
    p["SERVO1_FUNCTION"], p["SERVO3_FUNCTION"] = float(FUNCTION_STEERING), float(FUNCTION_THROTTLE)
    return p


@dataclass
class FcStats:
    received: int = 0
    sent: int = 0
    dropped_in: int = 0
    dropped_out: int = 0
    bad_data: int = 0
    heartbeats_sent: int = 0
    odometry: int = 0
    odometry_ignored: int = 0
    rc_overrides: int = 0
    rc_override_timeouts: int = 0
    rc_refused: Counter = field(default_factory=Counter)
    commands: Counter = field(default_factory=Counter)
    acks: Counter = field(default_factory=Counter)
    messages: Counter = field(default_factory=Counter)
    streamed: Counter = field(default_factory=Counter)

    def as_dict(self) -> dict[str, Any]:
        return {"received": self.received, "sent": self.sent, "dropped_in": self.dropped_in,
                "dropped_out": self.dropped_out, "bad_data": self.bad_data,
                "heartbeats_sent": self.heartbeats_sent, "odometry": self.odometry,
                "odometry_ignored": self.odometry_ignored, "rc_overrides": self.rc_overrides,
                "rc_override_timeouts": self.rc_override_timeouts, "rc_refused": dict(self.rc_refused),
                "commands": dict(sorted(self.commands.items())), "acks": dict(sorted(self.acks.items())),
                "messages": dict(sorted(self.messages.items())), "streamed": dict(sorted(self.streamed.items()))}


class FlightControllerEmulator:
    """One emulated autopilot (system ``system_id``, component 1); module text."""

    def __init__(self, url: str = "udpin://127.0.0.1:0", *, system_id: int = 1,
                 key: Optional[bytes] = None, mode: int = MODE_MANUAL, armed: bool = False,
                 profile: str = "ardupilot", params: Optional[dict[str, float]] = None,
                 rc_override_timeout_s: float = RC_OVERRIDE_TIMEOUT_S, arming_checks: bool = True,
                 drop: Optional[Callable[[str, float], bool]] = None,
                 delay: Optional[Callable[[str, float], float]] = None,
                 keep_messages: bool = False) -> None:
        if profile not in ("ardupilot", "px4"):
            raise ValueError(f"unknown autopilot profile {profile!r} (ardupilot, px4)")
        self.profile = profile
        self.system_id = int(system_id)
        self.params = default_params(self.system_id)
        self.params["RC_OVERRIDE_TIME"] = float(rc_override_timeout_s)
        self.params["ARMING_CHECK"] = 1.0 if arming_checks else 0.0
        self.params.update(params or {})
        self.px4_mode: Optional[tuple[int, int]] = None
        if profile == "px4":
            self.px4_mode = PX4_MANUAL if mode == MODE_MANUAL else PX4_HOLD
        elif mode not in ROVER_MODES:
            raise ValueError(f"unknown Rover mode {mode}")
        self.mode = int(mode)
        self.link = parse_link_url(url)
        self.conn = self.link.open(source_system=self.system_id, source_component=COMP_AUTOPILOT)
        self.conn.first_byte = False
        self.conn.mav.robust_parsing = True
        self.policy: Optional[SigningPolicy] = None
        if key is not None:
            self._install_key(bytes(key))
        self.armed = bool(armed)
        self.drop = drop
        self.delay = delay
        self._in, self._out = DelayLine(), DelayLine()
        self.keep_messages = keep_messages
        self.got: list[Any] = []
        self.stats = FcStats()
        self.now = 0.0
        self.t_boot: Optional[float] = None
        self.rates_hz = dict(DEFAULT_RATES_HZ)
        self._deadlines: dict[str, float] = {}
        self.last_odometry: Any = None
        self.last_odometry_t: Optional[float] = None
        self.first_odometry_t: Optional[float] = None
        self.origin: Optional[tuple[int, int, int]] = None  # lat, lon degE7, alt mm MSL
        self.home: Optional[tuple[float, float]] = None  # north, east m of the EKF origin
        self.rc_overrides: dict[int, tuple[int, float]] = {}  # channel -> (us, time set)
        self._setpoint_times: list[float] = []
        self.events: list[tuple[float, str]] = []
        self._closed = False

    # ------------------------------------------------------------ properties
    @property
    def port(self) -> int:
        """The local UDP port (what the companion's ``links.fc = udpout:`` targets)."""
        return int(self.conn.port.getsockname()[1])

    @property
    def mode_name(self) -> str:
        if self.profile == "px4":
            return PX4_MODES.get(self.px4_mode, str(self.px4_mode))
        return ROVER_MODES.get(self.mode, str(self.mode))

    @property
    def rc_override_active(self) -> bool:
        return bool(self.rc_overrides)

    def _p(self, name: str) -> float:
        return float(self.params.get(name, 0.0))

    def rc_input(self, ch: int) -> Optional[int]:
        """The RC input of channel ``ch`` (us): its override, or None (no radio in the loop)."""
        ov = self.rc_overrides.get(ch)
        return None if ov is None else ov[0]

    def nav_fresh(self) -> bool:
        return self.last_odometry_t is not None and self.now - self.last_odometry_t <= ODOMETRY_TIMEOUT_S

    def _norm(self, prefix: str, us: float) -> float:
        lo, trim, hi = self._p(prefix + "_MIN"), self._p(prefix + "_TRIM"), self._p(prefix + "_MAX")
        span = (hi - trim) if us >= trim else (trim - lo)
        return max(-1.0, min(1.0, (us - trim) / span)) if span > 0 else 0.0

    def _scale(self, servo: int, v: float) -> int:
        lo, trim, hi = (self._p(f"SERVO{servo}_{k}") for k in ("MIN", "TRIM", "MAX"))
        return int(round(trim + v * ((hi - trim) if v >= 0 else (trim - lo))))

    def _drive(self) -> tuple[float, float]:
        """(throttle, steering), -1..1, the mode makes of the RC inputs."""
        rc_drives = (self.px4_mode == PX4_MANUAL) if self.profile == "px4" else self.mode in _RC_DRIVES
        if not rc_drives:
            return 0.0, 0.0
        out = []
        for ch in (int(self._p("RCMAP_THROTTLE")), int(self._p("RCMAP_ROLL"))):
            us = self.rc_input(ch)
            out.append(0.0 if us is None else self._norm(f"RC{ch}", us))
        thr, steer = out
        return (thr if self.armed else 0.0), steer

    def servo_outputs(self) -> list[int]:
        """servo1..servo16 (us), as SERVO_OUTPUT_RAW reports them (0 = no function)."""
        thr, steer = self._drive()
        out = []
        for n in range(1, 17):
            fn = int(self._p(f"SERVO{n}_FUNCTION"))
            out.append(self._scale(n, steer) if fn == FUNCTION_STEERING else
                       self._scale(n, thr) if fn == FUNCTION_THROTTLE else 0)
        return out

    def outputs(self) -> tuple[int | None, int | None]:
        """(throttle us, steering us) on the first servo outputs with those functions."""
        vals = self.servo_outputs()
        fns = [int(self._p(f"SERVO{n}_FUNCTION")) for n in range(1, 17)]
        pick = {fn: vals[i] for i, fn in reversed(list(enumerate(fns)))}
        return pick.get(FUNCTION_THROTTLE), pick.get(FUNCTION_STEERING)

    def odometry_rate_hz(self) -> float:
        if self.first_odometry_t is None or self.last_odometry_t is None or self.stats.odometry < 2:
            return 0.0
        span = self.last_odometry_t - self.first_odometry_t
        return (self.stats.odometry - 1) / span if span > 0 else 0.0

    # ------------------------------------------------------------ I/O
    def _install_key(self, key: bytes) -> None:
        if self.policy is None:
            self.policy = SigningPolicy(key, link_name=f"fc-emulator-{self.system_id}")
            self.policy.attach(self.conn)
        self.policy.key = key
        self.conn.mav.signing.secret_key = key
        self.conn.mav.signing.sign_outgoing = True

    @property
    def signing(self) -> bool:
        return self.policy is not None and self.conn.mav.signing.secret_key is not None

    def _event(self, text: str) -> None:
        self.events.append((self.now, text))

    def send(self, msg: Any) -> bool:
        if self._closed:
            return False
        if self.drop is not None and self.drop("out", self.now):
            self.stats.dropped_out += 1
            return False
        if self.link.scheme == "udpin" and not getattr(self.conn, "clients", None) \
                and getattr(self.conn, "last_address", None) is None:
            return False  # nobody to send to yet (we learn the peer from its first packet)
        self._out.push(self.now, self.delay("out", self.now) if self.delay else 0.0, msg)
        self._flush_out()
        return True

    def _flush_out(self) -> None:
        self.stats.sent += send_due(self._out, self.now, self.conn.mav.send)

    def fileno(self) -> int:
        """Its socket (readable: a datagram waits for :meth:`step`)."""
        return self.conn.fd

    def receive(self, arrived: bool = True) -> list[Any]:
        """What arrived (``arrived`` False: the caller knows nothing did) and what a link delay
        held until now."""
        while arrived and not self._closed:
            try:
                m = self.conn.recv_msg()
            except Exception:
                self.stats.bad_data += 1
                continue
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                self.stats.bad_data += 1
                continue
            if self.drop is not None and self.drop("in", self.now):
                self.stats.dropped_in += 1
                continue
            self._in.push(self.now, self.delay("in", self.now) if self.delay else 0.0, m)
        return list(self._in.pop_due(self.now))

    # ------------------------------------------------------------ the step
    def _due(self, name: str, period: float) -> bool:
        d = self._deadlines.get(name)
        if d is not None and self.now < d - 1e-9:
            return False
        nxt = (self.now if d is None else d) + period
        self._deadlines[name] = nxt if nxt > self.now else self.now + period
        return True

    def step(self, now: float, arrived: bool = True) -> None:
        """Process every waiting message and do what is due at ``now`` (``arrived`` False: the
        caller polled the socket and nothing waits; reading it would find nothing)."""
        self.now = float(now)
        if self.t_boot is None:
            self.t_boot = self.now
        for m in self.receive(arrived):
            self.stats.received += 1
            self.stats.messages[m.get_type()] += 1
            if self.keep_messages:
                self.got.append(m)
            self.handle(m)
        self._expire_overrides()
        if self.profile == "px4" and self.px4_mode == PX4_OFFBOARD and not self._setpoints_flowing(0.5):
            self.px4_mode = PX4_HOLD
            self._event("offboard lost: HOLD")
        if "heartbeat" not in self._deadlines or self.now >= self._deadlines["heartbeat"] - 1e-9:
            # the first heartbeat goes out as soon as there is a peer to send it to
            if self.send(self.heartbeat()):
                self.stats.heartbeats_sent += 1
                self._due("heartbeat", HEARTBEAT_PERIOD_S)
            elif self.drop is not None and "heartbeat" in self._deadlines:
                self._due("heartbeat", HEARTBEAT_PERIOD_S)  # dropped by a fault: the next one on the grid
        if "heartbeat" in self._deadlines:
            for name, hz in self.rates_hz.items():
                if hz > 0 and self._due(name, 1.0 / hz):
                    msg = self.stream_message(name)
                    if msg is not None and self.send(msg):
                        self.stats.streamed[name] += 1
        self._flush_out()  # what a link delay held until now

    def _expire_overrides(self) -> None:
        timeout = self._p("RC_OVERRIDE_TIME")
        if timeout < 0 or not self.rc_overrides:
            return
        stale = [ch for ch, (_us, t) in self.rc_overrides.items() if self.now - t > timeout]
        for ch in stale:
            del self.rc_overrides[ch]
        if stale and not self.rc_overrides:
            self.stats.rc_override_timeouts += 1
            self._event("RC override timed out")

    # ------------------------------------------------------------ messages
    def _boot_ms(self) -> int:
        return max(0, int((self.now - (self.t_boot or self.now)) * 1000)) & 0xFFFFFFFF

    def heartbeat(self) -> Any:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        if self.profile == "px4":
            main, sub = self.px4_mode
            return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_PX4,
                                                     base, (main << 16) | (sub << 24), status, 3)
        if self.mode in _RC_DRIVES:
            base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        else:
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 base, self.mode, status, 3)

    def _pose(self) -> Optional[tuple[float, float, float, float, float, float]]:
        """north, east (m), yaw (rad, NED), north and east velocity (m/s), yaw rate, from external nav."""
        o = self.last_odometry
        if o is None or not self.nav_fresh():
            return None
        q = [float(v) for v in o.q]
        yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        v = float(o.vx) if math.isfinite(o.vx) else 0.0  # body forward
        rate = float(o.yawspeed) if math.isfinite(o.yawspeed) else 0.0
        return float(o.x), float(o.y), yaw, v * math.cos(yaw), v * math.sin(yaw), rate

    def _global(self, north: float, east: float) -> tuple[int, int]:
        assert self.origin is not None
        lat0, lon0 = self.origin[0] / 1e7, self.origin[1] / 1e7
        dlat = north / 6378137.0
        dlon = east / (6378137.0 * math.cos(math.radians(lat0)))
        return int(round((lat0 + math.degrees(dlat)) * 1e7)), int(round((lon0 + math.degrees(dlon)) * 1e7))

    def stream_message(self, name: str) -> Any:
        """The current value of a stream, or None when the autopilot has nothing to say."""
        ms = self._boot_ms()
        pose = self._pose()
        if name == "SYS_STATUS":
            ok, _why = self.prearm()
            health = _SENSORS & ~(0 if ok else mavlink.MAV_SYS_STATUS_PREARM_CHECK)
            if not self.nav_fresh():
                health &= ~mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            return mavlink.MAVLink_sys_status_message(_SENSORS, _SENSORS, health, 100, 12000, -1, -1, 0, 0, 0, 0,
                                                      0, 0)
        if name == "SERVO_OUTPUT_RAW":
            return mavlink.MAVLink_servo_output_raw_message((ms * 1000) & 0xFFFFFFFF, 0, *self.servo_outputs())
        if name == "RC_CHANNELS":
            chans = [self.rc_input(ch) or 0 for ch in range(1, 19)]
            return mavlink.MAVLink_rc_channels_message(ms, 18 if self.rc_overrides else 0, *chans, 255)
        if pose is None:
            return None
        north, east, yaw, vn, ve, rate = pose
        if name == "LOCAL_POSITION_NED":
            return mavlink.MAVLink_local_position_ned_message(ms, north, east, 0.0, vn, ve, 0.0)
        if name == "ATTITUDE":
            return mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, yaw, 0.0, 0.0, rate)
        if name == "VFR_HUD":
            thr, _s = self._drive()
            return mavlink.MAVLink_vfr_hud_message(0.0, math.hypot(vn, ve), int(math.degrees(yaw)) % 360,
                                                   int(round(abs(thr) * 100)), self.origin[2] / 1000 if self.origin else 0.0,
                                                   0.0)
        if self.origin is None:
            return None
        if self.home is None:
            self.home = (north, east)
            self._event("home set")
        if name == "GLOBAL_POSITION_INT":
            lat, lon = self._global(north, east)
            hdg = int(round(math.degrees(yaw) * 100)) % 36000
            return mavlink.MAVLink_global_position_int_message(ms, lat, lon, self.origin[2], 0, int(round(vn * 100)),
                                                               int(round(ve * 100)), 0, hdg)
        if name == "HOME_POSITION":
            return self.home_position()
        return None

    def home_position(self) -> Any:
        if self.home is None or self.origin is None:
            return None
        lat, lon = self._global(*self.home)
        return mavlink.MAVLink_home_position_message(lat, lon, self.origin[2], self.home[0], self.home[1], 0.0,
                                                     [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0)

    def autopilot_version(self) -> Any:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        return mavlink.MAVLink_autopilot_version_message(
            caps, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5741,
            0x5341464554415849 + self.system_id, [0] * 18)

    # ------------------------------------------------------------ handlers
    def _for_us(self, msg: Any) -> bool:
        ts = int(getattr(msg, "target_system", 0))
        tc = int(getattr(msg, "target_component", 0))
        return ts in (0, self.system_id) and tc in (0, COMP_AUTOPILOT)

    def handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if hasattr(msg, "target_system") and not self._for_us(msg):
            return  # ArduPilot's routing: addressed to someone else, not processed here
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg)
        elif mtype == "SET_MODE":
            self._set_mode_message(msg)
        elif mtype == "RC_CHANNELS_OVERRIDE":
            self._rc_override(msg)
        elif mtype == "ODOMETRY":
            self._odometry(msg)
        elif mtype == "SET_GPS_GLOBAL_ORIGIN":
            if self.origin is None:
                self.origin = (int(msg.latitude), int(msg.longitude), int(msg.altitude))
                self._event("EKF origin set")
            self.send(mavlink.MAVLink_gps_global_origin_message(*self.origin, int(getattr(msg, "time_usec", 0))))
        elif mtype in ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"):
            self._setpoint_times = [t for t in self._setpoint_times if self.now - t <= 1.0] + [self.now]
        elif mtype == "SETUP_SIGNING":
            self._setup_signing(msg)
        elif mtype.startswith("PARAM_"):
            self._param(msg)

    def _odometry(self, msg: Any) -> None:
        if int(msg.frame_id) != mavlink.MAV_FRAME_LOCAL_FRD or int(msg.child_frame_id) != mavlink.MAV_FRAME_BODY_FRD:
            self.stats.odometry_ignored += 1
            return
        self.stats.odometry += 1
        self.last_odometry = msg
        self.last_odometry_t = self.now
        if self.first_odometry_t is None:
            self.first_odometry_t = self.now

    def _setup_signing(self, msg: Any) -> None:
        key = bytes(bytearray(msg.secret_key))
        if key == bytes(32):  # MAVLink: an all-zero key turns signing off
            if self.signing:
                self._event("signing disabled")
            self.conn.mav.signing.sign_outgoing = False
            self.conn.mav.signing.secret_key = None
            return
        self._install_key(key)
        self.conn.mav.signing.timestamp = max(int(self.conn.mav.signing.timestamp), int(msg.initial_timestamp))
        self._event("signing key set")

    def _param_value(self, name: str) -> Any:
        names = sorted(self.params)
        return mavlink.MAVLink_param_value_message(name.encode(), float(self.params[name]),
                                                   mavlink.MAV_PARAM_TYPE_REAL32, len(names), names.index(name))

    def _param(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_LIST":
            for name in sorted(self.params):
                self.send(self._param_value(name))
            return
        ident = msg.param_id if isinstance(msg.param_id, str) else bytes(msg.param_id).decode("ascii", "replace")
        ident = ident.rstrip("\x00")
        if mtype == "PARAM_REQUEST_READ":
            names = sorted(self.params)
            if not ident and 0 <= int(msg.param_index) < len(names):
                ident = names[int(msg.param_index)]
            if ident in self.params:
                self.send(self._param_value(ident))
        elif mtype == "PARAM_SET" and ident in self.params and math.isfinite(float(msg.param_value)):
            self.params[ident] = float(msg.param_value)
            self._event(f"{ident} = {float(msg.param_value):g}")
            self.send(self._param_value(ident))

    def _ack(self, msg: Any, result: int) -> None:
        cmd = int(msg.command)
        self.stats.acks[f"{cmd}:{result}"] += 1
        self.send(mavlink.MAVLink_command_ack_message(cmd, int(result), 0, 0, msg.get_srcSystem(),
                                                      msg.get_srcComponent()))

    def prearm(self) -> tuple[bool, str]:
        """The arming checks (``ARMING_CHECK`` != 0): a board safety switch (``BRD_SAFETY_DEFLT`` 1:
        on at boot; nobody presses it here), external navigation and an EKF origin."""
        if self._p("ARMING_CHECK") == 0:
            return True, ""
        if self._p("BRD_SAFETY_DEFLT") == 1:
            return False, "PreArm: Hardware safety switch"
        if not self.nav_fresh():
            return False, "PreArm: no external navigation (ODOMETRY)"
        if self.origin is None:
            return False, "PreArm: EKF origin not set"
        return True, ""

    def _text(self, severity: int, text: str) -> None:
        self.send(mavlink.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))

    def _setpoints_flowing(self, window: float) -> bool:
        recent = [t for t in self._setpoint_times if self.now - t <= window]
        return len(recent) >= max(1, int(2 * window))

    def _set_mode(self, mode: int) -> int:
        """MAV_RESULT of a change to Rover mode ``mode``."""
        if mode not in ROVER_MODES or mode == 16:
            return mavlink.MAV_RESULT_FAILED
        if mode in _NEEDS_POSITION and (self._pose() is None or self.origin is None):
            self._text(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {ROVER_MODES[mode]} failed: requires position")
            return mavlink.MAV_RESULT_FAILED
        if mode != self.mode:
            self.mode = mode
            self._event(f"mode {self.mode_name}")
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_px4_mode(self, main: int, sub: int) -> int:
        want = (main, sub)
        if want not in PX4_MODES:
            return mavlink.MAV_RESULT_DENIED
        if want == PX4_OFFBOARD and not self._setpoints_flowing(1.0):
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if want != self.px4_mode:
            self.px4_mode = want
            self._event(f"mode {self.mode_name}")
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_mode_message(self, msg: Any) -> None:
        if not int(msg.base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return
        cm = int(msg.custom_mode)
        if self.profile == "px4":
            self._set_px4_mode((cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
        else:
            self._set_mode(cm)

    def _command(self, msg: Any) -> None:
        cmd = int(msg.command)
        self.stats.commands[cmd] += 1
        p1, p2, p3 = float(msg.param1), float(msg.param2), float(msg.param3)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 == 1.0:
                ok, why = self.prearm()
                if not ok and p2 != FORCE_DISARM_MAGIC:
                    self._event(why)
                    self._text(mavlink.MAV_SEVERITY_CRITICAL, why)
                    self._ack(msg, mavlink.MAV_RESULT_DENIED if self.profile == "px4" else mavlink.MAV_RESULT_FAILED)
                    return
                if not self.armed:
                    self.armed = True
                    self._event("armed")
                self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
            elif p1 == 0.0:
                if self.armed:
                    self.armed = False
                    self._event("disarmed")
                self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
            else:
                self._ack(msg, mavlink.MAV_RESULT_FAILED)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p1) and int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) or not math.isfinite(p2):
                self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)
                return
            if self.profile == "px4":
                self._ack(msg, self._set_px4_mode(int(p2), int(p3) if math.isfinite(p3) else 0))
            else:
                self._ack(msg, self._set_mode(int(p2)))
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self._request_message(msg, int(p1) if math.isfinite(p1) else -1)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
            self.send(self.autopilot_version())
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            home = self.home_position()
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED if home is not None else mavlink.MAV_RESULT_FAILED)
            if home is not None:
                self.send(home)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._message_interval(msg, p1, p2)
        else:
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)

    def _stream_name(self, msg_id: int) -> Optional[str]:
        cls = mavlink.mavlink_map.get(msg_id)
        name = cls.msgname if cls is not None else None
        return name if name in DEFAULT_RATES_HZ else None

    def _request_message(self, msg: Any, msg_id: int) -> None:
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            out = self.autopilot_version()
        elif msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            out = self.heartbeat()
        elif self._stream_name(msg_id):
            out = self.stream_message(self._stream_name(msg_id))
        else:
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)
            return
        self._ack(msg, mavlink.MAV_RESULT_ACCEPTED if out is not None else mavlink.MAV_RESULT_FAILED)
        if out is not None:
            self.send(out)

    def _message_interval(self, msg: Any, p1: float, p2: float) -> None:
        name = self._stream_name(int(p1)) if math.isfinite(p1) else None
        if name is None or not math.isfinite(p2):
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED if name is None else mavlink.MAV_RESULT_FAILED)
            return
        if p2 < 0:
            self.rates_hz[name] = 0.0  # -1: off
        elif p2 == 0:
            self.rates_hz[name] = DEFAULT_RATES_HZ[name]
        else:
            self.rates_hz[name] = min(50.0, 1e6 / p2)
        self._deadlines.pop(name, None)
        self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)

    def _rc_override(self, msg: Any) -> None:
        if self.profile == "ardupilot" and msg.get_srcSystem() != int(self._p("SYSID_MYGCS")):
            self.stats.rc_refused["sysid"] += 1  # "Only accept control from our gcs": dropped silently
            return
        if self._p("RC_OVERRIDE_TIME") == 0:
            self.stats.rc_refused["disabled"] += 1
            return
        self.stats.rc_overrides += 1
        for ch in range(1, 19):
            v = getattr(msg, f"chan{ch}_raw", None)
            if v is None:
                continue
            v = int(v)
            if ch <= 8:
                # chan1..8: 0 = release, UINT16_MAX = ignore (no change)
                if v == UINT16_MAX:
                    continue
                if v == 0:
                    self.rc_overrides.pop(ch, None)
                    continue
            else:
                # chan9..18: 0 or UINT16_MAX = ignore, UINT16_MAX - 1 = release
                if v in (0, UINT16_MAX):
                    continue
                if v == UINT16_MAX - 1:
                    self.rc_overrides.pop(ch, None)
                    continue
            self.rc_overrides[ch] = (v, self.now)

    # ------------------------------------------------------------ life cycle
    def summary(self) -> dict[str, Any]:
        d = self.stats.as_dict()
        d.update({"delayed_in": self._in.delayed, "delayed_out": self._out.delayed, "profile": self.profile,
                  "armed": self.armed, "mode": self.mode_name, "odometry_hz": round(self.odometry_rate_hz(), 2),
                  "signing_rejected": self.policy.stats.total_rejected if self.policy else 0})
        return d

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.conn.close()
        except Exception:
            pass

    def __enter__(self) -> "FlightControllerEmulator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["FlightControllerEmulator", "FcStats", "ROVER_MODES", "PX4_MODES", "MODE_MANUAL", "MODE_HOLD",
           "MODE_GUIDED", "HEARTBEAT_PERIOD_S", "RC_OVERRIDE_TIMEOUT_S", "DEFAULT_RATES_HZ", "default_params"]
