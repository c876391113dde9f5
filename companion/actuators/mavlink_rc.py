"""MAVLink RC_CHANNELS_OVERRIDE backend: throttle and steering as RC input of the autopilot.

URL: ``mavlink-rc:?throttle=3&rudder=1&rudder_sign=-1&servo_throttle=3&servo_rudder=1``
(every option has a default; ``mavlink-rc:`` alone is valid; parsed and checked
by :mod:`safetaxi.wire.actuator_url`). The connection object is not in the
URL: the companion passes its FC link, ``open_actuators(url, connection=fc_conn,
target_system=<the aircraft's system id>, clock=...)``; messages leave with the
connection's own source ids (the companion's: the aircraft's system, component 191)
and go to the autopilot, component 1 of the same system.

ArduPilot Rover, as its documentation has it, and what the defaults follow:

* RC overrides are taken only from the system id in ``SYSID_MYGCS``
  (``MAV_GCS_SYSID`` from 4.6), default 255: set it to the aircraft's own
  system id (the companion is the vehicle's "GCS" for RC); any other sender is
  dropped silently, without an ACK;
* each overridden channel falls back to the radio ``RC_OVERRIDE_TIME`` (3 s)
  after its last override: the companion sends at its control rate (10 Hz);
* the channels are RC inputs: steering on ``RCMAP_ROLL`` (1), throttle on
  ``RCMAP_THROTTLE`` (3), scaled by ``RCn_MIN`` / ``RCn_TRIM`` / ``RCn_MAX``
  (defaults 1100 / 1500 / 1900 us). Rover's throttle is centred: trim = stop,
  above = forward, so throttle 0..1 -> 1500..1900 us, and rudder -1..1 ->
  1100..1900 us around 1500; an override on any other channel steers nothing;
* in MANUAL (mode 0), armed, the outputs follow: steering on the servo output
  with ``SERVOn_FUNCTION`` = 26 (GroundSteering, SERVO1 by default), throttle
  on function 70 (Throttle, SERVO3). Disarmed, in HOLD or without the override,
  they sit at trim.

``rudder_sign`` defaults to -1: an RC steering input follows the stick
convention (stick right = high PWM = steer right), so positive phi (left) ->
pulse < 1500.

Read-back (the refusal check): the autopilot reports its outputs in
SERVO_OUTPUT_RAW (the companion asks for 10 Hz). A read-back *confirms* the
override when, on both channels, its output equals a command sent in the last
:data:`CONFIRM_WINDOW_S` to within :data:`TOLERANCE_US`, or lies on the same
side of trim (an output slew-rate limit is still following). With no
confirmation for :data:`REFUSED_AFTER_S`, every command but the safe one raises
:class:`ActuatorError` ("overrides refused"): the runtime fails safe within
``CONFIRM_WINDOW_S + REFUSED_AFTER_S`` = 1 s of the first refused command. A
refused *stop* cannot be helped by the companion either: it keeps sending it,
and the autopilot's own failsafes (RC, GCS) are its backstop.

Special values (MAVLink RC_CHANNELS_OVERRIDE): chan1..chan8 ``UINT16_MAX`` =
ignore, ``0`` = release; chan9..chan18 ``0`` / ``UINT16_MAX`` = ignore,
``UINT16_MAX - 1`` = release. Channels not mapped are sent as "ignore".
:meth:`release` hands the mapped channels back to the radio; :meth:`close`
sends ``send_safe()`` then :meth:`release` when ``release_on_close``.
"""
from __future__ import annotations

import collections
from typing import Any

from companion.actuators.base import ActuatorBus, ActuatorError
from safetaxi.wire.actuator_url import (RC_CHANNELS, RC_MAX_US, RC_TRIM_US, MavlinkRcUrl, RcMapping,
                                        parse_actuator_url)

__all__ = ["MavlinkRcActuators", "UINT16_MAX", "IGNORE_1_8", "RELEASE_1_8", "IGNORE_9_18", "RELEASE_9_18",
           "NUM_CHANNELS", "TOLERANCE_US", "CONFIRM_WINDOW_S", "REFUSED_AFTER_S"]

UINT16_MAX = 0xFFFF
IGNORE_1_8 = UINT16_MAX
RELEASE_1_8 = 0
IGNORE_9_18 = 0
RELEASE_9_18 = UINT16_MAX - 1
NUM_CHANNELS = RC_CHANNELS
TOLERANCE_US = 30
CONFIRM_WINDOW_S = 0.25
REFUSED_AFTER_S = 0.75
AUTOPILOT_COMPONENT = 1


def _ignore(ch: int) -> int:
    return IGNORE_1_8 if ch <= 8 else IGNORE_9_18


def _release(ch: int) -> int:
    return RELEASE_1_8 if ch <= 8 else RELEASE_9_18


def _agrees(out: int, cmd: int) -> bool:
    if abs(out - cmd) <= TOLERANCE_US:
        return True
    return abs(cmd - RC_TRIM_US) > TOLERANCE_US and (out - RC_TRIM_US) * (cmd - RC_TRIM_US) > 0 \
        and abs(out - RC_TRIM_US) > TOLERANCE_US


