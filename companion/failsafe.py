"""Failsafes and runtime assurance, independent of the MPC (Simplex style). Pure.

Two parts:

* :class:`RuntimeAssurance` -- checks the command about to be sent. From the
  current state x it applies the command u for one control period with the
  kinematic model (``safetaxi.core.model.step``), then the backup
  controller (full braking, rudder centred, speed never below 0) until the
  look-ahead ``horizon_s`` ends, and predicts every tracked body at constant
  velocity over the same steps. If at any step the centre distance to a body
  is below ``own radius + body radius + margin`` the command is unsafe and is
  replaced by the braking command ``[0, -min(beta_max, v / dt)]``: if the
  aircraft cannot stop clear after u, it must brake now. The check does not
  use the MPC's solution, its constraint set or its code: only the model.
  (Its threshold, radii + margin, is below the MPC's D-CBF radius
  ``r_j + d_safe`` on purpose, so it fires only when the MPC's own safety
  argument failed: bad prediction, solver fallback, estimator jump.)

* :class:`FailsafeMonitor` -- the conditions that stop the aircraft, all
  measured on the configured clock (``now`` in seconds; lockstep time in HIL):

  =================  ==========================================================
  cause              when
  =================  ==========================================================
  ``mocap_stale``    own body's last valid sample older than ``mocap_timeout_s``
                     (0.3 s)
  ``fc_lost``        no flight-controller HEARTBEAT for ``fc_timeout_s`` (1.5 s)
                     (only when an FC link is configured)
  ``soc_lost``       no SOC HEARTBEAT for ``soc_timeout_s`` (3 s)
  ``solver``         ``solver_fail_limit`` consecutive control steps ended in
                     the controller's ``brake`` fallback (no converged or safe
                     shifted plan)
  ``deadline``       a control step (estimate -> solve -> command) took longer
                     than ``step_deadline_s`` of wall time
  ``actuator``       the actuator backend raised on send
  =================  ==========================================================

  A link that was never heard counts as lost from ``timeout`` after the
  monitor's start. ``solver``, ``deadline`` and ``actuator`` are events:
  they are reported once and cleared by the next good step. The taxi state
  machine (:mod:`companion.taxi`) latches the others, so the aircraft stays
  stopped until they are gone *and* an operator resumes; ``solver`` and
  ``deadline`` stop it only while they last (the controller recovers on the
  next good step).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from safetaxi.core.model import predict_constant_velocity, step
from safetaxi.files.companion_config import FailsafeConfig as _CONFIG  # the defaults ([failsafe])

MOCAP_STALE = "mocap_stale"
FC_LOST = "fc_lost"
SOC_LOST = "soc_lost"
SOLVER = "solver"
DEADLINE = "deadline"
ACTUATOR = "actuator"
CAUSES = (MOCAP_STALE, FC_LOST, SOC_LOST, SOLVER, DEADLINE, ACTUATOR)


# --------------------------------------------------------- runtime assurance
@dataclass(frozen=True)
class Body:
    """A tracked body for the check: position (2,), velocity (2,), radius (m)."""

    name: str
    position: np.ndarray
    velocity: np.ndarray
    radius: float


@dataclass(frozen=True)
class Verdict:
    safe: bool
    u: np.ndarray  # the command to send (u itself, or the brake command)
    min_clearance: float  # m, minimum predicted clearance over the horizon (inf: no bodies)
    body: str | None = None  # the body of the predicted collision
    t_hit: float | None = None  # s ahead of the first predicted violation


class RuntimeAssurance:
    def __init__(self, *, length: float, radius: float, dt: float, beta_max: float,
                 horizon_s: float = _CONFIG.ra_horizon_s, margin: float = _CONFIG.ra_margin_m) -> None:
        if length <= 0 or radius < 0 or dt <= 0 or beta_max <= 0 or horizon_s <= 0 or margin < 0:
            raise ValueError("runtime assurance: length, dt, beta_max, horizon > 0; radius, margin >= 0")
        self.length, self.radius, self.dt = float(length), float(radius), float(dt)
        self.beta_max, self.margin = float(beta_max), float(margin)
        self.steps = max(1, int(math.ceil(horizon_s / dt - 1e-9)))
        self.interventions = 0

    def brake(self, x: np.ndarray) -> np.ndarray:
        v = max(float(x[3]), 0.0)
        return np.array([0.0, -min(self.beta_max, v / self.dt)])

    def trajectory(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States x_0..x_K: u for one step, then the braking backup."""
        xs = np.empty((self.steps + 1, 4))
        xs[0] = x
        xs[1] = step(np.asarray(x, float), np.asarray(u, float), self.dt, self.length)
        xs[1, 3] = max(xs[1, 3], 0.0)
        for k in range(1, self.steps):
            xs[k + 1] = step(xs[k], self.brake(xs[k]), self.dt, self.length)
            xs[k + 1, 3] = max(xs[k + 1, 3], 0.0)
        return xs

    def check(self, x: Sequence[float], u: Sequence[float], bodies: Iterable[Body]) -> Verdict:
        x = np.asarray(x, float)
        u = np.asarray(u, float)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            self.interventions += 1
            xb = np.where(np.isfinite(x), x, 0.0)
            return Verdict(False, self.brake(xb), -math.inf, None, 0.0)
        xs = self.trajectory(x, u)
        best, who, t_hit = math.inf, None, None
        for b in bodies:
            o = predict_constant_velocity(np.asarray(b.position, float), np.asarray(b.velocity, float),
                                          self.steps, self.dt)
            d = np.linalg.norm(xs[:, :2] - o, axis=1) - (self.radius + float(b.radius) + self.margin)
            # k = 0 is where we are now: no command changes it, but a violation
            # there still means "do not drive on"
            k = int(np.argmin(d))
            if d[k] < best:
                best, who = float(d[k]), b.name
            bad = np.nonzero(d < 0)[0]
            if len(bad) and (t_hit is None or bad[0] * self.dt < t_hit):
                t_hit = float(bad[0] * self.dt)
                who_hit = b.name
        if t_hit is not None:
            self.interventions += 1
            return Verdict(False, self.brake(x), best, who_hit, t_hit)
        return Verdict(True, u, best, who, None)


