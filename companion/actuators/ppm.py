"""PPM converter backend: pyserial + the 14-byte packets of :mod:`safetaxi.wire.ppm`.

URL (parsed by :mod:`safetaxi.wire.actuator_url`): ``ppm:/dev/ttyACM0?baud=57600&mode=2000``
(``ppm:///dev/ttyACM0`` too). Options: ``baud`` (default 57600, the converter's rate), ``mode`` (the mode
channel in us: 2000 = stabilised (default), 1000 = manual; 1900 is what older
lab code sent), ``write_timeout`` (s, default 0.05).

Each :meth:`~companion.actuators.base.ActuatorBus.send` writes one packet,
channel order TAERM::

    throttle  1000 + 1000 * throttle        (0..1 -> 1000..2000 us)
    aileron   1500                          (neutral; a taxiing aircraft does not roll)
    elevator  1500                          (neutral; the elevator is inverted on the
                                             airframe, irrelevant at neutral)
    rudder    1500 + 500 * rudder           (+1 = full left -> 2000 us: rudder > 1500 us
                                             is yaw left on the Night Vapor)
    mode      mode (default 2000 = stabilised)

The converter holds the last valid packet and falls back to
{1000, 1500, 1500, 1500, 2000} after 1.0 s without one: send at >= 2 Hz
(the lab sent at 10 Hz). :meth:`close` only closes the port (the converter's
watchdog then idles the motor within ~1 s); call ``send_safe()`` first.
"""
from __future__ import annotations

from typing import Any, Optional

from companion.actuators.base import ActuatorBus, ActuatorError
from safetaxi.wire import ppm
from safetaxi.wire.actuator_url import PpmUrl, parse_actuator_url

__all__ = ["PpmActuators"]


class PpmActuators(ActuatorBus):
    """Commands to the Arduino PPM converter over a serial port.

    Give either ``device`` (opened with pyserial at ``baud``) or an open
    pyserial-like ``serial`` object (anything with ``write`` / ``flush`` /
    ``close``; it is closed by :meth:`close` too).
    """

    scheme = "ppm"

    def __init__(
        self,
        device: Optional[str] = None,
        baud: int = ppm.BAUD_RATE,
        *,
        mode_us: int = ppm.MODE_STABILIZED_US,
        write_timeout: float = 0.05,
        serial: Any = None,
    ) -> None:
        super().__init__()
        if (device is None) == (serial is None):
            raise ValueError("PpmActuators: give exactly one of device= or serial=")
        self.mode_us = int(mode_us)
        self.bytes_written = 0
        self.last_packet: Optional[bytes] = None
        if serial is None:
            import serial as pyserial

            try:
                serial = pyserial.Serial(device, baudrate=int(baud), timeout=0,
                                         write_timeout=write_timeout)
            except (pyserial.SerialException, OSError) as e:
                raise ActuatorError(f"cannot open PPM converter {device!r}: {e}") from e
        self._ser = serial
        self.device = device

    @classmethod
    def from_url(cls, url: "str | PpmUrl", *, serial: Any = None) -> "PpmActuators":
        o = parse_actuator_url(url) if isinstance(url, str) else url
        if not isinstance(o, PpmUrl):
            raise ValueError(f"actuator URL {str(url)!r}: not a ppm: URL")
        if serial is not None:
            return cls(serial=serial, mode_us=o.mode)
        return cls(o.device, o.baud, mode_us=o.mode, write_timeout=o.write_timeout)

    def channels(self, throttle: float, rudder: float) -> tuple[int, int, int, int, int]:
        """The TAERM pulse widths (us) for a (clamped) command."""
        return ppm.channels_from_commands(throttle, 0.0, 0.0, rudder, self.mode_us)

    def _send(self, throttle: float, rudder: float) -> None:
        pkt = ppm.encode_packet(self.channels(throttle, rudder))
        try:
            n = self._ser.write(pkt)
            self._ser.flush()
        except Exception as e:  # pyserial raises SerialException / SerialTimeoutException / OSError
            raise ActuatorError(f"PPM converter write failed: {e}") from e
        if n is not None and n != len(pkt):
            raise ActuatorError(f"PPM converter short write ({n} of {len(pkt)} bytes)")
        self.bytes_written += len(pkt)
        self.last_packet = pkt

    def _close(self) -> None:
        try:
            self._ser.close()
        except Exception:
            pass