class MavlinkRcActuators(ActuatorBus):
    """Throttle/steering as RC_CHANNELS_OVERRIDE to (``target_system``, 1), checked by read-back."""

    scheme = "mavlink-rc"

    def __init__(self, connection: Any, target_system: int, *, mapping: RcMapping = RcMapping(),
                 clock: Any = None, release_on_close: bool = True) -> None:
        super().__init__()
        if connection is None or not hasattr(getattr(connection, "mav", None), "rc_channels_override_send"):
            raise ValueError("MavlinkRcActuators needs a pymavlink connection "
                             "(an object with .mav.rc_channels_override_send)")
        if not 1 <= int(target_system) <= 255:
            raise ValueError(f"target system {target_system} outside 1..255")
        self.conn = connection
        self.target_system = int(target_system)
        self.mapping = mapping
        self.clock = clock
        self.release_on_close = bool(release_on_close)
        self.last_channels: tuple[int, ...] = ()
        #: (time, throttle us, steering us) of the commands of the last CONFIRM_WINDOW_S
        self._sent: collections.deque[tuple[float, int, int]] = collections.deque()
        self._confirmed_at: float | None = None
        self._first_at: float | None = None
        self.readbacks = 0
        self.confirmations = 0
        self.refusals = 0

    @classmethod
    def from_url(cls, url: "str | MavlinkRcUrl", *, connection: Any = None, target_system: int | None = None,
                 **kw: Any) -> "MavlinkRcActuators":
        o = parse_actuator_url(url) if isinstance(url, str) else url
        if not isinstance(o, MavlinkRcUrl):
            raise ValueError(f"actuator URL {str(url)!r}: not a mavlink-rc: URL")
        if connection is None or target_system is None:
            raise ValueError(f"actuator URL {o.url!r}: mavlink-rc needs connection=<FC link> and target_system")
        return cls(connection, target_system, mapping=o.mapping, **kw)

    def pulses(self, throttle: float, rudder: float) -> tuple[int, int]:
        """(throttle us, steering us) of a clamped command (module text)."""
        span = RC_MAX_US - RC_TRIM_US
        return (int(round(RC_TRIM_US + span * throttle)),
                int(round(RC_TRIM_US + span * self.mapping.rudder_sign * rudder)))

    def channels(self, throttle: float, rudder: float) -> tuple[int, ...]:
        """The 18 chanN_raw values for a (clamped) command."""
        vals = [_ignore(ch) for ch in range(1, NUM_CHANNELS + 1)]
        thr, rud = self.pulses(throttle, rudder)
        vals[self.mapping.throttle - 1] = thr
        vals[self.mapping.rudder - 1] = rud
        return tuple(vals)

    def _now(self) -> float | None:
        if self.clock is None or not getattr(self.clock, "started", True):
            return None  # no time yet (lockstep before the first TICK): nothing to check against
        return float(self.clock.now())

    def _emit(self, vals: tuple[int, ...]) -> None:
        try:
            self.conn.mav.rc_channels_override_send(self.target_system, AUTOPILOT_COMPONENT, *vals)
        except OSError as e:
            raise ActuatorError(f"RC_CHANNELS_OVERRIDE send failed: {e}") from e
        self.last_channels = vals

    def _send(self, throttle: float, rudder: float) -> None:
        vals = self.channels(throttle, rudder)
        self._emit(vals)
        now = self._now()
        if now is None:
            return
        self._sent.append((now, vals[self.mapping.throttle - 1], vals[self.mapping.rudder - 1]))
        while self._sent and self._sent[0][0] < now - CONFIRM_WINDOW_S:
            self._sent.popleft()
        if self._first_at is None:
            self._first_at = now
        if (throttle, rudder) != (0.0, 0.0) and self.refused(now):
            self.refusals += 1
            raise ActuatorError(f"the autopilot refuses the RC override: no effect on its servo outputs "
                                f"(SERVO_OUTPUT_RAW) for {now - (self._confirmed_at or self._first_at):.2f} s")

    def refused(self, now: float) -> bool:
        """No read-back has confirmed the override for ``REFUSED_AFTER_S``."""
        since = self._confirmed_at if self._confirmed_at is not None else self._first_at
        return since is not None and now - since > REFUSED_AFTER_S

    def on_servo_output(self, msg: Any, now: float) -> bool:
        """Feed the autopilot's SERVO_OUTPUT_RAW; True if it confirms a recent command."""
        self.readbacks += 1
        try:
            thr = int(getattr(msg, f"servo{self.mapping.servo_throttle}_raw"))
            rud = int(getattr(msg, f"servo{self.mapping.servo_rudder}_raw"))
        except (AttributeError, TypeError, ValueError):
            return False
        if any(_agrees(thr, t) and _agrees(rud, r) for _t, t, r in self._sent):
            self._confirmed_at = now
            self.confirmations += 1
            return True
        return False

    def release(self) -> None:
        """Hand every mapped channel back to the RC radio."""
        vals = [_ignore(ch) for ch in range(1, NUM_CHANNELS + 1)]
        for ch in (self.mapping.throttle, self.mapping.rudder):
            vals[ch - 1] = _release(ch)
        self._emit(tuple(vals))

    def close(self) -> None:
        if self.closed:
            return
        if self.release_on_close:
            try:
                self.send_safe()
                self.release()
            except (ActuatorError, OSError):
                pass
        super().close()
