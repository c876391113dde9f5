"""The safety net under the MPC: run-time assurance in the Simplex pattern (after ASTM F3269's
run-time assurance architecture: a complex function, a simple verified backup, a monitor that
switches), the same code in ``simulate`` and on every companion.

The complex function is the D-CBF MPC with its own fallbacks (shifted plan, braking;
:mod:`safetaxi.core.controller`). The backup is braking at ``beta_max`` with the rudder centred
(the kinematic model then holds its heading) down to standstill, never below. The monitor
checks each command before it goes out: from the current state it applies the command for one
step and then the backup until the look-ahead ``horizon_s`` ends, predicts every body at
constant velocity over the same steps, and evaluates the D-CBF function of eq. (mpc)

    h = ||p - o_j||^2 - (r_j + d_safe)^2

against each; another aircraft is predicted both at constant velocity and braking to rest
(one ahead that stops short is as much a danger as one that keeps coming). The command goes
out only if h >= 0 along the whole of that trajectory for every body and prediction, i.e.
only if the aircraft could still stop in time after it; otherwise the backup's command
(brake) goes out now. If the state is such that braking was safe one step
ago, braking is safe now (for bodies that move as predicted), so h >= 0 is kept by
induction even when the MPC is infeasible.

Giving way. A slow unplanned body (a cart crossing a taxiway at 0.1 m/s) sweeps across the
aircraft's path long after the look-ahead ends; an aircraft that stops on that sweep is
struck where it stands. So the rest point is checked too, against every unplanned body
(``decel`` = 0) over the longer ``rest_horizon_s``: while braking now still comes to rest
outside the body's sweep and the command would not, the aircraft gives way (brakes now, and
waits until the sweep is clear); once braking would end in the sweep anyway, it is committed
and the command goes on (crossing ahead of the body, if the short check allows). What no
command of the aircraft can prevent -- a body moving into an aircraft already at rest -- is
reported by the caller as ``struck_while_stopped``, not hidden.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

#: below this speed (m/s) an aircraft is at rest for the "struck while stopped" rule
AT_REST = 0.02
#: s an unplanned body's sweep is looked ahead for the rest point (giving way)
REST_HORIZON_S = 8.0


@dataclass(frozen=True)
class Body:
    """A body to keep clear of: position (2,) m, velocity (2,) m/s, radius m. ``decel`` > 0:
    it may also brake to rest at this rate (another aircraft): both predictions are checked."""

    name: str
    position: Sequence[float]
    velocity: Sequence[float]
    radius: float
    decel: float = 0.0


@dataclass(frozen=True)
class Verdict:
    safe: bool  # the command passed
    u: np.ndarray  # what to send: the command, or the brake
    min_h: float  # smallest predicted h over the look-ahead, any body (inf: none)
    body: str | None = None  # the body it was smallest for
    t_hit: float | None = None  # s ahead of the first predicted h < 0 (None: none)
    giving_way: bool = False  # braked to stay out of an unplanned body's sweep


class SafetyNet:
    def __init__(self, *, length: float, d_safe: float, dt: float, beta_max: float,
                 horizon_s: float = 1.0, rest_horizon_s: float = REST_HORIZON_S, margin: float = 0.0) -> None:
        if length <= 0 or dt <= 0 or beta_max <= 0 or horizon_s <= 0 or d_safe < 0 or margin < 0:
            raise ValueError("safety net: length, dt, beta_max, horizon > 0; d_safe, margin >= 0")
        self.length, self.d_safe, self.dt = float(length), float(d_safe), float(dt)
        self.beta_max, self.margin = float(beta_max), float(margin)
        self.short = max(1, int(math.ceil(horizon_s / dt - 1e-9)))
        self.steps = max(self.short, int(math.ceil(rest_horizon_s / dt - 1e-9)))
        self.interventions = 0

    def brake(self, x: Sequence[float]) -> np.ndarray:
        v = max(float(x[3]), 0.0)
        return np.array([0.0, -min(self.beta_max, v / self.dt)])

    def trajectory(self, x: Sequence[float], u: Sequence[float]) -> np.ndarray:
        """Positions p_0..p_K: ``u`` for one step, then the backup (scalar maths: this runs
        for every aircraft at every step)."""
        px, py, th, v = (float(a) for a in x)
        phi, beta = float(u[0]), float(u[1])
        out = np.empty((self.steps + 1, 2))
        out[0] = px, py
        dt, length = self.dt, self.length
        for k in range(self.steps):
            px += dt * v * math.cos(th)
            py += dt * v * math.sin(th)
            th += dt * v / length * math.tan(phi)
            v = max(v + dt * beta, 0.0)
            out[k + 1] = px, py
            phi, beta = 0.0, -min(self.beta_max, v / dt)
        return out

    def _predictions(self, b: Body) -> list[np.ndarray]:
        """The body's positions over the look-ahead: at constant velocity, and braking to rest
        if it can (an aircraft ahead that stops is as much a danger as one that keeps going)."""
        p, v = np.asarray(b.position, float), np.asarray(b.velocity, float)
        k = np.arange(self.steps + 1) * self.dt
        out = [p[None, :] + k[:, None] * v[None, :]]
        speed = float(np.hypot(*v))
        if b.decel > 0 and speed > 1e-9:
            tau = np.minimum(k, speed / b.decel)
            out.append(p[None, :] + (tau - 0.5 * b.decel * tau * tau / speed)[:, None] * v[None, :])
        return out

    def _h(self, path: np.ndarray, o: np.ndarray, radius: float) -> np.ndarray:
        d = path - o
        return np.einsum("ij,ij->i", d, d) - (float(radius) + self.d_safe + self.margin) ** 2

    def check(self, x: Sequence[float], u: Sequence[float], bodies: Iterable[Body]) -> Verdict:
        x = np.asarray(x, float)
        u = np.asarray(u, float)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            self.interventions += 1
            return Verdict(False, self.brake(np.where(np.isfinite(x), x, 0.0)), -math.inf, None, 0.0)
        path = self.trajectory(x, u)
        brake_path: np.ndarray | None = None
        best, who, t_hit, hit = math.inf, None, None, None
        sweep_hit, sweep_body = False, None
        for b in bodies:
            preds = self._predictions(b)
            h = np.min([self._h(path[: self.short + 1], o[: self.short + 1], b.radius) for o in preds], axis=0)
            j = int(np.argmin(h))
            if h[j] < best:
                best, who = float(h[j]), b.name
            bad = np.nonzero(h[1:] < 0.0)[0]
            if len(bad) and (t_hit is None or (bad[0] + 1) * self.dt < t_hit):
                t_hit, hit = float((bad[0] + 1) * self.dt), b.name
            if b.decel == 0.0 and not sweep_hit and np.min(self._h(path, preds[0], b.radius)) < 0.0:
                if brake_path is None:
                    brake_path = self.trajectory(x, self.brake(x))
                if np.min(self._h(brake_path, preds[0], b.radius)) >= 0.0:
                    sweep_hit, sweep_body = True, b.name
        if t_hit is not None:
            self.interventions += 1
            return Verdict(False, self.brake(x), best, hit, t_hit)
        if sweep_hit:
            self.interventions += 1
            return Verdict(False, self.brake(x), best, sweep_body, None, giving_way=True)
        return Verdict(True, u, best, who, None)


__all__ = ["Body", "Verdict", "SafetyNet", "AT_REST", "REST_HORIZON_S"]
