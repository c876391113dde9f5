"""The SOC's side of SAFE-TAXI in a HIL run with the scripted SOC: the core's traffic
(:class:`safetaxi.core.traffic.Traffic`, what ``simulate`` and the real SOC run) watching the
aircraft, releasing their holds, re-planning the late ones, re-clearing a restarted one.

Every 0.1 s of scenario time it feeds the traffic the aircraft's positions and speeds (the
plant truth: what the SOC sees through the companions' telemetry, without its latency) and
sends what follows through each aircraft's scripted SOC link: a release command for each hold
released now, and again every ``RESEND_S`` for each one released and not yet passed (a lost
command or ACK costs at most that), for the clearance on board; an amendment of a clearance
on board made from an older plan than the one in force (one at a time; after one that failed,
``AMEND_RETRY_S`` later). A clearance the
aircraft accepted is the plan it acts on (:meth:`Traffic.take`).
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
        self.version_of = {(aid, c.clearance_id): self.traffic.flight_plans[aid].version
                           for aid, c in plan.clearances.items()}
        self.on_board: dict[str, int] = {}  # aircraft -> the id of the clearance it acts on

    def update(self, t: float) -> None:
        """At scenario time t (the harness calls it on the 0.1 s grid)."""
        for aid, a in self.aircraft.items():  # the clearances accepted since: the plans they act on
            c = a.op.clearance
            if a.op.on_board and c is not None and self.on_board.get(aid) != c.clearance_id:
                self.on_board[aid] = c.clearance_id
                self.traffic.take(aid, self.version_of[(aid, c.clearance_id)])
        positions = {aid: a.state[:2] for aid, a in self.aircraft.items()}
        speeds = {aid: float(a.state[3]) for aid, a in self.aircraft.items()}
        waiting = {aid for aid, a in self.aircraft.items() if not a.op.approved}
        up = self.traffic.observe(t, positions, speeds, self.arrived(), waiting)
        for aid, indices in up.releases.items():
            for k in indices:
                self._release(aid, k)
        if t >= self._next_resend - 1e-9:
            self._next_resend = t + RESEND_S
            for aid in self.aircraft:
                for k in self.traffic.released_ahead(aid):
                    self._release(aid, k)
        for aid, fp in self.traffic.flight_plans.items():
            a = self.aircraft[aid]
            if aid in self.on_board and a.op.uploader is None and a.op.on_board and t >= a.op.amend_after \
                    and self.version_of[(aid, self.on_board[aid])] != fp.version:
                self._amend(aid)

    def _release(self, aid: str, hold: int) -> None:
        if aid in self.on_board:
            self.aircraft[aid].op.release(hold, self.on_board[aid])

    def reclear(self, aid: str, t: float) -> Any:
        """A new clearance for an aircraft that lost its own (a restarted companion keeps
        nothing): it is timed again from where it stands, with the aircraft its new timing
        pushes back (those then amended), and cleared anew (the operator uploads it and
        approves it on request)."""
        speeds = {x: float(a.state[3]) for x, a in self.aircraft.items()}
        self.on_board.pop(aid, None)
        self.traffic.replan(t, speeds, self.arrived(), {aid})
        return self._clearance(aid)

    def _clearance(self, aid: str, amends: int | None = None) -> Any:
        cid = self.aircraft[aid].op.clearance.clearance_id + 1
        self.version_of[(aid, cid)] = self.traffic.flight_plans[aid].version
        return flight_plan_clearance(self.plan, aid, cid, amends=amends)

    def _amend(self, aid: str) -> None:
        op = self.aircraft[aid].op
        op.amend(self._clearance(aid, amends=op.clearance.clearance_id))


__all__ = ["TrafficSoc", "RESEND_S"]
