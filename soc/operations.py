"""The SOC's operations: the clearance queue, planning batches, operator
decisions and commands, alerts, and the audit trail of all of it.

Clearance queue, per aircraft (``ClearanceEntry.status``)::

    requested --(batch window)--> uploading --MISSION_ACK ok--> pending
        pending --Approve--> approved --state arrived--> arrived
        requested / uploading / pending --Deny--> denied
        any --Abort--> aborted;  upload refused / timed out --> failed
        pending / uploading, re-planned with a newer batch --> superseded
        approved (or failed, in the traffic), rerouted by an operator --> superseded, and
            a new entry: stopping (the aircraft held) --at rest, re-planned from there-->
            uploading --MISSION_ACK ok--> pending (resumed)
        stopping --not at rest in time, or no route / safe order from there--> failed

Clearance requests (COMMAND_LONG ARM_AUTHORIZATION_REQUEST) are answered:
``IN_PROGRESS`` while the entry waits for planning, upload or the operator;
``DENIED`` during ``deny_cooldown_s`` after a denial; a request of an
aircraft with an approved clearance that reports ``cleared`` again (the
approval ACK was lost) gets the approval again, one that reports ``ready``
(its clearance is gone: restart, abort) starts a new entry. A new entry is
audited once (``request``); its repeats are counted, not audited.

Planning batch: when the first request of a window is ``batch_window_s``
old, every ``requested`` aircraft is planned together into the traffic
(``planning.TrafficPlanner``): the aircraft already cleared keep their orders
and go first at their conflicts with the newcomers. A batch no order of
passing makes safe is refused: each entry ``failed`` with the reason, a
``refused`` alert naming the aircraft and the place, the request DENIED (it
asks again later and is planned again then).

In the loop (every ``TRAFFIC_PERIOD_S``): the traffic watches every cleared
aircraft's position and speed and releases its holds as the aircraft ahead of
it pass their gates (``COMMAND_LONG`` RELEASE, audited once; sent again every
``RELEASE_RESEND_S`` until the aircraft is past the hold); when it re-plans
(an aircraft late or early beyond the tolerance, a batch joining), every
clearance is amended: a new clearance with the same route from where the
aircraft is, new timing and holds, uploaded and taken by the aircraft without
a new approval -- the SOC's policy approves amendments (they keep every
order), audited as a ``plan`` row and a ``decision`` of ``auto``. A release
goes out only for a clearance of the plan in force; an aircraft whose
amendment is still on its way waits at its holds meanwhile. An amendment
whose upload timed out after the aircraft had asked for every item may have
been taken with only its MISSION_ACKs lost: the aircraft's telemetry names
the clearance it holds (``NAMED_VALUE_FLOAT`` ``clearance``), and once that is
the amendment, the SOC takes it as uploaded (audited, ``confirmed`` by
telemetry). Without that, every later amendment would amend a clearance the
aircraft no longer holds, be refused, and its releases would name the wrong
clearance: it would wait at its next hold for good.

Reroute (an operator's, on a layout): an aircraft not in the traffic, or whose
clearance is requested or pending, gets the new route and is planned along it
with the next batch. A cleared one (in the traffic: approved, or a rerouted
clearance that failed to go up) is re-planned at once on the route from where
it is expected to come to rest, the others keeping theirs (amended as after a
re-plan), and held. Once its telemetry says it is holding and at rest (what it
would still roll, v^2 / 2a, under a tenth of the goal tolerance), it is planned
again along the route from where it stands: where it stopped, not where it was
expected to (a harder or softer stop, a HOLD that came late). That clearance
is uploaded, and it is resumed once that is in (it does not move: it holds a
clearance not approved, and asks) and approved as a new clearance is. The HOLD
goes out again every ``RELEASE_RESEND_S`` until then. Refused (nothing
changed): no route, no safe order, not connected, in failsafe (the resume after
the upload would end it: an operator's resume does), an upload under way. Not at
rest within ``v / a + REST_MARGIN_S``, no route or no safe order from where it
stopped, or a failed upload: it stays held, its resume refused.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from safetaxi.core.coordination import Unresolvable
from safetaxi.wire.mavlink.clearance import ClearanceCodec, ClearanceError
from safetaxi.wire.mavlink.dialect import CMD_ARM_DISARM, CMD_PAUSE_CONTINUE, TaxiState, mavlink, state_name
from safetaxi.wire.mavlink.mission_transfer import MissionUploader, result_name
from safetaxi.wire.mavlink.signing import SigningStateStore

from .config import FormatError, SocConfig
from .db import AuditLog
from .fleet import AircraftTrack, Fleet, Limits, soc_heartbeat
from .gcs import GcsOutput
from .layout import AirfieldMap, load_map, next_holding_position
from .mavlink_endpoint import MavlinkEndpoint
from .planning import MAX_CLEARANCE_ID, Alert, Monitor, PlannedClearance, PlanResult, TrafficPlanner
from .refusals import CounterWatch, RefusalLog

log = logging.getLogger("soc")

ACTIVE = ("requested", "stopping", "uploading", "pending", "approved")
STATE_READY, STATE_CLEARED, STATE_HOLDING, STATE_ARRIVED, STATE_FAILSAFE = (
    s.code for s in (TaxiState.READY, TaxiState.CLEARED, TaxiState.HOLDING, TaxiState.ARRIVED, TaxiState.FAILSAFE))
# An aircraft asks for approval as soon as the upload completes, before its telemetry says
# "cleared": a request this soon after the upload, while it still reports "ready", is that ask.
TELEMETRY_LAG_S = 1.0
COMMANDS = ("approve", "deny", "hold", "resume", "abort")
AUTO_OPERATOR = "auto"  # the operator name of ``[planning] auto_approve`` decisions in the audit trail
TRAFFIC_PERIOD_S = 0.1  # the traffic watches the aircraft this often (their control period)
RELEASE_RESEND_S = 1.0  # a release not yet acted on (the aircraft not past its hold) goes out again
AMEND_RETRY_S = 2.0  # a failed amendment upload is tried again after this
REST_ROLL_SHARE = 0.1  # at rest: it would roll less than this share of the goal tolerance
REST_MARGIN_S = 5.0  # a rerouted aircraft is at rest within v / a + this of its hold, or its reroute fails
#: an aircraft with a value refused this recently has its position distrusted: no planning,
#: and the ``implausible`` alert stays raised
IMPLAUSIBLE_HOLD_S = 5.0
LOG_INTERVAL_S = 10.0  # a refused value of one aircraft and field is logged once per interval


class CommandError(Exception):
    def __init__(self, status: int, text: str) -> None:
        super().__init__(text)
        self.status = status


@dataclass
class ClearanceEntry:
    aircraft: str
    system_id: int
    requested_at: float  # Unix s
    status: str = "requested"
    planned: PlannedClearance | None = None
    repeats: int = 0
    batch_epoch: float | None = None
    decided_by: str = ""
    decided_at: float | None = None
    error: str = ""
    uploaded_at: float | None = None  # monotonic s: the aircraft accepted the upload (MISSION_ACK)
    start: tuple[float, float] | None = None  # ENU m: it asked from here, along its route (e.g. a restart)
    amending: bool = False  # an amendment of its clearance is being uploaded
    amend_after: float = 0.0  # monotonic s: no new amendment before (after a failed one)
    rerouted_by: str = ""  # the operator whose reroute of a cleared aircraft made it (held until it is in)
    reroute_to: str = ""  # that reroute's destination (a stand or holding position)
    held_at: float = 0.0  # monotonic s: the reroute's HOLD went out
    rest_by: float = 0.0  # monotonic s: at rest by then, or the reroute fails
    hold_again_at: float = 0.0  # monotonic s: its HOLD goes out again (a lost one), until at rest
    #: by clearance id: amendments whose upload timed out once every item was asked for (the
    #: aircraft may hold one: module text), until its telemetry says which or one goes up
    unconfirmed: dict[int, PlannedClearance] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        c = self.planned.clearance if self.planned else None
        return {"aircraft": self.aircraft, "system_id": self.system_id, "requested_at": self.requested_at,
                "status": self.status, "repeats": self.repeats, "decided_by": self.decided_by,
                "decided_at": self.decided_at, "error": self.error,
                "clearance_id": c.clearance_id if c else None,
                "epoch": c.epoch if c else None,
                "start": (c.epoch + c.waypoints[0].t) if c else None,
                "end": (c.epoch + c.waypoints[-1].t) if c else None,
                "slots": [[s.intersection_id, c.epoch + s.t_in, c.epoch + s.t_out] for s in c.slots] if c else []}


class SocCore:
    def __init__(self, cfg: SocConfig, *, airfield: AirfieldMap | None = None,
                 mono: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time) -> None:
        self.cfg = cfg
        self.mono, self.wall = mono, wall
        self.map = airfield or load_map(cfg.map.kind, cfg.map.path)
        routes = {a.id for a in self.map.scenario.aircraft}
        for i, a in enumerate(cfg.aircraft):
            if a.id not in routes:
                raise FormatError(cfg.source, f"aircraft[{i}].id", f"{a.id!r} has no route in the map "
                                  f"{str(cfg.map.path)!r} (routes: {', '.join(sorted(routes))})")
        self.gcs = GcsOutput(cfg.gcs, cfg.system_id) if cfg.gcs else None  # first: it may not resolve
        self.audit = AuditLog(cfg.database, clock=wall)
        self.store = SigningStateStore(cfg.signing_state_file)
        self.endpoint = MavlinkEndpoint(cfg.endpoint, soc_system=cfg.system_id, store=self.store,
                                        handler=self._on_message, clock=mono,
                                        forward=self.gcs.forward if self.gcs is not None else None)
        self.refusals = RefusalLog(self.audit, clock=wall)
        self._counters = CounterWatch()
        self._logged: dict[tuple[str, str], float] = {}
        self.fleet = Fleet(self.endpoint, cfg.geo, on_request=self._on_request, on_command_ack=self._on_ack,
                           on_text=self._on_text, clock=mono, obstacle_timeout_s=cfg.obstacle_timeout_s,
                           limits=Limits(self.map.bounds), on_implausible=self._on_implausible)
        for a in cfg.aircraft:
            self.fleet.add(a.id, a.system_id, a.key)
        self.planner = TrafficPlanner(self.map.scenario, {a.id: a.system_id for a in cfg.aircraft},
                                      start_delay_s=cfg.planning.start_delay_s)
        self.codec = ClearanceCodec(cfg.geo, self.map.bounds)
        self.monitor = Monitor(self.map.scenario, route_tolerance_m=cfg.alerts.route_tolerance_m,
                               slot_tolerance_s=cfg.alerts.slot_tolerance_s, link_timeout_s=cfg.link_timeout_s)
        # a scenario on a layout: each aircraft's route found there (a reroute replaces it) and
        # the taxiway graph a reroute is found on (built at the first)
        self.taxi_routes = {r.aircraft: r for r in self.map.scenario.taxi_routes}
        self._graph: Any = None
        self.entries: dict[str, ClearanceEntry] = {}
        self.history: list[ClearanceEntry] = []
        self.last_plan: PlanResult | None = None
        self.plans: list[PlanResult] = []
        self._batch_due: float | None = None
        last = self.audit.max_json_int("plan", "clearance_id")
        self._next_clearance_id = (last + 1) if last is not None else 1
        self._next_heartbeat = 0.0
        self._next_persist = 0.0
        self._next_monitor = 0.0
        self._next_traffic = 0.0
        self._next_resend = 0.0
        self.releases_sent = 0
        self.version = 0  # bumped on every change the console should see at once
        self.audit_listeners: list[Callable[[Any], None]] = []

    # ================================================================ inputs
    def _on_message(self, link: Any, msg: Any, now: float) -> None:
        self.fleet.handle(link, msg, now)

    def _on_text(self, tr: AircraftTrack, severity: int, text: str, now: float) -> None:
        if severity <= mavlink.MAV_SEVERITY_WARNING:
            self.version += 1

    def _on_implausible(self, tr: AircraftTrack, what: str, why: str) -> None:
        now, wall = self.mono(), self.wall()
        self.refusals.refuse("refused", f"aircraft {tr.id}", f"implausible {what}", aircraft=tr.id,
                             details={"what": what, "why": why})
        if now - self._logged.get((tr.id, what), -math.inf) >= LOG_INTERVAL_S:
            self._logged[(tr.id, what)] = now
            log.warning("aircraft %s: %s refused: %s (%d so far; logged once per %.0f s)", tr.id, what, why,
                        self.fleet.implausible[(tr.id, what)], LOG_INTERVAL_S)
        key = ("implausible", tr.id)
        if key not in self.monitor.active:
            al = Alert("implausible", tr.id, f"{what} refused: {why}", wall, {"what": what})
            self.monitor.active[key] = al
            self.audit.append("alert", aircraft=tr.id, details={"kind": "implausible", "text": al.text})
            self.version += 1

    def _position_distrusted(self, tr: AircraftTrack, now: float) -> bool:
        return tr.implausible_at is not None and now - tr.implausible_at < IMPLAUSIBLE_HOLD_S

    def _on_request(self, tr: AircraftTrack, msg: Any, now: float) -> None:
        wall = self.wall()
        if self._position_distrusted(tr, now):  # never plan for an aircraft we cannot place on the map
            self.fleet.answer_request(tr.id, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
            self.refusals.refuse("request", f"aircraft {tr.id}", "implausible telemetry", aircraft=tr.id,
                                 details={"answer": "temporarily rejected",
                                          "why": "its telemetry was refused in the last "
                                                 f"{IMPLAUSIBLE_HOLD_S:.0f} s (implausible values)"})
            return
        if int(round(float(msg.param1))) != tr.system_id:
            self.fleet.answer_request(tr.id, mavlink.MAV_RESULT_DENIED,
                                      reason=mavlink.MAV_ARM_AUTH_DENIED_REASON_INVALID_WAYPOINT)
            self.audit.append("request", aircraft=tr.id, details={
                "system_id": tr.system_id, "param1": float(msg.param1), "answer": "denied",
                "why": "param1 is not the sender's system id"})
            return
        cur = self.entries.get(tr.id)
        if cur is not None and cur.status == "denied":
            if cur.decided_at is not None and wall - cur.decided_at < self.cfg.planning.deny_cooldown_s:
                cur.repeats += 1
                self.fleet.answer_request(tr.id, mavlink.MAV_RESULT_DENIED,
                                          reason=mavlink.MAV_ARM_AUTH_DENIED_REASON_GENERIC)
                return
        elif cur is not None and cur.status in ("requested", "stopping", "uploading", "pending"):
            cur.repeats += 1
            self.fleet.answer_request(tr.id, mavlink.MAV_RESULT_IN_PROGRESS)
            return
        elif cur is not None and cur.status == "approved":
            # its telemetry still says ready (a first clearance) or holding (a reroute's: held
            # until the clearance was in, resumed then)
            just_uploaded = tr.state in (STATE_READY, STATE_HOLDING) and cur.uploaded_at is not None \
                and now - cur.uploaded_at <= TELEMETRY_LAG_S
            if (tr.state == STATE_CLEARED or just_uploaded) and cur.decided_at is not None \
                    and wall - cur.decided_at < self.cfg.planning.validity_s:
                cur.repeats += 1
                self.fleet.answer_request(tr.id, mavlink.MAV_RESULT_ACCEPTED, validity_s=self.cfg.planning.validity_s)
                self.audit.append("command", operator=cur.decided_by, aircraft=tr.id, details={
                    "command": "approve", "repeat": True, "clearance_id": cur.planned.clearance.clearance_id
                    if cur.planned else None, "why": "approval ACK presumably lost: aircraft still awaiting it"})
                return
            self._close(cur, "superseded", "the aircraft requested a new clearance")
        self._new_entry(tr, wall, now)

    def _new_entry(self, tr: AircraftTrack, wall: float, now: float) -> None:
        e = ClearanceEntry(tr.id, tr.system_id, wall)
        route_start = self.planner.specs[tr.id].waypoints[0]
        if tr.position is not None and \
                math.dist(tr.position, route_start) > self.cfg.alerts.route_tolerance_m:
            e.start = (float(tr.position[0]), float(tr.position[1]))  # not at the start: plan the rest
        self.entries[tr.id] = e
        self.history.append(e)
        self.audit.append("request", aircraft=tr.id, details={"system_id": tr.system_id,
                                                              "state": state_name(tr.state),
                                                              "from_position": e.start})
        self.fleet.answer_request(tr.id, mavlink.MAV_RESULT_IN_PROGRESS)
        if self._batch_due is None:
            self._batch_due = now + self.cfg.planning.batch_window_s
        self.version += 1

    def _on_ack(self, tr: AircraftTrack, msg: Any, now: float) -> None:
        cmd = int(msg.command)
        names = {CMD_PAUSE_CONTINUE: "hold/resume", CMD_ARM_DISARM: "abort"}
        if cmd not in names:
            return
        res = mavlink.enums["MAV_RESULT"].get(int(msg.result))
        self.audit.append("ack", aircraft=tr.id, details={
            "command": names[cmd], "command_id": cmd, "result": int(msg.result),
            "result_name": res.name if res else str(msg.result)})
        self.version += 1

    def _close(self, e: ClearanceEntry, status: str, why: str = "") -> None:
        e.status = status
        if why:
            e.error = why
        self.planner.forget(e.aircraft)
        self.fleet.uploads.pop(e.aircraft, None)
        self.version += 1

    # ============================================================== planning
    def plan_now(self) -> PlanResult | None:
        self._batch_due = None
        batch = [a for a, e in self.entries.items() if e.status == "requested"]
        if not batch:
            return None
        wall = self.wall()
        now = self.mono()
        try:
            result = self.planner.plan(batch, epoch=wall, first_clearance_id=self._next_clearance_id,
                                       starts={a: self.entries[a].start for a in batch if self.entries[a].start},
                                       speeds=self._speeds())
        except Unresolvable as exc:
            self._refuse_batch(batch, exc, wall)
            return None
        except Exception as exc:
            log.exception("planning failed")
            for a in batch:
                self.entries[a].status, self.entries[a].error = "failed", f"planning failed: {exc}"
                self.audit.append("alert", aircraft=a, details={"kind": "planning_failed", "error": str(exc)})
            return None
        self._next_clearance_id += len(result.clearances)
        self.last_plan = result
        self.plans = (self.plans + [result])[-10:]
        for a in batch:
            e = self.entries[a]
            pc = result.clearances[a]
            e.planned, e.batch_epoch, e.error = pc, result.epoch, ""
            self._audit_plan(e, pc, batch=sorted(batch), result=result)
            if self.monitor.clear("refused", a) is not None:
                self.audit.append("alert", aircraft=a, details={"kind": "refused", "cleared": True})
            self._upload(e, now)
        self.version += 1
        return result

    def _refuse_batch(self, batch: list[str], exc: Unresolvable, wall: float) -> None:
        """No safe order for the batch: each request refused with the reason (module text)."""
        where = [list(w) for w in exc.where]
        for a in batch:
            e = self.entries[a]
            e.status, e.error = "failed", f"refused: {exc.reason}"
            self.fleet.answer_request(a, mavlink.MAV_RESULT_DENIED, reason=mavlink.MAV_ARM_AUTH_DENIED_REASON_GENERIC)
            al = Alert("refused", a, f"no safe order of passing: {exc.reason}", wall,
                       {"aircraft": list(exc.aircraft), "where": where})
            if al.key not in self.monitor.active:
                self.monitor.active[al.key] = al
            self.audit.append("alert", aircraft=a, details={"kind": "refused", "reason": exc.reason,
                                                             "aircraft": list(exc.aircraft), "where": where})
        self.version += 1

    def _audit_plan(self, e: ClearanceEntry, pc: PlannedClearance, **extra: Any) -> None:
        c = pc.clearance
        result = extra.pop("result", None) or self.planner.last
        self.audit.append("plan", aircraft=e.aircraft, details={
            "clearance_id": c.clearance_id, "epoch": c.epoch, "amends": c.amends, "version": pc.version, **extra,
            "waypoints": [[w.east, w.north, w.t] for w in c.waypoints],
            "slots": [[self.map.scenario.intersections[s.intersection_id].id, s.t_in, s.t_out] for s in c.slots],
            "holds": [{"index": h.index, "at": [h.east, h.north], "t": h.t, "for": self._aircraft_of(h.leader)}
                      for h in c.holds],
            "passing_order": {s.id: s.order for s in result.schedules if e.aircraft in s.aircraft} if result else {}})

    def _aircraft_of(self, system_id: int) -> str:
        return next((a.id for a in self.cfg.aircraft if a.system_id == system_id), str(system_id))

    def _speeds(self) -> dict[str, float]:
        return {tr.id: float(tr.speed) for tr in self.fleet.tracks.values() if tr.speed is not None}

    # ============================================================== the traffic
    def _traffic_step(self, now: float, wall: float) -> None:
        """Releases, re-plans and amendments (module text)."""
        if self.planner.traffic is None:
            return
        self._come_to_rest(now, wall)
        self._confirm_amendments()
        positions = {tr.id: tr.position for tr in self.fleet.tracks.values()
                     if tr.position is not None and not self._position_distrusted(tr, now)}
        waiting = {a for a, e in self.entries.items() if e.status != "approved"}
        up = self.planner.observe(wall, positions, self._speeds(), waiting)
        if up.replanned:
            traffic = self.planner.traffic
            self.audit.append("system", details={
                "event": "replan", "version": traffic.version,
                "lateness_s": {a: round(v, 2) for a, v in up.lateness.items()},
                "retimed": sorted(a for a, fp in traffic.flight_plans.items() if fp.version == traffic.version)})
            self.last_plan = self.planner.last
            self.version += 1
        for a, indices in up.releases.items():
            for k in indices:
                if self._release(a, k):
                    e = self.entries[a]
                    self.audit.append("command", operator=AUTO_OPERATOR, aircraft=a, details={
                        "command": "release", "clearance_id": e.planned.clearance.clearance_id, "hold": k})
        if now >= self._next_resend:
            self._next_resend = now + RELEASE_RESEND_S
            for a in list(self.planner.traffic.flight_plans):
                for k in self.planner.traffic.released_ahead(a):
                    self._release(a, k)
        plans = self.planner.traffic.flight_plans  # a re-plan's amendments: the flight plans it changed
        for e in self.entries.values():
            if e.status in ("pending", "approved") and e.planned is not None and e.aircraft in plans \
                    and e.planned.version != plans[e.aircraft].version and not e.amending and now >= e.amend_after:
                self._amend(e, now, wall)

    def _take(self, e: ClearanceEntry) -> None:
        """The aircraft accepted the clearance: it acts on that plan (its holds are released)."""
        try:
            self.planner.traffic.take(e.aircraft, e.planned.version)
        except KeyError as exc:  # a plan too old to be kept: the next amendment brings it up to date
            log.warning("%s", exc)

    def _release(self, aircraft: str, hold: int) -> bool:
        """A release of a hold of the clearance the aircraft holds (module text)."""
        e = self.entries.get(aircraft)
        if e is None or e.planned is None or e.status not in ("pending", "approved"):
            return False
        self.releases_sent += 1
        return self.fleet.release(aircraft, e.planned.clearance.clearance_id, hold)

    def _amend(self, e: ClearanceEntry, now: float, wall: float) -> None:
        old = e.planned.clearance.clearance_id
        # timed from the traffic's time 0, as every plan is: an upload that goes up late (a retry,
        # a slow link) still carries the plan's times, none of them before its epoch
        pc = self.planner.clearance(e.aircraft, self._next_clearance_id % (MAX_CLEARANCE_ID + 1), self.planner.base,
                                    amends=old)
        self._next_clearance_id += 1
        self._audit_plan(e, pc, reason="re-plan")
        try:
            items = self.codec.encode(pc.clearance, now=wall)
        except ClearanceError as exc:
            e.amend_after = now + AMEND_RETRY_S
            self.audit.append("alert", aircraft=e.aircraft, details={"kind": "upload_failed", "error": str(exc)})
            return

        def done(up: MissionUploader) -> None:
            e.amending = False
            self.audit.append("upload", aircraft=e.aircraft, details={
                "clearance_id": pc.clearance.clearance_id, "amends": old, "result": result_name(up.result),
                "ok": up.done, "error": up.error, "items": len(up.items), "retries": up.retries})
            if up.done:
                self._amended(e, pc, "")
            else:
                e.amend_after = self.mono() + AMEND_RETRY_S
                if up.result is None and up.all_requested:
                    e.unconfirmed[pc.clearance.clearance_id] = pc
            self.version += 1

        if self.fleet.upload(e.aircraft, items, now, done):
            e.amending = True
        else:
            e.amend_after = now + AMEND_RETRY_S

    def _amended(self, e: ClearanceEntry, pc: PlannedClearance, confirmed: str) -> None:
        """The aircraft took the amendment ``pc`` (its upload's ACK, or ``confirmed`` so, e.g.
        by its telemetry): it acts on that plan now, if the entry still holds what it amends."""
        if self.entries.get(e.aircraft) is not e or e.planned is None \
                or e.planned.clearance.clearance_id != pc.clearance.amends:
            return
        e.planned = pc
        e.unconfirmed.clear()
        self._take(e)
        self.audit.append("decision", operator=AUTO_OPERATOR, aircraft=e.aircraft, details={
            "command": "amend", "clearance_id": pc.clearance.clearance_id, "amends": pc.clearance.amends,
            "policy": "an amendment keeps the route and every order: approved",
            **({"confirmed": confirmed} if confirmed else {})})

    def _confirm_amendments(self) -> None:
        """An amendment whose ACKs were lost, taken as uploaded once the aircraft's telemetry
        names it as the clearance it holds (module text)."""
        for e in list(self.entries.values()):
            if not e.unconfirmed:
                continue
            tr = self.fleet.by_id.get(e.aircraft)
            held = tr.values.get("clearance") if tr is not None else None
            if held is not None and held == int(held) and int(held) in e.unconfirmed:
                self._amended(e, e.unconfirmed[int(held)], "telemetry")
                self.version += 1

    def _upload(self, e: ClearanceEntry, now: float) -> None:
        assert e.planned is not None
        try:
            items = self.codec.encode(e.planned.clearance, now=self.wall())
        except ClearanceError as exc:
            e.status, e.error = "failed", str(exc)
            self.audit.append("alert", aircraft=e.aircraft, details={"kind": "upload_failed", "error": str(exc)})
            return
        cid = e.planned.clearance.clearance_id

        def done(up: MissionUploader) -> None:
            if self.entries.get(e.aircraft) is not e or e.planned is None or e.planned.clearance.clearance_id != cid:
                return
            ok = up.done
            self.audit.append("upload", aircraft=e.aircraft, details={
                "clearance_id": cid, "result": result_name(up.result), "ok": ok, "error": up.error,
                "items": len(up.items), "retries": up.retries})
            if ok:
                e.status, e.uploaded_at = "pending", self.mono()
                self._take(e)
                if e.rerouted_by:  # held for the reroute: resumed, it asks for the approval
                    sent = self.fleet.resume(e.aircraft)  # (not approved yet, so it does not move)
                    self.audit.append("command", operator=AUTO_OPERATOR, aircraft=e.aircraft, details={
                        "command": "resume", "clearance_id": cid, "sent": sent,
                        "why": f"the clearance of {e.rerouted_by}'s reroute is in: it asks for its approval"})
                if self.cfg.planning.auto_approve:
                    try:
                        self.command(AUTO_OPERATOR, e.aircraft, "approve")
                    except CommandError as exc:
                        log.warning("auto-approval of %s failed: %s", e.aircraft, exc)
            else:
                e.status, e.error = "failed", up.error or "upload failed"
                self.audit.append("alert", aircraft=e.aircraft, details={"kind": "upload_failed",
                                                                         "error": e.error})
            self.version += 1

        if not self.fleet.upload(e.aircraft, items, now, done):
            e.status, e.error = "failed", "aircraft not connected"
            return
        e.status = "uploading"

    # ============================================================== commands
    def command(self, operator: str, aircraft: str, what: str) -> dict[str, Any]:
        """An operator's command (already authorised). ``CommandError`` if it cannot be done."""
        if what not in COMMANDS:
            raise CommandError(400, f"unknown command {what!r}")
        tr = self.fleet.by_id.get(aircraft)
        if tr is None:
            raise CommandError(404, f"no aircraft {aircraft!r}")
        e = self.entries.get(aircraft)
        wall = self.wall()
        details: dict[str, Any] = {"command": what, "system_id": tr.system_id}
        if what in ("approve", "deny"):
            if e is None or (what == "approve" and e.status != "pending") or \
                    (what == "deny" and e.status not in ("requested", "uploading", "pending")):
                raise CommandError(409, f"{aircraft} has no clearance to {what}"
                                        + (f" (status {e.status})" if e else ""))
            c = e.planned.clearance if e.planned else None
            details["clearance_id"] = c.clearance_id if c else None
            if c is not None:
                details["late_s"] = max(0.0, wall - (c.epoch + c.waypoints[0].t))
            self.audit.append("decision", operator=operator, aircraft=aircraft, details=dict(details))
            if what == "approve":
                ok = self.fleet.answer_request(aircraft, mavlink.MAV_RESULT_ACCEPTED,
                                               validity_s=self.cfg.planning.validity_s)
                details["validity_s"] = self.cfg.planning.validity_s
            else:
                ok = self.fleet.answer_request(aircraft, mavlink.MAV_RESULT_DENIED,
                                               reason=mavlink.MAV_ARM_AUTH_DENIED_REASON_GENERIC)
            e.decided_by, e.decided_at = operator, wall
            if what == "approve":
                e.status = "approved"
            else:
                self._close(e, "denied")
        else:
            if what == "resume" and e is not None and e.rerouted_by and e.status in ("stopping", "uploading"):
                # resumed, it would go on along the route it is no longer planned on
                raise CommandError(409, f"{aircraft} is held for its reroute until the new clearance is in")
            if what == "resume" and e is not None and e.rerouted_by and e.status == "failed":
                # it holds the clearance it had, which the traffic no longer plans it on
                raise CommandError(409, f"{aircraft}'s rerouted clearance did not go up ({e.error}): it stays held; "
                                        "reroute it again or abort it")
            ok = {"hold": self.fleet.hold, "resume": self.fleet.resume, "abort": self.fleet.abort}[what](aircraft)
            if what == "abort" and e is not None and e.status in ACTIVE:
                self._close(e, "aborted", f"aborted by {operator}")
        details["sent"] = ok
        self.audit.append("command", operator=operator, aircraft=aircraft, details=details)
        self.version += 1
        if not ok:
            raise CommandError(409, f"{aircraft} is not connected: command not sent")
        return {"ok": True, "aircraft": aircraft, "command": what}

    # ============================================================== layout
    def _cleared(self, tr: AircraftTrack) -> dict[str, Any] | None:
        """An aircraft's route on the layout: its taxiways and the next holding point ahead."""
        r = self.taxi_routes.get(tr.id)
        if r is None:
            return None
        return {"taxiways": list(r.taxiways), "to": r.holding_positions[-1][0] if r.holding_positions and
                abs(r.holding_positions[-1][1] - r.length) < 1e-6 else None,
                "next_hold": next_holding_position(r, tr.position, self.cfg.alerts.route_tolerance_m)
                if tr.position else None}

    def reroute(self, operator: str, aircraft: str, to: str) -> dict[str, Any]:
        """An operator's reroute (already authorised): the route on the layout from where the
        aircraft stands to ``to`` (a stand or holding position) becomes its route. A clearance
        not yet approved is superseded and planned again along it in the next batch; a cleared
        aircraft (approved, taxiing) is re-planned along it at once (:meth:`_reroute_cleared`).
        Audited, refusals too; ``CommandError`` if it cannot be done (nothing changes then)."""
        from safetaxi.core.taxi_routing import NoRoute, RouteRequest, find_route
        from safetaxi.core.taxiway_graph import TaxiwayGraph

        tr = self.fleet.by_id.get(aircraft)
        if tr is None:
            raise CommandError(404, f"no aircraft {aircraft!r}")
        af = self.map.scenario.airfield
        if af is None:
            raise CommandError(409, "the map is no airport layout: nothing to route on")
        e = self.entries.get(aircraft)
        if e is not None and e.status in ("stopping", "uploading"):
            raise self._refuse_reroute(operator, aircraft, to, f"{aircraft}'s clearance is being "
                                       + ("uploaded" if e.status == "uploading" else "planned as it comes to rest")
                                       + ": reroute once it is in")
        if self._graph is None:
            self._graph = TaxiwayGraph(af)
        cleared = e is not None and e.status not in ("requested", "pending") and self.planner.in_traffic(aircraft)
        if cleared and e.planned is not None and tr.position is not None:
            start = self._stop_point(e, tr)
        else:
            start = tuple(tr.position[:2]) if tr.position is not None else self.planner.specs[aircraft].waypoints[0]
        try:
            r = find_route(self._graph, RouteRequest(aircraft, (float(start[0]), float(start[1])), to))
        except NoRoute as exc:
            raise self._refuse_reroute(operator, aircraft, to, str(exc)) from None
        if cleared:
            return self._reroute_cleared(operator, tr, e, r, to, start)
        wall, now = self.wall(), self.mono()
        superseded = e is not None and e.status in ("requested", "pending")
        if superseded:
            self._close(e, "superseded", f"rerouted by {operator}")
        try:
            self.planner.set_route(aircraft, r.points, r.holding_points())
        except ValueError as exc:
            raise CommandError(409, str(exc)) from None
        self.taxi_routes[aircraft] = r
        self.monitor.set_route(r)
        self.audit.append("command", operator=operator, aircraft=aircraft, details={
            "command": "reroute", "to": to, "via": list(r.taxiways), "length_m": round(r.length, 2),
            "from_position": [round(float(c), 3) for c in start], "superseded": superseded})
        if superseded:
            self._new_entry(tr, wall, now)  # planned again along the new route in the next batch
        self.version += 1
        return {"ok": True, "aircraft": aircraft, "command": "reroute", "to": to, "via": list(r.taxiways)}

    def _stop_point(self, e: ClearanceEntry, tr: AircraftTrack) -> tuple[float, float]:
        """Where a cleared aircraft comes to rest when held now (ENU m): its point on the route
        it is cleared along, v^2 / (2 a) further on (a: the planner's braking, m/s^2)."""
        route = e.planned.route
        s = float(route.project(np.asarray(tr.position[:2], float)))
        v = max(float(tr.speed or 0.0), 0.0)
        p = route.point_at(min(s + v * v / (2.0 * self.map.scenario.planner.accel), route.length))
        return float(p[0]), float(p[1])

    def _destination(self, r: Any) -> str | None:
        """The stand or holding position a route on the layout ends at."""
        g = self._graph
        return next((ref for ref, n in g.spot_node.items() if math.dist(g.pos[n], r.points[-1]) < 1e-3), None)

    def _refuse_reroute(self, operator: str, aircraft: str, to: str, why: str) -> CommandError:
        self.audit.append("command", operator=operator, aircraft=aircraft, details={
            "command": "reroute", "to": to, "refused": why})
        return CommandError(409, why)

    def _reroute_cleared(self, operator: str, tr: AircraftTrack, e: ClearanceEntry, r: Any, to: str,
                         start: tuple[float, float]) -> dict[str, Any]:
        """The reroute of an aircraft in the traffic (module text): the traffic re-planned with
        its new route from where it is expected to stop (the others keep theirs, re-timed,
        amended as after any re-plan) and the aircraft held; its clearance is planned once it is
        at rest (:meth:`_come_to_rest`). No safe order: refused, the clearance in force stays."""
        if tr.link.address is None:  # nothing could be held or uploaded: nothing is changed
            raise self._refuse_reroute(operator, tr.id, to, f"{tr.id} is not connected: the clearance in force stays")
        if tr.state == STATE_FAILSAFE:  # the resume that follows the upload must not be what ends it
            raise self._refuse_reroute(operator, tr.id, to, f"{tr.id} is in failsafe: an operator resumes it first; "
                                                            "the clearance in force stays")
        wall, now = self.wall(), self.mono()
        old = e.planned.clearance.clearance_id if e.planned is not None else None
        was = self.taxi_routes.get(tr.id)
        old_route = {"clearance_id": old, "status": e.status, "to": self._destination(was) if was is not None else None,
                     "via": list(was.taxiways) if was is not None else None}
        try:
            pc = self._plan_reroute(tr.id, r, wall)
        except Unresolvable as exc:
            raise self._refuse_reroute(operator, tr.id, to, f"no safe order of passing along the new route: "
                                       f"{exc.reason}; the clearance in force stays") from None
        except ValueError as exc:
            raise self._refuse_reroute(operator, tr.id, to, str(exc)) from None
        self.audit.append("command", operator=operator, aircraft=tr.id, details={
            "command": "reroute", "to": to, "via": list(r.taxiways), "length_m": round(r.length, 2),
            "from_position": [round(float(c), 3) for c in start], "superseded": True, "old": old_route,
            "new": {"to": to, "via": list(r.taxiways)}})
        e.status, e.error = "superseded", f"rerouted by {operator}"  # it stays in the traffic: no _close
        v = max(float(tr.speed or 0.0), 0.0)
        new = ClearanceEntry(tr.id, tr.system_id, wall, status="stopping", planned=pc, batch_epoch=pc.epoch,
                             start=start, rerouted_by=operator, reroute_to=to, held_at=now,
                             hold_again_at=now + RELEASE_RESEND_S,
                             rest_by=now + v / self.map.scenario.planner.accel + REST_MARGIN_S)
        self.entries[tr.id] = new
        self.history.append(new)
        self.taxi_routes[tr.id] = r
        self.monitor.set_route(r)
        self._audit_plan(new, pc, reason="reroute", operator=operator)
        sent = self.fleet.hold(tr.id)  # stopped before its new clearance goes up, until it is in
        self.audit.append("command", operator=operator, aircraft=tr.id, details={
            "command": "hold", "system_id": tr.system_id, "sent": sent,
            "why": "reroute: held until the new clearance is in"})
        self.version += 1
        return {"ok": True, "aircraft": tr.id, "command": "reroute", "to": to, "via": list(r.taxiways),
                "status": new.status, "replaces": old}

    def _plan_reroute(self, aircraft: str, r: Any, wall: float) -> PlannedClearance:
        """The traffic re-planned with ``aircraft`` on the layout route ``r`` (from its first
        point, at rest there): its new clearance. ``Unresolvable`` / ``ValueError`` as
        :meth:`TrafficPlanner.reroute` (nothing changes then)."""
        pc = self.planner.reroute(aircraft, r.points, epoch=wall, speeds=self._speeds(),
                                  holding_positions=r.holding_points(),
                                  clearance_id=self._next_clearance_id % (MAX_CLEARANCE_ID + 1))
        self._next_clearance_id += 1
        self.last_plan = self.planner.last
        return pc

    def _come_to_rest(self, now: float, wall: float) -> None:
        """Rerouted aircraft coming to rest (module text): at rest, planned from where they
        stand and uploaded; the HOLD sent again meanwhile; not at rest in time: failed."""
        from safetaxi.core.taxi_routing import NoRoute, RouteRequest, find_route

        sc = self.map.scenario
        for e in [e for e in self.entries.values() if e.status == "stopping"]:
            tr = self.fleet.by_id[e.aircraft]
            fresh = tr.last_position_at is not None and tr.last_position_at > e.held_at and tr.position is not None \
                and not self._position_distrusted(tr, now)  # never planned from a position it cannot be placed at
            if fresh and tr.state == STATE_HOLDING and tr.speed is not None \
                    and tr.speed ** 2 / (2.0 * sc.planner.accel) <= REST_ROLL_SHARE * sc.goal_tolerance:
                start = (float(tr.position[0]), float(tr.position[1]))
                try:
                    r = find_route(self._graph, RouteRequest(e.aircraft, start, e.reroute_to))
                    pc = self._plan_reroute(e.aircraft, r, wall)
                except (NoRoute, Unresolvable, ValueError) as exc:
                    self._reroute_failed(e, f"no reroute to {e.reroute_to} from where it stopped: "
                                            f"{exc.reason if isinstance(exc, Unresolvable) else exc}")
                    continue
                expected, e.planned, e.batch_epoch, e.start = e.start, pc, pc.epoch, start
                self.taxi_routes[e.aircraft] = r
                self.monitor.set_route(r)
                self._audit_plan(e, pc, reason="reroute: at rest", operator=e.rerouted_by,
                                 from_position=[round(c, 3) for c in start],
                                 off_expected_m=round(math.dist(start, expected), 3) if expected else None)
                self._upload(e, now)
                self.version += 1
            elif now >= e.rest_by:
                self._reroute_failed(e, f"not holding at rest {e.rest_by - e.held_at:.1f} s after its hold "
                                        f"(it reports {state_name(tr.state)})")
            elif now >= e.hold_again_at and tr.state != STATE_HOLDING:  # that HOLD lost
                e.hold_again_at = now + RELEASE_RESEND_S
                self.fleet.hold(e.aircraft)

    def _reroute_failed(self, e: ClearanceEntry, why: str) -> None:
        e.status, e.error = "failed", why
        self.audit.append("alert", aircraft=e.aircraft, details={"kind": "reroute_failed", "error": why})
        self.version += 1

    def hold_all(self, operator: str) -> dict[str, Any]:
        sent = {}
        for a in self.fleet.by_id:
            sent[a] = self.fleet.hold(a)
        self.audit.append("command", operator=operator, details={"command": "hold_all", "sent": sent})
        self.version += 1
        return {"ok": True, "sent": sent}

    # ================================================================ ticking
    def tick(self) -> None:
        now, wall = self.mono(), self.wall()
        if self.audit.pending:
            self.audit.retry()
        self.fleet.poll(now)
        if self._batch_due is not None and now >= self._batch_due:
            self.plan_now()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0 / self.cfg.heartbeat_hz
            self.fleet.heartbeat()
            if self.gcs is not None:
                self.gcs.send(soc_heartbeat())
        if now >= self._next_persist:
            self._next_persist = now + 0.1  # often, so each link's save falls near its own phase
            self.endpoint.persist(now)
        if now >= self._next_traffic:
            self._next_traffic = now + TRAFFIC_PERIOD_S
            self._traffic_step(now, wall)
        if now >= self._next_monitor:
            self._next_monitor = now + 0.2
            self._monitor(now, wall)
            self._link_refusals()
        self.refusals.flush(wall)

    def _link_refusals(self) -> None:
        """Refused MAVLink packets into the audit trail (aggregated): signing rejections per
        aircraft and reason, datagrams from unknown systems, garbage."""
        ep = self.endpoint
        for link in ep.links.values():
            source = f"aircraft {link.aircraft_id} (system {link.system_id})"
            for reason, total in link.policy.stats.rejected.items():
                n = self._counters.delta(source, reason.value, total)
                self.refusals.refuse("refused", source, f"mavlink {reason.value}", aircraft=link.aircraft_id, n=n,
                                     details={"what": "mavlink", "why": reason.value})
        for sysid, total in list(ep.unknown_system.items()):
            n = self._counters.delta(f"system {sysid}", "unknown", total)
            self.refusals.refuse("refused", f"system {sysid}", "mavlink from an unknown system", n=n,
                                 details={"what": "mavlink", "why": "unknown system id"})
        n = self._counters.delta("udp", "garbage", ep.garbage)
        self.refusals.refuse("refused", "udp", "not MAVLink", n=n, details={"what": "mavlink", "why": "garbage"})

    def _monitor(self, now: float, wall: float) -> None:
        self.fleet.tracked_obstacles(now)  # expiry, also while no console asks for snapshots
        for tr in self.fleet.tracks.values():
            if tr.critical_text and now > tr.critical_until:
                tr.critical_text = ""
            e = self.entries.get(tr.id)
            if e is not None and e.status == "approved" and tr.state == STATE_ARRIVED:
                self._close(e, "arrived")
                self.audit.append("system", aircraft=tr.id, details={"event": "arrived",
                                                                     "clearance_id": e.planned.clearance.clearance_id
                                                                     if e.planned else None})
        for tr in self.fleet.tracks.values():
            if ("implausible", tr.id) in self.monitor.active and not self._position_distrusted(tr, now):
                del self.monitor.active[("implausible", tr.id)]
                self.audit.append("alert", aircraft=tr.id, details={"kind": "implausible", "cleared": True})
                self.version += 1
        active = {a: e.planned for a, e in self.entries.items() if e.status == "approved" and e.planned}
        raised, cleared = self.monitor.evaluate(self.fleet.tracks.values(), active, wall, now)
        for al in raised:
            self.audit.append("alert", aircraft=al.aircraft, details={"kind": al.kind, "text": al.text, **al.details})
        for al in cleared:
            self.audit.append("alert", aircraft=al.aircraft, details={"kind": al.kind, "cleared": True})
        if raised or cleared:
            self.version += 1

    # ============================================================== snapshot
    def snapshot(self) -> dict[str, Any]:
        now, wall = self.mono(), self.wall()
        aircraft = []
        for tr in self.fleet.tracks.values():
            e = self.entries.get(tr.id)
            aircraft.append({
                "id": tr.id, "system_id": tr.system_id,
                "position": list(tr.position) if tr.position else None,
                "heading": tr.heading, "speed": tr.speed,
                "state": tr.state, "state_name": state_name(tr.state),
                "health": tr.health(now, self.cfg.link_timeout_s),
                "trail": [[p[0], p[1]] for p in tr.trail][-60:],
                "texts": [[t, s, x] for t, s, x in list(tr.texts)[-5:]],
                "clearance": e.to_json() if e else None,
                "cleared": self._cleared(tr),
                "route": (e.planned.route.points[:: max(1, len(e.planned.route.points) // 80)].round(3).tolist()
                          + [e.planned.route.points[-1].round(3).tolist()])
                if e and e.planned and e.status in ACTIVE else None,
            })
        plan = self.last_plan
        return {
            "time": wall, "version": self.version,
            "aircraft": aircraft,
            "tracked": [o.to_json(now) for o in self.fleet.tracked_obstacles(now)],
            "queue": [e.to_json() for e in self.entries.values()],
            "alerts": [a.to_json() for a in self.monitor.active.values()] + self._audit_alerts(wall),
            "schedule": None if plan is None else {"epoch": plan.epoch,
                                                   "intersections": [s.to_json() for s in plan.schedules]},
            "endpoint": {"port": self.endpoint.port if self.endpoint.transport else None,
                         "unknown_systems": dict(self.endpoint.unknown_system),
                         "adsb_ignored": self.fleet.adsb_ignored,
                         "gcs": self.gcs.stats() if self.gcs is not None else None},
        }

    def _audit_alerts(self, wall: float) -> list[dict[str, Any]]:
        a = self.audit
        if a.failure is None and not a.lost:
            return []
        return [{"kind": "audit_write_failed", "aircraft": "", "since": wall, "details": {"lost": a.lost},
                 "text": f"the audit trail cannot be written ({a.failure or 'rows lost'}): "
                         f"{len(a.pending)} row(s) kept in memory, {a.lost} lost; free disk space"}]

    def close(self) -> None:
        try:
            self.refusals.flush(force=True)
        except Exception:
            log.exception("cannot write the last refusal counts")
        self.endpoint.close()
        if self.gcs is not None:
            self.gcs.close()
        self.audit.close()


__all__ = ["SocCore", "ClearanceEntry", "CommandError", "COMMANDS", "AUTO_OPERATOR"]
