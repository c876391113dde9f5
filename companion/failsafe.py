"""The failsafe monitor: the conditions that stop the aircraft, independent of the MPC. Pure.
(The check of each command before it goes out is the core's safety net,
:mod:`safetaxi.core.safety_net`.)

* :class:`FailsafeMonitor` -- the conditions, all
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
                     shifted plan); a brake of an aircraft already at rest on
                     an infeasible solve does not count (it waits: no motion
                     keeps it clear of a body the prediction brings near, and
                     rest is the safe answer)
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


from safetaxi.files.companion_config import FailsafeConfig as _CONFIG  # the defaults ([failsafe])

MOCAP_STALE = "mocap_stale"
FC_LOST = "fc_lost"
SOC_LOST = "soc_lost"
SOLVER = "solver"
DEADLINE = "deadline"
ACTUATOR = "actuator"
CAUSES = (MOCAP_STALE, FC_LOST, SOC_LOST, SOLVER, DEADLINE, ACTUATOR)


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
        self.waits = 0  # brakes at rest on an infeasible solve (not counted as failures)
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

    def control_step(self, source: str, step_s: float, waits: bool = False) -> set[str]:
        """Report one control step (the controller's ``Command.source`` and its
        wall duration; ``waits``: a brake that keeps an aircraft at rest because its solve was
        infeasible, which neither counts nor resets the count); returns the event causes it raised."""
        raised: set[str] = set()
        if source == "brake" and waits:
            self.waits += 1
        elif source == "brake":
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


__all__ = ["CAUSES", "MOCAP_STALE", "FC_LOST", "SOC_LOST", "SOLVER", "DEADLINE", "ACTUATOR", "LinkWatch",
           "FailsafeMonitor"]
