"""Aircraft and obstacle models of the SAFE-TAXI paper, eqs. (1) and (2).

Aircraft: discrete non-holonomic car, x = [px, py, theta, v], u = [phi, beta]
(rudder angle in rad, longitudinal acceleration in m/s^2):

    x_{k+1} = x_k + dt * [v cos(theta), v sin(theta), v / L tan(phi), beta]

Obstacle: o_{k+1} = xi(o_k); the default xi moves at constant velocity.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

STATE_DIM = 4
INPUT_DIM = 2
PX, PY, THETA, V = range(STATE_DIM)
PHI, BETA = range(INPUT_DIM)


def step(x: np.ndarray, u: np.ndarray, dt: float, length: float) -> np.ndarray:
    """One step of eq. (1)."""
    px, py, th, v = x
    phi, beta = u
    return np.array(
        [
            px + dt * v * np.cos(th),
            py + dt * v * np.sin(th),
            th + dt * v / length * np.tan(phi),
            v + dt * beta,
        ]
    )


def rollout(x0: np.ndarray, us: np.ndarray, dt: float, length: float) -> np.ndarray:
    """States x_0..x_N for inputs u_0..u_{N-1} (shape (N, 2)) -> (N+1, 4)."""
    xs = np.empty((len(us) + 1, STATE_DIM))
    xs[0] = x0
    for k, u in enumerate(us):
        xs[k + 1] = step(xs[k], u, dt, length)
    return xs


Dynamics = Callable[[np.ndarray, float], np.ndarray]
"""xi of eq. (2) for one step of dt: position (2,) -> next position (2,)."""


@dataclass(frozen=True)
class ConstantVelocity:
    """The default obstacle dynamics: o_{k+1} = o_k + dt * velocity."""

    velocity: tuple[float, float]

    def __call__(self, position: np.ndarray, dt: float) -> np.ndarray:
        return position + dt * np.asarray(self.velocity)


def predict(position: np.ndarray, xi: Dynamics, steps: int, dt: float) -> np.ndarray:
    """Positions o_0..o_steps under xi -> (steps+1, 2)."""
    out = np.empty((steps + 1, 2))
    out[0] = position
    for k in range(steps):
        out[k + 1] = xi(out[k], dt)
    return out


def predict_constant_velocity(position: np.ndarray, velocity: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """Vectorised constant-velocity prediction for one body -> (steps+1, 2)."""
    k = np.arange(steps + 1)[:, None]
    return np.asarray(position)[None, :] + k * dt * np.asarray(velocity)[None, :]


DCBF_FIRST_STEP = 1
"""The D-CBF constraints of eq. (mpc) are imposed for l = 1..N-1, the paper's index
range: under eq. (1) x_1 follows from x_0 alone (u_0 first moves theta_1 and v_1), so
a constraint between x_0 and x_1 is one no input can influence: it would only make
the problem infeasible whenever the current state closes in faster than gamma allows."""


def dcbf(h, gamma):
    """D-CBF values h(x_{l+1}) - (1 - gamma) h(x_l), l = DCBF_FIRST_STEP..N-1.

    ``h`` holds h(x_0)..h(x_N) along its last axis (numpy), or is a CasADi row vector.
    """
    nxt, cur = slice(DCBF_FIRST_STEP + 1, None), slice(DCBF_FIRST_STEP, -1)
    if isinstance(h, np.ndarray):
        return h[..., nxt] - (1.0 - gamma) * h[..., cur]
    return h[:, nxt] - (1.0 - gamma) * h[:, cur]


def barrier(p: np.ndarray, o: np.ndarray, radius: float) -> np.ndarray:
    """D-CBF h = ||p - o||^2 - radius^2 (radius = r_j + d_safe), broadcast over leading axes."""
    d = np.asarray(p) - np.asarray(o)
    return np.sum(d * d, axis=-1) - radius * radius
