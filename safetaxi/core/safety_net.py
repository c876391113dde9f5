"""The safety net under the MPC: run-time assurance in the Simplex pattern (after ASTM F3269's
run-time assurance architecture: a complex function, a simple verified backup, a monitor that
switches), the same code in ``simulate`` and on every companion.

The complex function is the D-CBF MPC with its own fallbacks (shifted plan, braking;
:mod:`safetaxi.core.controller`). The backup is braking at ``beta_max`` with the steering of the
last command that went out held (the kinematic model then follows that arc) down to
standstill, never below. Braked in a turn, an aircraft so stops on its turn: with the rudder
centred it slid on along the tangent, which at full scale (3 m/s into a corner of the
small-airfield layout) left it metres outside the corner, facing the aircraft that held for it,
neither able to move without closing on the other. An aircraft that
cannot brake that hard -- the Night Vapor has no brakes: at idle it coasts to rest on rolling
friction and drag -- is predicted with what it does achieve, ``brake_decel + brake_drag * v``
(m/s^2, capped at ``beta_max``), for its own braking and for the step of a command that asks
for more, and each step's distance is bounded by the faster of its two ends (a continuous plant
is not eq. (1)'s Euler step); the induction below holds only if the prediction never brakes
harder, nor moves less, than the aircraft.

Latency. On an aircraft a command acts some time after the state it was computed from was
measured (the mocap frame's age, the estimator, the actuator link, the motor's lag): over
``latency_s`` the previous command still acts. The check then starts from the state advanced by
that time under the commands still in force (with a latency longer than a step, the last two
or more, each over its part of it), and predicts every body from the same time on. The monitor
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
                 horizon_s: float = 1.0, rest_horizon_s: float = REST_HORIZON_S, margin: float = 0.0,
                 brake_decel: float | None = None, brake_drag: float = 0.0, latency_s: float = 0.0) -> None:
        if length <= 0 or dt <= 0 or beta_max <= 0 or horizon_s <= 0 or d_safe < 0 or margin < 0:
            raise ValueError("safety net: length, dt, beta_max, horizon > 0; d_safe, margin >= 0")
        if brake_decel is not None and not (brake_decel > 0 and brake_drag >= 0):
            raise ValueError("safety net: brake_decel > 0, brake_drag >= 0")
        self.length, self.d_safe, self.dt = float(length), float(d_safe), float(dt)
        self.beta_max, self.margin = float(beta_max), float(margin)
        # (a, b): the deceleration the aircraft is sure of at speed v, a + b v (None: beta_max)
        self.coast = None if brake_decel is None else (float(brake_decel), float(brake_drag))
        if not 0.0 <= latency_s <= 1.0:
            raise ValueError("safety net: 0 <= latency_s <= 1 s")
        self.latency = float(latency_s)
        # the commands that went out, the newest last: the ones still acting over the latency
        self.sent = [np.zeros(2)] * int(math.ceil(self.latency / self.dt - 1e-9))
        self.short = max(1, int(math.ceil(horizon_s / dt - 1e-9)))
        self.steps = max(self.short, int(math.ceil(rest_horizon_s / dt - 1e-9)))
        self.interventions = 0
        self.phi = 0.0  # the steering of the last command that went out: the backup holds it

    def brake(self, x: Sequence[float]) -> np.ndarray:
        v = max(float(x[3]), 0.0)
        return np.array([self.phi, -min(self.beta_max, v / self.dt)])

    def _advance(self, px: float, py: float, th: float, v: float, phi: float, beta: float,
                 dt: float) -> tuple[float, float, float, float]:
        """One step of ``dt`` under (phi, beta), never backwards (scalar maths: this runs for
        every aircraft at every step)."""
        coast, beta_max = self.coast, self.beta_max
        if coast is None:  # the plant is eq. (1) itself (simulate): exactly its step
            ds = dt * v
            v_next = max(v + dt * beta, 0.0)
        else:  # a real plant: bounds on what it does over the step
            if beta < 0.0:  # it slows no faster than it can: the least deceleration of the step
                v_low = max(v - dt * min(beta_max, coast[0] + coast[1] * v), 0.0)
                beta = max(beta, -min(beta_max, coast[0] + coast[1] * v_low))
            v_next = max(v + dt * beta, 0.0)
            ds = dt * max(v, v_next)  # its speed stays between the two ends' over the step
        return px + ds * math.cos(th), py + ds * math.sin(th), th + ds / self.length * math.tan(phi), v_next

    def trajectory(self, x: Sequence[float], u: Sequence[float]) -> np.ndarray:
        """Positions p_0..p_K at latency + k dt: the last command over the latency, ``u`` for
        one step, then the backup."""
        px, py, th, v = (float(a) for a in x)
        n, dt, lat = len(self.sent), self.dt, self.latency
        for j, (phi_j, beta_j) in enumerate(self.sent):  # sent j steps before the newest: acts over [a, b]
            a, b = max(0.0, (j - n) * dt + lat), min(lat, (j - n + 1) * dt + lat)
            if b > a:
                px, py, th, v = self._advance(px, py, th, v, float(phi_j), float(beta_j), b - a)
        phi, beta = float(u[0]), float(u[1])
        out = np.empty((self.steps + 1, 2))
        out[0] = px, py
        beta_max = self.beta_max
        for k in range(self.steps):
            px, py, th, v = self._advance(px, py, th, v, phi, beta, dt)
            out[k + 1] = px, py
            beta = -min(beta_max, v / dt)
        return out

    def _predictions(self, b: Body) -> list[np.ndarray]:
        """The body's positions over the look-ahead: at constant velocity, and braking to rest
        if it can (an aircraft ahead that stops is as much a danger as one that keeps going)."""
        p, v = np.asarray(b.position, float), np.asarray(b.velocity, float)
        k = self.latency + np.arange(self.steps + 1) * self.dt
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
        """The verdict on ``u`` from state ``x``; what it returns to send is what acts over the
        next check's latency."""
        verdict = self._verdict(x, u, bodies)
        self.phi = float(verdict.u[0])
        if self.sent:
            self.sent = [*self.sent[1:], np.asarray(verdict.u, float)]
        return verdict

    def _verdict(self, x: Sequence[float], u: Sequence[float], bodies: Iterable[Body]) -> Verdict:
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
