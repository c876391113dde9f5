"""Emulation of the aircraft's flight controller as a MAVLink autopilot peer.

A ground rover running ArduPilot, as far as a companion computer or a ground
station can tell over MAVLink 2:

* ``HEARTBEAT`` at 1 Hz **in the injected time** (``MAV_TYPE_GROUND_ROVER``,
  ``MAV_AUTOPILOT_ARDUPILOTMEGA``, ``base_mode`` = custom-mode-enabled
  [+ safety-armed], ``custom_mode`` = the Rover mode number, ``system_status``
  STANDBY when disarmed, ACTIVE when armed);
* commands (``COMMAND_LONG`` / ``COMMAND_INT``) answered by ``COMMAND_ACK``
  to the sender: ``COMPONENT_ARM_DISARM`` (param1 1 arm / 0 disarm; arming
  refused with ``TEMPORARILY_REJECTED`` while a pre-arm check fails when
  ``require_odometry`` is set), ``DO_SET_MODE`` (param2 = Rover mode; unknown
  modes ``DENIED``), ``REQUEST_MESSAGE`` / ``REQUEST_AUTOPILOT_CAPABILITIES``
  (``AUTOPILOT_VERSION``), ``SET_MESSAGE_INTERVAL`` (accepted); anything
  else ``UNSUPPORTED``. ``SET_MODE`` (the message) changes the mode too;
* ``RC_CHANNELS_OVERRIDE`` for this system: channels taken (0 / UINT16_MAX =
  "no change" / "release" as in the MAVLink spec), active until
  ``rc_override_timeout_s`` (ArduPilot's ``RC_OVERRIDE_TIME``, 3 s) passes
  without a new one; the overridden throttle / steering are
  :meth:`FlightControllerEmulator.rc_output`;
* ``ODOMETRY`` accepted and counted (last one kept, rate over the run);
* MAVLink 2 signing with the aircraft's key (``key``): outgoing packets
  signed, unsigned / wrongly signed / replayed packets rejected and counted
  (:class:`safetaxi.wire.mavlink.signing.SigningPolicy`). ``key=None`` is an FC
  whose signing is not set up (everything unsigned, accepted), which is what
  a stock ground station such as MAVSDK talks to.

Time: the emulator never reads a clock; :meth:`step` takes ``now`` (seconds,
the harness's simulation time in lockstep, ``time.monotonic()`` in real-time
tests) and does everything due then (drain input, heartbeat, override
timeout). Faults: ``drop(direction, now)`` -> True drops a packet
(``direction`` "in" / "out"), the harness's link-loss and cut faults;
``delay(direction, now)`` -> seconds to hold a packet (incoming: before it
is handled; outgoing: before it is written), in order
(:class:`hil.emulators.delay_line.DelayLine`), the link-delay fault.

The link is a pymavlink connection from a link URL
(:mod:`safetaxi.wire.mavlink.url`): ``udpin://127.0.0.1:0`` (the companion's
``links.fc = udpout:...`` sends to :attr:`port`) or ``udpout://HOST:PORT``
(towards a ground station listening there).
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from safetaxi.wire.mavlink.dialect import COMP_AUTOPILOT, mavlink
from safetaxi.wire.mavlink.signing import SigningPolicy
from safetaxi.wire.mavlink.url import parse_link_url

from .delay_line import DelayLine, send_due

#: ArduPilot Rover flight modes (``custom_mode``).
ROVER_MODES = {0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW",
               7: "SIMPLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL", 15: "GUIDED", 16: "INITIALISING"}
MODE_MANUAL, MODE_HOLD, MODE_GUIDED = 0, 4, 15
HEARTBEAT_PERIOD_S = 1.0
RC_OVERRIDE_TIMEOUT_S = 3.0
UINT16_MAX = 65535
THROTTLE_CH, STEERING_CH = 3, 1  # ArduPilot Rover default RCMAP: ch1 steering, ch3 throttle
FIRMWARE_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255  # "4.5.7 official"


@dataclass
class FcStats:
    received: int = 0
    sent: int = 0
    dropped_in: int = 0
    dropped_out: int = 0
    bad_data: int = 0
    heartbeats_sent: int = 0
    odometry: int = 0
    rc_overrides: int = 0
    rc_override_timeouts: int = 0
    commands: Counter = field(default_factory=Counter)
    acks: Counter = field(default_factory=Counter)
    messages: Counter = field(default_factory=Counter)

    def as_dict(self) -> dict[str, Any]:
        return {"received": self.received, "sent": self.sent, "dropped_in": self.dropped_in,
                "dropped_out": self.dropped_out, "bad_data": self.bad_data,
                "heartbeats_sent": self.heartbeats_sent, "odometry": self.odometry,
                "rc_overrides": self.rc_overrides, "rc_override_timeouts": self.rc_override_timeouts,
                "commands": dict(sorted(self.commands.items())), "acks": dict(sorted(self.acks.items())),
                "messages": dict(sorted(self.messages.items()))}


class FlightControllerEmulator:
    """One emulated autopilot (system ``system_id``, component 1)."""

    def __init__(self, url: str = "udpin://127.0.0.1:0", *, system_id: int = 1,
                 key: Optional[bytes] = None, mode: int = MODE_MANUAL, armed: bool = False,
                 rc_override_timeout_s: float = RC_OVERRIDE_TIMEOUT_S,
                 require_odometry: bool = False, odometry_timeout_s: float = 0.5,
                 drop: Optional[Callable[[str, float], bool]] = None,
                 delay: Optional[Callable[[str, float], float]] = None,
                 keep_messages: bool = False) -> None:
        if mode not in ROVER_MODES:
            raise ValueError(f"unknown Rover mode {mode}")
        self.system_id = int(system_id)
        self.link = parse_link_url(url)
        self.conn = self.link.open(source_system=self.system_id, source_component=COMP_AUTOPILOT)
        self.conn.first_byte = False
        self.conn.mav.robust_parsing = True
        self.policy: Optional[SigningPolicy] = None
        if key is not None:
            self.policy = SigningPolicy(bytes(key), link_name=f"fc-emulator-{system_id}")
            self.policy.attach(self.conn)
        self.mode = int(mode)
        self.armed = bool(armed)
        self.rc_override_timeout_s = float(rc_override_timeout_s)
        self.require_odometry = bool(require_odometry)
        self.odometry_timeout_s = float(odometry_timeout_s)
        self.drop = drop
        self.delay = delay
        self._in, self._out = DelayLine(), DelayLine()
        self.keep_messages = keep_messages
        self.got: list[Any] = []
        self.stats = FcStats()
        self.now = 0.0
        self.t_boot: Optional[float] = None
        self._next_heartbeat: Optional[float] = None
        self.last_odometry: Any = None
        self.last_odometry_t: Optional[float] = None
        self.first_odometry_t: Optional[float] = None
        self.rc_channels: dict[int, int] = {}
        self.rc_override_t: Optional[float] = None
        self.events: list[tuple[float, str]] = []
        self._closed = False

    # ------------------------------------------------------------ properties
    @property
    def port(self) -> int:
        """The local UDP port (what the companion's ``links.fc = udpout:`` targets)."""
        return int(self.conn.port.getsockname()[1])

    @property
    def mode_name(self) -> str:
        return ROVER_MODES.get(self.mode, str(self.mode))

    @property
    def rc_override_active(self) -> bool:
        return bool(self.rc_channels) and self.rc_override_t is not None

    def rc_output(self) -> tuple[int | None, int | None]:
        """(throttle_us, steering_us) from an active RC override, else (None, None)."""
        if not self.rc_override_active:
            return None, None
        return self.rc_channels.get(THROTTLE_CH), self.rc_channels.get(STEERING_CH)

    def odometry_rate_hz(self) -> float:
        if self.first_odometry_t is None or self.last_odometry_t is None or self.stats.odometry < 2:
            return 0.0
        span = self.last_odometry_t - self.first_odometry_t
        return (self.stats.odometry - 1) / span if span > 0 else 0.0

    # ------------------------------------------------------------ I/O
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

    def receive(self) -> list[Any]:
        out = []
        while not self._closed:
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
        out.extend(self._in.pop_due(self.now))
        return out

    # ------------------------------------------------------------ the step
    def step(self, now: float) -> None:
        """Process every waiting message and do what is due at ``now``."""
        self.now = float(now)
        if self.t_boot is None:
            self.t_boot = self.now
        for m in self.receive():
            self.stats.received += 1
            self.stats.messages[m.get_type()] += 1
            if self.keep_messages:
                self.got.append(m)
            self.handle(m)
        if self.rc_override_active and self.now - self.rc_override_t > self.rc_override_timeout_s:
            self.rc_channels.clear()
            self.rc_override_t = None
            self.stats.rc_override_timeouts += 1
            self._event("RC override timed out")
        if self._next_heartbeat is None or self.now >= self._next_heartbeat - 1e-9:
            # the first heartbeat goes out as soon as there is a peer to send it to
            if self.send(self.heartbeat()):
                self.stats.heartbeats_sent += 1
                self._next_heartbeat = (self.now if self._next_heartbeat is None else self._next_heartbeat) \
                    + HEARTBEAT_PERIOD_S
                if self._next_heartbeat <= self.now:  # after a stall: back on the grid, no burst
                    self._next_heartbeat = self.now + HEARTBEAT_PERIOD_S
            elif self.drop is not None and self._next_heartbeat is not None:
                self._next_heartbeat += HEARTBEAT_PERIOD_S  # dropped by a fault: the next one on the grid
        self._flush_out()  # what a link delay held until now

    def heartbeat(self) -> Any:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode != MODE_MANUAL:
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER,
                                                 mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                                 self.mode, status, 3)

    # ------------------------------------------------------------ handlers
    def _for_us(self, msg: Any) -> bool:
        ts = int(getattr(msg, "target_system", 0))
        tc = int(getattr(msg, "target_component", 0))
        return ts in (0, self.system_id) and tc in (0, COMP_AUTOPILOT)

    def handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_us(msg):
                self._command(msg)
        elif mtype == "SET_MODE":
            if int(msg.target_system) == self.system_id:
                self._set_mode(int(msg.custom_mode))
        elif mtype == "RC_CHANNELS_OVERRIDE":
            if self._for_us(msg):
                self._rc_override(msg)
        elif mtype == "ODOMETRY":
            self.stats.odometry += 1
            self.last_odometry = msg
            self.last_odometry_t = self.now
            if self.first_odometry_t is None:
                self.first_odometry_t = self.now

    def _ack(self, msg: Any, result: int) -> None:
        cmd = int(msg.command)
        self.stats.acks[f"{cmd}:{result}"] += 1
        self.send(mavlink.MAVLink_command_ack_message(cmd, int(result), 0, 0, msg.get_srcSystem(),
                                                      msg.get_srcComponent()))

    def _prearm_ok(self) -> tuple[bool, str]:
        if self.require_odometry:
            if self.last_odometry_t is None or self.now - self.last_odometry_t > self.odometry_timeout_s:
                return False, "PreArm: no external navigation (ODOMETRY)"
        return True, ""

    def _set_mode(self, mode: int) -> bool:
        if mode not in ROVER_MODES or mode == 16:
            return False
        if mode != self.mode:
            self.mode = mode
            self._event(f"mode {self.mode_name}")
        return True

    def _command(self, msg: Any) -> None:
        cmd = int(msg.command)
        self.stats.commands[cmd] += 1
        p1, p2 = float(msg.param1), float(msg.param2)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 == 1.0:
                ok, why = self._prearm_ok()
                if not ok and p2 != 21196.0:
                    self._event(why)
                    self.send(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_CRITICAL,
                                                                 why.encode()[:50], 0, 0))
                    self._ack(msg, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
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
                self._ack(msg, mavlink.MAV_RESULT_DENIED)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not (int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) or not math.isfinite(p2):
                self._ack(msg, mavlink.MAV_RESULT_DENIED)
                return
            ok = self._set_mode(int(p2))
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED)
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            want = int(p1)
            if want == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
                self.send(self.autopilot_version())
            elif want == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
                self.send(self.heartbeat())
            else:
                self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
            self.send(self.autopilot_version())
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
        else:
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)

    def autopilot_version(self) -> Any:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        return mavlink.MAVLink_autopilot_version_message(
            caps, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5741,
            0x5341464554415849 + self.system_id, [0] * 18)

    def _rc_override(self, msg: Any) -> None:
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
                    self.rc_channels.pop(ch, None)
                    continue
            else:
                # chan9..18: 0 or UINT16_MAX = ignore, UINT16_MAX - 1 = release
                if v in (0, UINT16_MAX):
                    continue
                if v == UINT16_MAX - 1:
                    self.rc_channels.pop(ch, None)
                    continue
            self.rc_channels[ch] = v
        self.rc_override_t = self.now if self.rc_channels else None

    # ------------------------------------------------------------ life cycle
    def summary(self) -> dict[str, Any]:
        d = self.stats.as_dict()
        d.update({"delayed_in": self._in.delayed, "delayed_out": self._out.delayed,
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


__all__ = ["FlightControllerEmulator", "FcStats", "ROVER_MODES", "MODE_MANUAL", "MODE_HOLD",
           "MODE_GUIDED", "HEARTBEAT_PERIOD_S", "RC_OVERRIDE_TIMEOUT_S"]
