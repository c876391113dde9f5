"""MAVLink RC_CHANNELS_OVERRIDE backend: commands through the flight controller link.

URL: ``mavlink-rc:?sysid=1&compid=1&throttle=3&rudder=4&aileron=1&elevator=2&rudder_sign=-1``
(every option has a default; ``mavlink-rc:`` alone is valid; parsed and checked by
:mod:`safetaxi.wire.actuator_url`). The connection
object is not in the URL: pass the FC link, ``open_actuators(url,
connection=fc_conn)``; anything with ``.mav.rc_channels_override_send(...)``
(a pymavlink ``mavfile``) works. Messages leave with the connection's own
source system/component (the companion's).

Channel mapping (1-based RC channels; default = ArduPilot's default RCMAP for
Plane: ch1 roll/aileron, ch2 pitch/elevator, ch3 throttle, ch4 yaw/rudder;
ArduPilot Rover steers on ch1, so set ``rudder=1`` there)::

    throttle  ch3  1000 + 1000 * throttle us
    rudder    ch4  1500 + 500 * rudder_sign * rudder us
    aileron   ch1  1500 (neutral)
    elevator  ch2  1500 (neutral)
    others         "ignore" (see below)

``rudder_sign`` defaults to -1: RC inputs follow the stick convention (yaw
stick right = high PWM = yaw right), so positive phi (left) -> pulse < 1500.
This is the opposite of the PPM converter, which drives the Night Vapor's
rudder servo directly (> 1500 us = left). Set ``rudder_sign=1`` for an FC whose
RC4 is configured reversed.

Special values (MAVLink RC_CHANNELS_OVERRIDE semantics):

* chan1..chan8: ``UINT16_MAX`` (65535) = ignore this field (keep what the FC
  had), ``0`` = release the channel back to the RC radio;
* chan9..chan18: ``0`` or ``UINT16_MAX`` = ignore, ``UINT16_MAX - 1`` = release.

Channels not mapped are sent as "ignore". :meth:`release` sends "release" on
every mapped channel (the pilot's radio takes over); :meth:`close` sends
``send_safe()`` then :meth:`release` when ``release_on_close`` (default True;
the link object itself belongs to the caller and is not closed).

ArduPilot accepts RC overrides only from the GCS system id set in its
SYSID_MYGCS parameter, and drops them after RC_OVERRIDE_TIME (default 3 s)
without a new one: send at >= 2 Hz.
"""
from __future__ import annotations

from typing import Any

from companion.actuators.base import ActuatorBus, ActuatorError
from safetaxi.wire.actuator_url import RC_CHANNELS, MavlinkRcUrl, RcMapping, parse_actuator_url
from safetaxi.wire.ppm import axis_to_us, throttle_to_us

__all__ = ["MavlinkRcActuators", "UINT16_MAX", "IGNORE_1_8", "RELEASE_1_8",
           "IGNORE_9_18", "RELEASE_9_18", "NUM_CHANNELS"]

UINT16_MAX = 0xFFFF
IGNORE_1_8 = UINT16_MAX
RELEASE_1_8 = 0
IGNORE_9_18 = 0
RELEASE_9_18 = UINT16_MAX - 1
NUM_CHANNELS = RC_CHANNELS
NEUTRAL_US = 1500


def _ignore(ch: int) -> int:
    return IGNORE_1_8 if ch <= 8 else IGNORE_9_18


def _release(ch: int) -> int:
    return RELEASE_1_8 if ch <= 8 else RELEASE_9_18


class MavlinkRcActuators(ActuatorBus):
    """Throttle/rudder as RC_CHANNELS_OVERRIDE to ``target_system``/``target_component``."""

    scheme = "mavlink-rc"

    def __init__(
        self,
        connection: Any,
        target_system: int = 1,
        target_component: int = 1,
        *,
        throttle_channel: int = 3,
        rudder_channel: int = 4,
        aileron_channel: int = 1,
        elevator_channel: int = 2,
        rudder_sign: int = -1,
        release_on_close: bool = True,
    ) -> None:
        super().__init__()
        if connection is None or not hasattr(getattr(connection, "mav", None),
                                             "rc_channels_override_send"):
            raise ValueError("MavlinkRcActuators needs a pymavlink connection "
                             "(an object with .mav.rc_channels_override_send)")
        m = RcMapping(target_system, target_component, throttle_channel, rudder_channel, aileron_channel,
                      elevator_channel, rudder_sign)
        self.conn = connection
        self.target_system = int(m.target_system)
        self.target_component = int(m.target_component)
        self.channels_map = {k: int(v) for k, v in m.channels().items() if v}
        self.rudder_sign = int(m.rudder_sign)
        self.release_on_close = bool(release_on_close)
        self.last_channels: tuple[int, ...] = ()

    @classmethod
    def from_url(cls, url: "str | MavlinkRcUrl", *, connection: Any = None, **kw: Any) -> "MavlinkRcActuators":
        o = parse_actuator_url(url) if isinstance(url, str) else url
        if not isinstance(o, MavlinkRcUrl):
            raise ValueError(f"actuator URL {str(url)!r}: not a mavlink-rc: URL")
        if connection is None:
            raise ValueError(f"actuator URL {o.url!r}: mavlink-rc needs connection=<FC link>")
        m = o.mapping
        return cls(connection, m.target_system, m.target_component, throttle_channel=m.throttle,
                   rudder_channel=m.rudder, aileron_channel=m.aileron, elevator_channel=m.elevator,
                   rudder_sign=m.rudder_sign, **kw)

    def channels(self, throttle: float, rudder: float) -> tuple[int, ...]:
        """The 18 chanN_raw values for a (clamped) command."""
        vals = [_ignore(ch) for ch in range(1, NUM_CHANNELS + 1)]
        m = self.channels_map
        vals[m["throttle"] - 1] = throttle_to_us(throttle)
        vals[m["rudder"] - 1] = axis_to_us(self.rudder_sign * rudder)
        for k in ("aileron", "elevator"):
            if k in m:
                vals[m[k] - 1] = NEUTRAL_US
        return tuple(vals)

    def _emit(self, vals: tuple[int, ...]) -> None:
        try:
            self.conn.mav.rc_channels_override_send(self.target_system, self.target_component, *vals)
        except OSError as e:
            raise ActuatorError(f"RC_CHANNELS_OVERRIDE send failed: {e}") from e
        self.last_channels = vals

    def _send(self, throttle: float, rudder: float) -> None:
        self._emit(self.channels(throttle, rudder))

    def release(self) -> None:
        """Hand every mapped channel back to the RC radio."""
        vals = [_ignore(ch) for ch in range(1, NUM_CHANNELS + 1)]
        for ch in self.channels_map.values():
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
