"""Controller command (phi, beta) -> normalised actuator command (throttle, rudder).

Pure. The MPC's input is ``u = [phi, beta]``: ``phi`` the steering (tail-wheel /
rudder) angle in rad, positive = left turn (CCW, as the ENU heading), and
``beta`` the commanded longitudinal acceleration in m/s^2. The actuator buses
(:mod:`companion.actuators`) take ``throttle`` in 0..1 and ``rudder`` in
-1..1 (+1 = full left).

Calibration (feed-forward on the taxi plant's steady state)::

    v_cmd    = v + beta * dt                     speed wanted at the end of the step
    throttle = clamp(offset + gain_v * v_cmd + gain_a * beta, 0, throttle_max)
    rudder   = clamp(rudder_sign * phi / rudder_travel_rad, -1, 1)

with ``v`` the current estimated forward speed (m/s) and ``dt`` the control
period (s). When ``v_cmd <= stop_speed`` (default 0: a stop is commanded) the
throttle is 0 (idle) instead of ``offset``: the offset only overcomes rolling
friction while moving.

Defaults equal the FMU plant's defaults (``sim_models/taxi_aircraft``): the
steady state ``k_thrust * throttle = mu_roll * m * g + c_drag * v`` and
``m * a = k_thrust * dthrottle`` with m = 0.025 kg, k_thrust = 0.14 N,
mu_roll = 0.03, c_drag = 0.04 N s/m give ``offset = mu_roll m g / k_thrust =
0.0526``, ``gain_v = c_drag / k_thrust = 0.2857`` per m/s and ``gain_a = m /
k_thrust = 0.179`` per m/s^2; rudder travel pi/6 (the paper's |phi| bound);
``rudder_sign = +1``: positive phi -> positive rudder -> PPM pulse > 1500 us
(yaw left on the Night Vapor). A real aircraft needs these identified.

The safe / idle command is ``SAFE_COMMAND`` = (throttle 0, rudder 0).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from safetaxi.files.companion_config import CalibrationConfig as _CONFIG

__all__ = ["Calibration", "SAFE_COMMAND", "ActuatorCommand"]


@dataclass(frozen=True)
class ActuatorCommand:
    throttle: float  # 0..1
    rudder: float  # -1..1, +1 = full left

    def __iter__(self):
        yield self.throttle
        yield self.rudder


SAFE_COMMAND = ActuatorCommand(0.0, 0.0)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


@dataclass(frozen=True)
class Calibration:
    # the defaults are the config's ([calibration], docs/formats.md)
    offset: float = _CONFIG.throttle_offset
    gain_v: float = _CONFIG.gain_v
    gain_a: float = _CONFIG.gain_a
    rudder_travel_rad: float = _CONFIG.rudder_travel_rad
    rudder_sign: int = _CONFIG.rudder_sign
    dt: float = 0.1
    throttle_max: float = 1.0
    stop_speed: float = 0.0

    def __post_init__(self) -> None:
        for name in ("offset", "gain_v", "gain_a", "dt", "throttle_max", "stop_speed"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"calibration {name} must be finite and >= 0, got {v!r}")
        if not (math.isfinite(self.rudder_travel_rad) and self.rudder_travel_rad > 0):
            raise ValueError(f"calibration rudder_travel_rad must be > 0, got {self.rudder_travel_rad!r}")
        if self.rudder_sign not in (1, -1):
            raise ValueError(f"calibration rudder_sign must be +1 or -1, got {self.rudder_sign!r}")
        if not 0 < self.throttle_max <= 1:
            raise ValueError(f"calibration throttle_max must be in (0, 1], got {self.throttle_max!r}")

    def throttle(self, beta: float, v: float) -> float:
        beta, v = float(beta), float(v)
        if not (math.isfinite(beta) and math.isfinite(v)):
            raise ValueError(f"non-finite input: beta={beta!r}, v={v!r}")
        v_cmd = v + beta * self.dt
        if v_cmd <= self.stop_speed:
            return 0.0
        return _clamp(self.offset + self.gain_v * v_cmd + self.gain_a * beta, 0.0, self.throttle_max)

    def idle_deceleration(self) -> tuple[float, float] | None:
        """(a, b): the deceleration at idle throttle, a + b v m/s^2 at speed v, of the plant this
        calibration describes (offset / gain_a = mu_roll g, gain_v / gain_a = c_drag / m: the
        aircraft has no brakes); None when gain_a is 0 (the calibration says nothing of it)."""
        if self.gain_a <= 0 or self.offset <= 0:
            return None
        return self.offset / self.gain_a, self.gain_v / self.gain_a

    def rudder(self, phi: float) -> float:
        phi = float(phi)
        if not math.isfinite(phi):
            raise ValueError(f"non-finite input: phi={phi!r}")
        return _clamp(self.rudder_sign * phi / self.rudder_travel_rad, -1.0, 1.0)

    def to_actuators(self, phi: float, beta: float, v: float) -> ActuatorCommand:
        """(phi rad, beta m/s^2, current speed v m/s) -> (throttle 0..1, rudder -1..1).

        Non-finite inputs raise ``ValueError`` (a NaN command is a bug upstream;
        the caller sends :data:`SAFE_COMMAND` instead).
        """
        return ActuatorCommand(self.throttle(beta, v), self.rudder(phi))

    def phi_from_rudder(self, rudder: float) -> float:
        """Inverse of the rudder mapping (inside the travel)."""
        return self.rudder_sign * _clamp(float(rudder), -1.0, 1.0) * self.rudder_travel_rad
