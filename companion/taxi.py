"""The taxi state machine (pure: no I/O; every method takes ``now`` on the
configured clock) and the clearance -> reference helper.

States (telemetry ``NAMED_VALUE_FLOAT state`` = the code in brackets)
---------------------------------------------------------------------
``waiting_for_mocap`` (0)  no fresh own pose
``ready`` (1)              pose OK, no clearance: clearance requests go out
``cleared`` (2)            a valid clearance is held; awaiting the operator's
                           approval or the route's start time (slot)
``taxiing`` (3)            following the cleared route
``holding`` (4)            stopped by HOLD, ABORT or a restart; waits for RESUME
``arrived`` (5)            reached the last waypoint
``failsafe`` (6)           stopped by a failsafe cause (latched, or while a
                           solver failure / missed deadline lasts)

The state is derived, by priority: failsafe latched > held > arrived >
taxiing / cleared (clearance held) > ready (pose OK) > waiting_for_mocap. The
aircraft moves only in ``taxiing``; in every other state the runtime sends the
safe command.

Which standard MAVLink message means what (see :mod:`safetaxi.wire.mavlink.dialect`)
------------------------------------------------------------------------------
* clearance request, companion -> SOC: ``COMMAND_LONG``
  ``MAV_CMD_ARM_AUTHORIZATION_REQUEST`` (3001), param1 = our system id; sent
  in ``ready`` and in ``cleared`` without approval, repeated every
  ``request_interval_s`` until answered.
* **approval**, SOC -> companion: ``COMMAND_ACK`` with ``command`` = 3001 and
  ``result`` = ``MAV_RESULT_ACCEPTED``, signed, from the SOC's system id,
  while one of our requests is outstanding. It approves the clearance held
  when it arrives or, if none is held yet, the first clearance accepted within
  its validity (``result_param2`` seconds; 0 -> ``approval_validity_s``).
  ``TEMPORARILY_REJECTED`` / ``DENIED`` are reported (STATUSTEXT) and the
  request is repeated later. An ACK with no request outstanding is ignored.
  Each clearance needs its own approval: a new upload replaces the old one
  and stops the aircraft until it is approved.
* clearance upload: the mission protocol (``MissionReceiver``,
  ``ClearanceCodec``); a clearance that does not decode or validate (route
  off the map, slot in the past, ...) is refused with ``MISSION_ACK`` error +
  STATUSTEXT and changes nothing here.
* HOLD ``DO_PAUSE_CONTINUE(0)``: always ``ACCEPTED``; stop now, keep the
  clearance and its approval.
* Leaving a failsafe after a mocap glitch (``mocap_stale``), one rule of two
  (``[failsafe] mocap_recover_frames``): 0 (the default) -- only an
  operator's RESUME ends it; N > 0 -- it also ends by itself once the own
  body has been seen in N consecutive good frames while the aircraft is at
  rest (the runtime tells :meth:`TaxiStateMachine.update` with
  ``mocap_recovered``), provided ``mocap_stale`` is the only latched cause and
  no cause is active; the aircraft then goes on with its approved clearance,
  its timing shifted as after a hold, and says so (STATUSTEXT).
* RESUME ``DO_PAUSE_CONTINUE(1)``: clears a hold or a latched failsafe:
  ``ACCEPTED``; ``TEMPORARILY_REJECTED`` while a failsafe cause is still
  active; ``ACCEPTED`` (no-op) while taxiing; ``DENIED`` otherwise (nothing to
  resume; a RESUME never stands in for the approval of a clearance).
* ABORT ``COMPONENT_ARM_DISARM(0)`` / ``DO_FLIGHTTERMINATION(1)``: always
  ``ACCEPTED``; stop, void the clearance and its approval, hold. After the
  operator's RESUME the aircraft is ``ready`` and requests a new clearance.

Restart: the runtime leaves a marker file while it runs; when it starts and
finds one (the previous run did not stop cleanly), the machine comes up
``holding`` (reason ``restart``). Nothing of a previous clearance or approval
is kept, so it never moves again without a fresh clearance and approval.

* RELEASE ``MAV_CMD_USER_3`` (clearance id, hold index): the aircraft ahead
  of it at that hold is past its gate: ``ACCEPTED`` (``result_param2`` = the
  index) for a hold of the clearance held, ``DENIED`` otherwise.
* amendment: an upload that amends the clearance held (a re-plan: the same
  route, new timing and holds) replaces it without a new approval, if its
  route lies on the one held; otherwise it is refused.

Holds and timing: the aircraft follows its reference through an order guard
(:class:`safetaxi.core.order_guard.OrderGuard`): it never passes a hold of
its clearance before the SOC released it; when the release has not come in
time the reference is re-timed to stop at the hold, and re-timed again to go
on once it comes. After a stop (hold, failsafe, a replaced clearance) and
after an approval that came after the route's start time, the reference is
re-timed from where the aircraft is, no earlier than planned at each hold,
so it goes on from where it stopped instead of racing to catch up. A late
start is reported (the SOC then re-plans).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from safetaxi.core.order_guard import GuardHold, OrderGuard
from safetaxi.core.planner import route_through
from safetaxi.core.reference import Reference, route_reference, timing_knots
from safetaxi.core.route import Route, eta
from safetaxi.files.companion_config import TaxiConfig as _CONFIG  # the defaults ([taxi])
from safetaxi.wire.mavlink.clearance import TaxiClearance
from safetaxi.wire.mavlink.dialect import TaxiCommand, TaxiState, mavlink
from safetaxi.wire.mavlink.flight_plan import guard_holds

from .failsafe import CAUSES, DEADLINE, MOCAP_STALE, SOLVER

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink.MAV_RESULT_DENIED
IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS

# Causes that keep the aircraft stopped until they are gone *and* an operator resumes.
# A solver failure or a missed step deadline stops it only while it lasts (safe stop),
# and the next good control step recovers: braking is often the right answer (another
# aircraft stopped ahead), and latching it would turn every such wait into a deadlock.
TRANSIENT_CAUSES = frozenset({SOLVER, DEADLINE})
LATCHING_CAUSES = frozenset(CAUSES) - TRANSIENT_CAUSES


@dataclass(frozen=True)
class Event:
    severity: int  # MAV_SEVERITY_*
    text: str


#: a start later than this after the route's start time is reported
LATE_START_S = 0.5
#: an amendment's waypoints must lie this close to the route held (m)
AMEND_TOLERANCE_M = 0.05
#: a timing knot this close to a hold (m) gives way to the hold's own knot
HOLD_KNOT_M = 0.05


@dataclass(frozen=True)
class PlannedRoute:
    """A clearance turned into what the controller follows (clock seconds)."""

    clearance: TaxiClearance
    reference: Reference
    route: Route
    t_start: float  # clock time of the first waypoint's planned time
    t_end: float  # clock time the reference comes to rest at the goal
    goal: np.ndarray  # (2,)
    holds: tuple[GuardHold, ...] = ()  # the clearance's holds on the route (arc length, clock time)
    speed: float = 0.5  # m/s: the timing law a re-timed reference follows
    accel: float = 0.5  # m/s^2


# ----------------------------------------------------- clearance -> reference
def clearance_route(clearance: TaxiClearance, *, length: float, phi_max: float) -> Route:
    """The cleared waypoints as the route the planner planned (``planner.route_through``)."""
    return route_through([(w.east, w.north) for w in clearance.waypoints], length, phi_max)


def clearance_reference(clearance: TaxiClearance, *, length: float, phi_max: float, speed: float,
                        accel: float, dt: float, clock_offset: float = 0.0) -> PlannedRoute:
    """Reference for a clearance, with the core's code.

    Geometry: the waypoints, corners rounded (:func:`clearance_route`).
    Timing: ``reference.timing_knots`` gives the ETA-law knots (s_k, t_k) at
    ``speed`` / ``accel``; they are then warped, piecewise linearly in ETA
    time, so that the knot at each waypoint's arc length falls on its planned
    time (``epoch + t_i``, Unix seconds, minus ``clock_offset`` = Unix time -
    clock time), and each hold's on its planned time too (a hold on an arc is
    no waypoint), each hold a knot itself; ``reference.route_reference`` fits
    the minimum-snap timing through them. The slots are not used for timing: the SOC derived the
    planned times from its resolved slots.
    """
    route = clearance_route(clearance, length=length, phi_max=phi_max)
    holds = guard_holds(clearance, route, clock_offset)
    s_wp = np.array([route.project(np.array([w.east, w.north])) for w in clearance.waypoints])
    s_wp[0], s_wp[-1] = 0.0, route.length
    s_wp = np.maximum.accumulate(s_wp)
    pairs = sorted([(float(x), clearance.epoch + w.t - clock_offset) for x, w in zip(s_wp, clearance.waypoints)]
                   + [(h.s, h.t_plan) for h in holds if 0.0 < h.s < route.length])
    s_wp = np.array([p[0] for p in pairs])
    planned = np.array([p[1] for p in pairs])
    # keep strictly increasing (arc, time) pairs for the warp
    keep = [0]
    for i in range(1, len(s_wp)):
        if s_wp[i] > s_wp[keep[-1]] + 1e-6 and planned[i] > planned[keep[-1]]:
            keep.append(i)
    if keep[-1] != len(s_wp) - 1:
        keep[-1] = len(s_wp) - 1
    s_wp, planned = s_wp[keep], planned[keep]
    s_k, t_eta = timing_knots(route, speed, accel, 0.0, [])
    eta_wp = eta(s_wp, speed, accel, 0.0)
    eta_wp[-1] = t_eta[-1]  # the goal knot includes the stop
    t_k = np.interp(t_eta, eta_wp, planned)
    # beyond the ends of the warp: keep ETA spacing
    t_k = np.where(t_eta > eta_wp[-1], planned[-1] + (t_eta - eta_wp[-1]), t_k)
    ok = np.concatenate([[True], np.diff(t_k) > 1e-6])
    s_k, t_k = s_k[ok], t_k[ok]
    # each hold a knot at its planned time: the reference is never early there (between knots
    # a curve may run ahead of the warp's line)
    at_holds = [(h.s, h.t_plan) for h in holds if 0.0 < h.s < route.length]
    if at_holds:
        s_h, t_h = np.array(at_holds).T
        near = np.min(np.abs(s_k[:, None] - s_h[None, :]), axis=1) <= HOLD_KNOT_M
        s_k, t_k = np.concatenate([s_k[~near], s_h]), np.concatenate([t_k[~near], t_h])
        order = np.argsort(s_k, kind="stable")
        s_k, t_k = s_k[order], t_k[order]
        ok = np.concatenate([[True], (np.diff(t_k) > 1e-6) & (np.diff(s_k) > 1e-6)])
        s_k, t_k = s_k[ok], t_k[ok]
    ref = route_reference(route, s_k, t_k, dt)
    return PlannedRoute(clearance, ref, route, float(t_k[0]), float(ref.t_end), route.points[-1].copy(),
                        tuple(holds), speed, accel)


def amended_route(current: PlannedRoute, clearance: TaxiClearance, *, clock_offset: float,
                  progress: float) -> PlannedRoute:
    """An amendment of the clearance held, on the route held: its holds found on that route from
    the aircraft's ``progress`` on. ``ValueError`` when it does not amend the one held or its
    route leaves the one held (a waypoint more than ``AMEND_TOLERANCE_M`` from it and from the
    corners it rounds, or another goal)."""
    held = current.clearance
    if clearance.amends is None or clearance.amends != held.clearance_id:
        raise ValueError(f"it amends clearance {clearance.amends}, the clearance held is {held.clearance_id}")
    route = current.route
    corners = np.array([[w.east, w.north] for w in held.waypoints])
    for k, w in enumerate(clearance.waypoints):
        p = np.array([w.east, w.north])
        d = float(np.linalg.norm(route.point_at(route.project(p)) - p))
        corner = float(np.min(np.linalg.norm(corners - p, axis=1)))  # a corner the route rounds
        if min(d, corner) > AMEND_TOLERANCE_M:
            raise ValueError(f"its waypoint {k} is {d:.2f} m off the route held")
    last = clearance.waypoints[-1]
    if float(np.hypot(last.east - current.goal[0], last.north - current.goal[1])) > AMEND_TOLERANCE_M:
        raise ValueError("it ends elsewhere than the route held")
    holds = tuple(guard_holds(clearance, route, clock_offset, s_from=max(progress - 0.5, 0.0)))
    return PlannedRoute(clearance, current.reference, route, current.t_start, current.t_end, current.goal,
                        holds, current.speed, current.accel)


# ---------------------------------------------------------------- machine
class TaxiStateMachine:
    def __init__(self, *, system_id: int, request_interval_s: float = _CONFIG.request_interval_s,
                 approval_validity_s: float = _CONFIG.approval_validity_s, restarted: bool = False,
                 now: float = 0.0) -> None:
        self.system_id = int(system_id)
        self.request_interval_s = float(request_interval_s)
        self.approval_validity_s = float(approval_validity_s)
        self.plan: PlannedRoute | None = None
        self.approved = False
        self.held = bool(restarted)
        self.hold_reason: str | None = "restart" if restarted else None
        self.arrived = False
        self.mocap_ok = False
        self.latched: set[str] = set()
        self.active_causes: frozenset[str] = frozenset()
        self.events: list[Event] = []
        self.requests_sent = 0
        self._request_outstanding = False
        self._last_request: float | None = None
        self._pending_approval_until: float | None = None
        self._started = False  # taxiing began on the current plan
        self.guard: OrderGuard | None = None  # the current plan's order guard
        self._retime = False  # re-time the reference from where the aircraft is, at the next step
        self._state = self._derive()
        self._last_now = now
        if restarted:
            self._event(mavlink.MAV_SEVERITY_WARNING, "restart: holding, needs new clearance")

    # ------------------------------------------------------------- helpers
    def _event(self, severity: int, text: str) -> None:
        self.events.append(Event(severity, text))

    def drain_events(self) -> list[Event]:
        out, self.events = self.events, []
        return out

    def _derive(self) -> TaxiState:
        if self.latched or (self.plan is not None and not self.arrived and self.active_causes - LATCHING_CAUSES):
            return TaxiState.FAILSAFE
        if self.held:
            return TaxiState.HOLDING
        if self.plan is not None:
            if self.arrived:
                return TaxiState.ARRIVED
            if self.approved and self.mocap_ok and self._due(self._last_now_or(0.0)):
                return TaxiState.TAXIING
            return TaxiState.CLEARED
        return TaxiState.READY if self.mocap_ok else TaxiState.WAITING_FOR_MOCAP

    def _last_now_or(self, default: float) -> float:
        return getattr(self, "_last_now", default)

    def _due(self, now: float) -> bool:
        return self.plan is not None and (self._started or now >= self.plan.t_start - 1e-9)

    @property
    def state(self) -> TaxiState:
        return self._state

    @property
    def moving(self) -> bool:
        return self._state is TaxiState.TAXIING

    def reference(self, now: float, s: float, v: float) -> Reference:
        """The reference to track from ``now`` (taxiing), the aircraft at arc length ``s`` of
        the route and speed ``v``: the guard's, re-timed first from (s, v) after a stop or a
        late start."""
        assert self.guard is not None
        if self._retime:
            self._retime = False
            return self.guard.retime(now, s, v)
        return self.guard.update(now)

    def holding_for(self) -> int | None:
        """The system id of the aircraft the guard is stopping for, or None."""
        g = self.guard
        if g is None or g.stopping_for is None or self.plan is None:
            return None
        return next((h.leader for h in self.plan.clearance.holds if h.index == g.stopping_for), None)

    def _refresh(self, now: float, why: str = "") -> None:
        self._last_now = now
        old = self._state
        new = self._derive()
        if new is old:
            return
        if new is TaxiState.TAXIING:
            if not self._started:
                self._started = True
                late = now - self.plan.t_start if self.plan is not None else 0.0
                if late > LATE_START_S:
                    self._retime = True
                    self._event(mavlink.MAV_SEVERITY_WARNING, f"started {late:.1f} s late: timing shifted")
            else:
                self._retime = True  # on again after a stop
        self._state = new
        sev = mavlink.MAV_SEVERITY_CRITICAL if new is TaxiState.FAILSAFE else mavlink.MAV_SEVERITY_NOTICE
        self._event(sev, f"{new.value}" + (f": {why}" if why else ""))

    # ------------------------------------------------------------- inputs
    def update(self, now: float, *, mocap_ok: bool, causes: Iterable[str] = (),
               at_goal: bool = False, mocap_recovered: bool = False) -> TaxiState:
        """Periodic update (every control step). ``mocap_recovered``: the rule for leaving a
        mocap failsafe by itself holds now (module text)."""
        self.mocap_ok = bool(mocap_ok)
        self.active_causes = frozenset(causes)
        why = ""
        if self.active_causes and self.plan is not None and not self.arrived:
            new = set(self.active_causes) - self.latched
            if new:
                self.latched |= new & LATCHING_CAUSES
                why = ", ".join(sorted(new))
        if mocap_recovered and mocap_ok and self.latched == {MOCAP_STALE} and not self.active_causes:
            self.latched.clear()
            why = "mocap back: failsafe cleared"
            self._event(mavlink.MAV_SEVERITY_NOTICE, "mocap good again while at rest: leaving failsafe")
        if self._pending_approval_until is not None and now > self._pending_approval_until:
            self._pending_approval_until = None
            self._event(mavlink.MAV_SEVERITY_WARNING, "approval expired before a clearance came")
        if at_goal and self._state is TaxiState.TAXIING:
            self.arrived = True
            why = why or "goal reached"
        self._refresh(now, why)
        return self._state

    def request_due(self, now: float) -> bool:
        """Whether to send a clearance request now (call once per step; it
        records the send when it says yes)."""
        wants = (not self.latched and not self.held and self.mocap_ok and not self.arrived
                 and not self.approved and self._pending_approval_until is None)
        if not wants:
            return False
        if self._last_request is not None and now - self._last_request < self.request_interval_s:
            return False
        self._last_request = now
        self._request_outstanding = True
        self.requests_sent += 1
        return True

    def on_clearance_ack(self, result: int, validity_s: float, now: float) -> None:
        """COMMAND_ACK(3001) from the SOC."""
        if not self._request_outstanding:
            self._event(mavlink.MAV_SEVERITY_WARNING, "clearance ACK without a request: ignored")
            return
        if result == IN_PROGRESS:
            return
        self._request_outstanding = False
        if result == ACCEPTED:
            if self.plan is not None and not self.approved and not self.arrived:
                self.approved = True
                self._event(mavlink.MAV_SEVERITY_NOTICE, f"clearance {self.plan.clearance.clearance_id} approved")
            else:
                v = validity_s if validity_s > 0 else self.approval_validity_s
                self._pending_approval_until = now + v
                self._event(mavlink.MAV_SEVERITY_INFO, f"approval received, awaiting clearance ({v:.0f} s)")
        else:
            name = {TEMPORARILY_REJECTED: "temporarily rejected", DENIED: "denied"}.get(result, f"result {result}")
            self._event(mavlink.MAV_SEVERITY_WARNING, f"clearance request {name}")
        self._refresh(now)

    def on_clearance(self, plan: PlannedRoute, now: float) -> None:
        """A clearance passed decoding and validation (the MISSION_ACK is ACCEPTED)."""
        was_moving = self._state is TaxiState.TAXIING
        self.plan = plan
        self.guard = OrderGuard(plan.route, plan.reference, plan.holds, plan.speed, plan.accel, plan.reference.dt)
        self.arrived = False
        self._started = False
        self._retime = False
        cid = plan.clearance.clearance_id
        if self._pending_approval_until is not None and now <= self._pending_approval_until:
            self.approved = True
            self._pending_approval_until = None
            self._event(mavlink.MAV_SEVERITY_NOTICE, f"clearance {cid} received, approved")
        else:
            self.approved = False
            self._last_request = None  # ask for approval at once
            self._event(mavlink.MAV_SEVERITY_NOTICE,
                        f"clearance {cid} received{': stopping, ' if was_moving else ', '}awaiting approval")
        self._refresh(now)

    def on_amendment(self, plan: PlannedRoute, now: float, s: float, v: float) -> None:
        """An amendment of the clearance held (:func:`amended_route`): its holds replace the
        held ones and the reference is re-timed from (s, v); the approval stands."""
        assert self.guard is not None
        old = self.plan.clearance.clearance_id if self.plan is not None else None
        self.plan = plan
        if self._state is TaxiState.TAXIING:
            self.guard.retime(now, s, v, plan.holds)
        else:  # re-timed when it goes on
            self.guard.holds, self.guard.released, self.guard.stopping_for = list(plan.holds), set(), None
            self._retime = self._started
        self._event(mavlink.MAV_SEVERITY_INFO, f"clearance {plan.clearance.clearance_id} amends {old}: re-timed")
        self._refresh(now)

    def on_release(self, clearance_id: int, hold: int, now: float) -> tuple[int, str]:
        """RELEASE of a hold; returns (MAV_RESULT, reason text)."""
        if self.plan is None or self.guard is None or self.plan.clearance.clearance_id != clearance_id:
            held = self.plan.clearance.clearance_id if self.plan is not None else None
            return DENIED, f"release for clearance {clearance_id}, the clearance held is {held}"
        if hold not in {h.index for h in self.plan.holds}:
            return DENIED, f"clearance {clearance_id} has no hold {hold}"
        self.guard.release(hold)
        return ACCEPTED, f"hold {hold} released"

    def on_command(self, kind: TaxiCommand, now: float) -> tuple[int, str]:
        """HOLD / RESUME / ABORT; returns (MAV_RESULT, reason text)."""
        if kind is TaxiCommand.HOLD:
            self.held, self.hold_reason = True, "hold"
            self._refresh(now, "operator hold")
            return ACCEPTED, "holding"
        if kind is TaxiCommand.ABORT:
            self.held, self.hold_reason = True, "abort"
            self.plan, self.guard, self.approved, self.arrived = None, None, False, False
            self._pending_approval_until = None
            self._request_outstanding = False
            self._started = False
            self._refresh(now, "abort: clearance void")
            return ACCEPTED, "aborted"
        if kind is TaxiCommand.RESUME:
            if self.latched:
                if self.active_causes:
                    return TEMPORARILY_REJECTED, "failsafe active: " + ", ".join(sorted(self.active_causes))
                cleared = ", ".join(sorted(self.latched))
                self.latched.clear()
                self.held, self.hold_reason = False, None
                self._refresh(now, f"resumed after {cleared}")
                return ACCEPTED, "resumed"
            if self.held:
                self.held, self.hold_reason = False, None
                self._refresh(now, "operator resume")
                return ACCEPTED, "resumed"
            if self._state is TaxiState.TAXIING:
                return ACCEPTED, "already taxiing"
            if self._state is TaxiState.CLEARED and not self.approved:
                return DENIED, "clearance not approved"
            return DENIED, "nothing to resume"
        return DENIED, f"{kind.value} is not a command for the aircraft"


__all__ = ["TaxiState", "Event", "PlannedRoute", "clearance_route", "clearance_reference", "amended_route",
           "TaxiStateMachine", "ACCEPTED", "TEMPORARILY_REJECTED", "DENIED", "LATE_START_S", "AMEND_TOLERANCE_M"]
