"""State estimation from motion-capture 6D samples (pure: no I/O, no wall clock).

Input: timestamped 6D samples of named rigid bodies, as QTM streams them:
time ``t`` (s, any monotonic time base; all ``now`` arguments must use the same
one), position in millimetres (3,) in the mocap frame, rotation 3x3 body ->
mocap frame (``R[row][col]``, columns = body axes) or ``None`` when occluded.
The mocap frame is assumed ENU-aligned (x East, y North, z up).

Output, ENU metres / radians / m/s:

* own state ``[px, py, theta, v]``: ``theta`` = heading of the body x axis,
  ``atan2(R[1, 0], R[0, 0])`` (CCW from +x/East, wrapped to (-pi, pi]);
  ``v`` = the filtered planar velocity projected on the heading (signed
  forward speed: negative when rolling backwards);
* other bodies as :class:`Obstacle` (position (2,), velocity (2,), radius).

Filter
------
Each body has a :class:`BodyTrack`: per horizontal axis an independent
constant-velocity Kalman filter (state [p, dp/dt]) with

* process noise: white acceleration with spectral density ``accel_psd``
  ((m/s^2)^2/Hz; default 0.002), discretised over the actual interval ``dt``
  between valid samples: Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]];
* measurement noise: ``pos_sigma_m`` (default 0.002 m, QTM's typical
  millimetre-level noise with margin).

Because the prediction uses the true ``dt`` the filter copes with a variable
rate and with gaps (its covariance grows, so the next sample is weighted
more); after a gap longer than ``reset_gap_s`` (default 1.0 s) the track is
re-initialised (position from the sample, velocity 0, large covariance).
The first valid sample initialises position with velocity 0 and velocity
variance ``init_vel_sigma``^2.

Tuning (measured, 100 Hz samples, 2 mm / 0.01 rad noise): with the defaults
the filter's steady-state bandwidth is (q / (r dt))^(1/4) ~ 15 rad/s; the
speed error has a standard deviation of ~0.013 m/s (max ~0.023 m/s over
10 s) and the estimate locks on within ~0.1 s of the first sample; the
onset of a 1 m/s^2 acceleration is followed with a peak lag of ~0.1 m/s
that decays within ~0.3 s. Raising ``accel_psd`` 10x halves the lag and
doubles the noise (the error scales as q^(3/8)).

The heading is taken from the rotation of each valid sample and smoothed by
a first-order low-pass on the circle with time constant ``heading_tau_s``
(default 0.02 s; 0 disables it): ``theta += (1 - exp(-dt/tau)) *
wrap(theta_meas - theta)``, so it never jumps across +-pi.

Rejected samples and gaps
-------------------------
A sample with any non-finite position or rotation element (QTM sends NaN for
an occluded body) or ``rotation=None`` is rejected and counted
(``invalid_samples``); so is a sample whose time is not later than the last
accepted one (``out_of_order``). A rejected sample never touches the
estimate: it holds its last value, and :meth:`BodyTrack.age` grows. A gap
(interval between two accepted samples longer than ``gap_s``, default
0.05 s) is counted in ``dropouts`` when the next valid sample arrives; the
longest interval seen is ``longest_gap_s`` (including an ongoing one, via
:meth:`BodyTrack.current_gap`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Optional, Sequence

import numpy as np

__all__ = [
    "FilterParams",
    "BodyTrack",
    "Obstacle",
    "StateEstimator",
    "heading_from_rotation",
    "wrap_angle",
]


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = math.remainder(a, 2.0 * math.pi)  # [-pi, pi]
    return math.pi if w == -math.pi else w


def heading_from_rotation(rotation: np.ndarray) -> float:
    """Heading (rad, CCW from +x) of the body x axis: atan2(R[1,0], R[0,0])."""
    r = np.asarray(rotation, dtype=float)
    return wrap_angle(math.atan2(r[1, 0], r[0, 0]))


@dataclass(frozen=True)
class FilterParams:
    """Parameters of :class:`BodyTrack` (see the module docstring)."""

    pos_sigma_m: float = 0.002
    accel_psd: float = 0.002
    init_vel_sigma: float = 1.0
    heading_tau_s: float = 0.02
    gap_s: float = 0.05
    reset_gap_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("pos_sigma_m", "accel_psd", "init_vel_sigma", "gap_s", "reset_gap_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FilterParams.{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.heading_tau_s) and self.heading_tau_s >= 0):
            raise ValueError(f"FilterParams.heading_tau_s must be >= 0, got {self.heading_tau_s!r}")


class BodyTrack:
    """Filtered track of one rigid body (see the module docstring)."""

    def __init__(self, name: str, params: FilterParams = FilterParams()) -> None:
        self.name = name
        self.params = params
        # per axis state [p, v] (2 axes x 2) and covariance (2 axes x 2 x 2)
        self._x = np.zeros((2, 2))
        self._P = np.zeros((2, 2, 2))
        self._theta = 0.0
        self._z = 0.0
        self.t_last: Optional[float] = None  # time of the last accepted sample
        self.samples = 0  # accepted samples
        self.invalid_samples = 0
        self.out_of_order = 0
        self.dropouts = 0
        self.resets = 0
        self.longest_gap_s = 0.0
        self.last_interval_s: Optional[float] = None

    # ------------------------------------------------------------ input
    def update(self, t: float, position_mm: Sequence[float], rotation: Optional[object]) -> bool:
        """Feed one sample; return True if it was accepted (see module docstring)."""
        t = float(t)
        if not math.isfinite(t):
            self.invalid_samples += 1
            return False
        if rotation is None:
            self.invalid_samples += 1
            return False
        # plain floats, not numpy: this runs for every body of every frame (100 Hz x bodies)
        pos = tuple(float(v) for v in np.ravel(position_mm)) if isinstance(position_mm, np.ndarray) \
            else tuple(float(v) for v in position_mm)
        rot = rotation if isinstance(rotation, np.ndarray) and rotation.dtype == float \
            else np.asarray(rotation, dtype=float)
        if len(pos) != 3 or rot.shape != (3, 3):
            raise ValueError(f"{self.name}: position must be (3,) and rotation (3, 3), "
                             f"got ({len(pos)},) and {rot.shape}")
        # the sum of the nine is finite only if each one is (|R_ij| <= 1 for a rotation)
        if not (math.isfinite(pos[0]) and math.isfinite(pos[1]) and math.isfinite(pos[2])
                and math.isfinite(float(rot.sum()))):
            self.invalid_samples += 1
            return False
        if self.t_last is not None and t <= self.t_last:
            self.out_of_order += 1
            return False
        xy = (pos[0] / 1000.0, pos[1] / 1000.0)
        theta_m = wrap_angle(math.atan2(float(rot[1, 0]), float(rot[0, 0])))  # = heading_from_rotation
        p = self.params
        if self.t_last is None:
            self._init(xy, theta_m)
        else:
            dt = t - self.t_last
            self.last_interval_s = dt
            self.longest_gap_s = max(self.longest_gap_s, dt)
            if dt > p.gap_s:
                self.dropouts += 1
            if dt > p.reset_gap_s:
                self.resets += 1
                self._init(xy, theta_m)
            else:
                self._kf_step(dt, xy)
                if p.heading_tau_s > 0:
                    a = 1.0 - math.exp(-dt / p.heading_tau_s)
                    self._theta = wrap_angle(self._theta + a * wrap_angle(theta_m - self._theta))
                else:
                    self._theta = theta_m
        self._z = pos[2] / 1000.0
        self.t_last = t
        self.samples += 1
        return True

    def _init(self, xy: np.ndarray, theta: float) -> None:
        p = self.params
        self._x[:, 0] = xy
        self._x[:, 1] = 0.0
        self._P[:] = np.diag([p.pos_sigma_m ** 2, p.init_vel_sigma ** 2])
        self._theta = theta

    def _kf_step(self, dt: float, xy: np.ndarray) -> None:
        """One predict + update per axis of the constant-velocity filter, F = [[1, dt], [0, 1]],
        H = [1, 0]. Written out in scalars: it runs for every body of every frame (100 Hz x
        bodies), and 2x2 numpy calls cost ~10x more than the arithmetic itself."""
        p = self.params
        q = p.accel_psd
        q00, q01, q11 = q * dt ** 3 / 3.0, q * dt ** 2 / 2.0, q * dt
        r = p.pos_sigma_m ** 2
        X, PP = self._x, self._P
        for i in range(2):
            x0, x1 = float(X[i, 0]), float(X[i, 1])
            p00, p01, p10, p11 = float(PP[i, 0, 0]), float(PP[i, 0, 1]), float(PP[i, 1, 0]), float(PP[i, 1, 1])
            # predict: x = F x, P = F P F^T + Q
            x0 = x0 + dt * x1
            a00, a01 = p00 + dt * p10, p01 + dt * p11  # (F P), first row; second row is (p10, p11)
            p00, p01 = a00 + dt * a01 + q00, a01 + q01
            p10, p11 = p10 + dt * p11 + q01, p11 + q11
            # update with the position measurement
            s_ = p00 + r
            k0, k1 = p00 / s_, p10 / s_
            innov = float(xy[i]) - x0
            X[i, 0], X[i, 1] = x0 + k0 * innov, x1 + k1 * innov
            n00, n01 = p00 - k0 * p00, p01 - k0 * p01
            n10, n11 = p10 - k1 * p00, p11 - k1 * p01
            sym = 0.5 * (n01 + n10)
            PP[i, 0, 0], PP[i, 0, 1], PP[i, 1, 0], PP[i, 1, 1] = n00, sym, sym, n11

    # ------------------------------------------------------------ output
    @property
    def valid(self) -> bool:
        """True once one sample has been accepted."""
        return self.t_last is not None

    @property
    def position(self) -> np.ndarray:
        """Filtered planar position (2,) m at ``t_last`` (a copy)."""
        return self._x[:, 0].copy()

    @property
    def velocity(self) -> np.ndarray:
        """Filtered planar velocity (2,) m/s (a copy)."""
        return self._x[:, 1].copy()

    @property
    def z(self) -> float:
        """Height (m) of the last accepted sample (unfiltered)."""
        return self._z

    @property
    def heading(self) -> float:
        """Smoothed heading (rad, (-pi, pi])."""
        return self._theta

    @property
    def speed(self) -> float:
        """Signed forward speed: velocity projected on the heading (m/s)."""
        return float(self._x[0, 1] * math.cos(self._theta) + self._x[1, 1] * math.sin(self._theta))

    def state(self) -> np.ndarray:
        """``[px, py, theta, v]``, held at the last accepted sample; ValueError if none yet."""
        if not self.valid:
            raise ValueError(f"body {self.name!r}: no valid sample yet")
        return np.array([self._x[0, 0], self._x[1, 0], self._theta, self.speed])

    def velocity_sigma(self) -> np.ndarray:
        """Filter standard deviation of the velocity per axis (2,) m/s."""
        return np.sqrt(self._P[:, 1, 1])

    def age(self, now: float) -> float:
        """Seconds since the last accepted sample (``inf`` before the first)."""
        if self.t_last is None:
            return math.inf
        return max(0.0, float(now) - self.t_last)

    def current_gap(self, now: float) -> float:
        """The gap so far (same as :meth:`age`), for live dropout monitoring."""
        return self.age(now)

    def predicted_position(self, now: float) -> np.ndarray:
        """Position extrapolated at constant velocity to ``now`` (for obstacles)."""
        dt = 0.0 if self.t_last is None else max(0.0, float(now) - self.t_last)
        return self._x[:, 0] + dt * self._x[:, 1]


@dataclass(frozen=True)
class Obstacle:
    """Another tracked body as seen by the controller (ENU metres)."""

    name: str
    position: np.ndarray  # (2,), extrapolated to the ``now`` asked for
    velocity: np.ndarray  # (2,)
    radius: float
    age: float  # s since its last valid sample


@dataclass
class StateEstimator:
    """Own-aircraft state and obstacle tracks from named 6D samples.

    ``own_body``: the aircraft's rigid-body name. ``obstacle_radii``: name ->
    radius (m) of the other bodies to track as obstacles; samples of any other
    body are ignored and counted per name in ``ignored``.
    """

    own_body: str
    obstacle_radii: Mapping[str, float] = field(default_factory=dict)
    params: FilterParams = field(default_factory=FilterParams)

    def __post_init__(self) -> None:
        if self.own_body in self.obstacle_radii:
            raise ValueError(f"own body {self.own_body!r} is also listed as an obstacle")
        for n, r in self.obstacle_radii.items():
            if not (math.isfinite(float(r)) and float(r) > 0):
                raise ValueError(f"obstacle {n!r}: radius must be > 0, got {r!r}")
        self.own = BodyTrack(self.own_body, self.params)
        self.tracks: dict[str, BodyTrack] = {
            n: BodyTrack(n, self.params) for n in self.obstacle_radii
        }
        self.ignored: dict[str, int] = {}

    @property
    def known_bodies(self) -> set[str]:
        return {self.own_body, *self.tracks}

    def update(self, name: str, t: float, position_mm: Sequence[float],
               rotation: Optional[object]) -> bool:
        """Feed one body's sample; True if accepted (False if rejected or unknown)."""
        if name == self.own_body:
            return self.own.update(t, position_mm, rotation)
        tr = self.tracks.get(name)
        if tr is None:
            self.ignored[name] = self.ignored.get(name, 0) + 1
            return False
        return tr.update(t, position_mm, rotation)

    def update_frame(self, t: float, bodies: Iterable[tuple[str, Sequence[float], Optional[object]]]) -> int:
        """Feed all bodies of one frame ``(name, position_mm, rotation)``; return accepted count."""
        return sum(1 for name, pos, rot in bodies if self.update(name, t, pos, rot))

    # ------------------------------------------------------------ output
    @property
    def has_state(self) -> bool:
        return self.own.valid

    def state(self) -> np.ndarray:
        """Own ``[px, py, theta, v]`` (held; check :meth:`age`). ValueError before the first sample."""
        return self.own.state()

    def age(self, now: float) -> float:
        """Staleness (s) of the own state; ``inf`` before the first sample."""
        return self.own.age(now)

    @property
    def dropouts(self) -> int:
        return self.own.dropouts

    @property
    def longest_gap_s(self) -> float:
        return self.own.longest_gap_s

    def obstacles(self, now: float, max_age: float = math.inf) -> list[Obstacle]:
        """Tracked obstacles with a sample younger than ``max_age``, extrapolated to ``now``."""
        out = []
        for name, tr in self.tracks.items():
            a = tr.age(now)
            if not tr.valid or a > max_age:
                continue
            out.append(Obstacle(name, tr.predicted_position(now), tr.velocity,
                                float(self.obstacle_radii[name]), a))
        return out
