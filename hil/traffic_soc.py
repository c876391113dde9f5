"""The SOC's side of SAFE-TAXI in a HIL run with the scripted SOC: the core's traffic
(:class:`safetaxi.core.traffic.Traffic`, what ``simulate`` and the real SOC run) watching the
aircraft, releasing their holds, re-planning the late ones, re-clearing a restarted one.

Every 0.1 s of scenario time it feeds the traffic the aircraft's positions and speeds (the
plant truth: what the SOC sees through the companions' telemetry, without its latency) and
sends what follows through each aircraft's scripted SOC link: a release command for each hold
released now, and again every ``RESEND_S`` for each one released and not yet passed (a lost
command or ACK costs at most that); after a re-plan, an amendment of each clearance.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

from .scenario_run import Plan, flight_plan_clearance

RESEND_S = 1.0


class TrafficSoc:
    """``aircraft``: by id, each with ``state`` (plant truth), ``system_id`` and ``op`` (its
    scripted SOC link: ``release``, ``amend``, ``set_clearance``, ``clearance``); ``arrived``:
    the aircraft the outcome monitor has seen arrive."""

    def __init__(self, plan: Plan, aircraft: Mapping[str, Any], arrived: Callable[[], set[str]]) -> None:
        assert plan.traffic is not None
        self.plan = plan
        self.traffic = plan.traffic
        self.aircraft = aircraft
        self.arrived = arrived
        self._next_resend = 0.0

    def update(self, t: float) -> None:
        """At scenario time t (the harness calls it on the 0.1 s grid)."""
        positions = {aid: a.state[:2] for aid, a in self.aircraft.items()}
        speeds = {aid: float(a.state[3]) for aid, a in self.aircraft.items()}
        up = self.traffic.observe(t, positions, speeds, self.arrived())
        if up.replanned:
            self._amend_all()
        for aid, indices in up.releases.items():
            for k in indices:
                self.aircraft[aid].op.release(k)
        if t >= self._next_resend - 1e-9:
            self._next_resend = t + RESEND_S
            for aid, a in self.aircraft.items():
                for k in self.traffic.released_ahead(aid):
                    a.op.release(k)

    def reclear(self, aid: str, t: float) -> Any:
        """A new clearance for an aircraft that lost its own (a restarted companion keeps
        nothing): everyone re-planned from now, the others' amended, this one's cleared anew
        from where it stands (the operator uploads it and approves it on request)."""
        speeds = {x: float(a.state[3]) for x, a in self.aircraft.items()}
        self.traffic.replan(t, speeds, self.arrived())
        self._amend_all(skip=aid)
        return flight_plan_clearance(self.plan, aid, self.aircraft[aid].op.clearance.clearance_id + 1)

    def _amend_all(self, skip: str = "") -> None:
        for aid, fp in self.traffic.flight_plans.items():
            op = self.aircraft[aid].op
            if aid == skip or op.clearance is None:
                continue
            old = op.clearance.clearance_id
            op.amend(flight_plan_clearance(self.plan, aid, old + 1, amends=old))


__all__ = ["TrafficSoc", "RESEND_S"]