# ----------------------------------------------------------------- monitor
@dataclass
class LinkWatch:
    """Last time a link was heard, on the configured clock."""

    timeout_s: float
    start: float
    last: float | None = None
    losses: int = 0
    _lost: bool = field(default=False, repr=False)

    def seen(self, now: float) -> None:
        self.last = float(now)

    def lost(self, now: float) -> bool:
        ref = self.start if self.last is None else self.last
        lost = now - ref > self.timeout_s
        if lost and not self._lost:
            self.losses += 1
        self._lost = lost
        return lost

    def age(self, now: float) -> float:
        return math.inf if self.last is None else now - self.last


class FailsafeMonitor:
    def __init__(self, *, start: float, mocap_timeout_s: float = _CONFIG.mocap_timeout_s,
                 fc_timeout_s: float = _CONFIG.fc_timeout_s, soc_timeout_s: float = _CONFIG.soc_timeout_s,
                 solver_fail_limit: int = _CONFIG.solver_fail_limit,
                 step_deadline_s: float = _CONFIG.step_deadline_s, fc_enabled: bool = True) -> None:
        self.mocap_timeout_s = float(mocap_timeout_s)
        self.fc = LinkWatch(fc_timeout_s, start) if fc_enabled else None
        self.soc = LinkWatch(soc_timeout_s, start)
        self.solver_fail_limit = int(solver_fail_limit)
        self.step_deadline_s = float(step_deadline_s)
        self.consecutive_brakes = 0
        self.deadline_misses = 0
        self.solver_failures = 0
        self.actuator_failures = 0
        self._events: set[str] = set()

    @classmethod
    def from_config(cls, cfg, *, start: float, fc_enabled: bool) -> "FailsafeMonitor":
        return cls(start=start, mocap_timeout_s=cfg.mocap_timeout_s, fc_timeout_s=cfg.fc_timeout_s,
                   soc_timeout_s=cfg.soc_timeout_s, solver_fail_limit=cfg.solver_fail_limit,
                   step_deadline_s=cfg.step_deadline_s, fc_enabled=fc_enabled)

    # ------------------------------------------------------------ inputs
    def fc_heartbeat(self, now: float) -> None:
        if self.fc is not None:
            self.fc.seen(now)

    def soc_heartbeat(self, now: float) -> None:
        self.soc.seen(now)

    def control_step(self, source: str, step_s: float) -> set[str]:
        """Report one control step (the controller's ``Command.source`` and its
        wall duration); returns the event causes it raised."""
        raised: set[str] = set()
        if source == "brake":
            self.consecutive_brakes += 1
        else:
            self.consecutive_brakes = 0
        if self.consecutive_brakes >= self.solver_fail_limit:
            self.solver_failures += 1
            self.consecutive_brakes = 0
            raised.add(SOLVER)
        if step_s > self.step_deadline_s:
            self.deadline_misses += 1
            raised.add(DEADLINE)
        self._events = set(raised)
        return raised

    def actuator_failed(self) -> None:
        self.actuator_failures += 1
        self._events.add(ACTUATOR)

    def idle(self) -> None:
        """The controller is not running: clear the step events."""
        self.consecutive_brakes = 0
        self._events.clear()

    # ------------------------------------------------------------ output
    def causes(self, now: float, mocap_age: float) -> frozenset[str]:
        out = set(self._events)
        if not mocap_age <= self.mocap_timeout_s:  # NaN / inf count as stale
            out.add(MOCAP_STALE)
        if self.fc is not None and self.fc.lost(now):
            out.add(FC_LOST)
        if self.soc.lost(now):
            out.add(SOC_LOST)
        return frozenset(out)


__all__ = ["CAUSES", "MOCAP_STALE", "FC_LOST", "SOC_LOST", "SOLVER", "DEADLINE", "ACTUATOR", "Body",
           "Verdict", "RuntimeAssurance", "LinkWatch", "FailsafeMonitor"]
