"""The scripted operator: the SOC's stand-in on one aircraft's SOC link.

Everything it sends is signed with the aircraft's key, from system 250
(``SOC_SYSTEM_ID``), component MISSIONPLANNER (190). It is driven by the
harness's time (:meth:`ScriptedOperator.step`), never by a wall clock:

* HEARTBEAT (MAV_TYPE_GCS) at 1 Hz (the companion's SOC-link watchdog);
* on a clearance request (``COMMAND_LONG`` ARM_AUTHORIZATION_REQUEST from the
  aircraft): if the current clearance is not on board yet, upload it with
  :class:`MissionUploader` (mission protocol); once the aircraft has
  accepted it, answer the next request with ``COMMAND_ACK`` ACCEPTED
  (the approval) -- or TEMPORARILY_REJECTED while a scripted ``deny`` is
  in force;
* scripted commands at given times (:class:`Action`): ``hold``, ``resume``,
  ``abort``, ``deny`` (until a later ``approve``), each logged with the
  aircraft's COMMAND_ACK;
* a new clearance (:meth:`set_clearance`, e.g. wait-and-go's crossing) is
  uploaded at once and approved on the request that follows; an amendment
  (:meth:`amend`, a re-plan of the clearance on board) is uploaded at once and
  needs no approval (one that fails leaves the aircraft the clearance it has:
  that one is on board again, and the next amendment waits ``AMEND_RETRY_S``,
  as the SOC's does; one that timed out after the aircraft asked for every item
  is taken as on board once the telemetry's ``clearance`` names it, its
  MISSION_ACKs lost, as the SOC does); a release (:meth:`release`) of a hold goes out at once;
* when the aircraft reports ``ready`` or ``waiting_for_mocap`` after it had
  accepted our clearance, that clearance is no longer on board (a restarted
  companion keeps nothing; an abort voids it): the operator asks ``replan``
  (the SOC's planner: the remaining route from where the aircraft is now)
  for a new one and uploads it, to be approved on the next request.

Faults: ``drop(direction, now)`` -> True drops a packet; ``delay(direction,
now)`` -> seconds to hold it (in order, :class:`hil.emulators.delay_line.DelayLine`).

It records what it saw: the aircraft's taxi state (NAMED_VALUE_FLOAT
``state``) with times, STATUSTEXTs, COMMAND_ACKs, and link counters.
"""
from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Optional

from safetaxi.constants import SOC_SYSTEM_ID
from safetaxi.wire.mavlink.clearance import ClearanceCodec, GeoReference, TaxiClearance
from safetaxi.wire.mavlink.dialect import (CMD_CLEARANCE_REQUEST, COMP_MISSIONPLANNER, COMP_ONBOARD_COMPUTER,
                                       abort_command, clearance_ack, hold_command, mavlink, release_command,
                                       resume_command, state_name)
from safetaxi.wire.mavlink.header import peek
from safetaxi.wire.mavlink.mission_transfer import MissionUploader
from safetaxi.wire.mavlink.signing import SigningPolicy
from safetaxi.wire.mavlink.url import parse_link_url

from .emulators.delay_line import DelayLine, send_due


AMEND_RETRY_S = 2.0  # s: after a failed amendment upload, the next one waits this long (the SOC's)
_MAX_DATAGRAM = 65535
#: the companion's telemetry the operator counts but does not read (message id -> name)
_COUNTED = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT",
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
            mavlink.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE", mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE: "ADSB_VEHICLE"}


class _Counted:
    """A counted packet (its type, from its header) on its way through the link's delay."""

    __slots__ = ("name",)

    def __init__(self, name: str) -> None:
        self.name = name

    def get_type(self) -> str:
        return self.name


@dataclass(frozen=True)
class Action:
    t: float  # scenario time, s
    kind: str  # hold | resume | abort | deny | approve
    tag: int = -1  # the caller's id for it (the harness: its fault index)


@dataclass
class OperatorStats:
    received: Counter = field(default_factory=Counter)
    sent: int = 0
    dropped_in: int = 0
    dropped_out: int = 0
    uploads_started: int = 0
    uploads_done: int = 0
    uploads_failed: int = 0
    approvals: int = 0
    rejections: int = 0


class ScriptedOperator:
    def __init__(self, aircraft_id: str, system_id: int, key: bytes, geo: GeoReference, *,
                 url: str = "udpin://127.0.0.1:0", actions: tuple[Action, ...] = (),
                 time_offset: float = 0.0, drop: Optional[Callable[[str, float], bool]] = None,
                 delay: Optional[Callable[[str, float], float]] = None,
                 replan: Optional[Callable[[], TaxiClearance]] = None, validity_s: int = 120) -> None:
        self.aircraft_id = aircraft_id
        self.system_id = int(system_id)
        self.codec = ClearanceCodec(geo)
        self.conn = parse_link_url(url).open(source_system=SOC_SYSTEM_ID, source_component=COMP_MISSIONPLANNER)
        self.conn.first_byte = False
        self.conn.mav.robust_parsing = True
        self.policy = SigningPolicy(bytes(key), link_name=f"soc-{aircraft_id}")
        self.policy.attach(self.conn)
        self.actions = sorted(actions, key=lambda a: a.t)
        self.time_offset = float(time_offset)  # harness time of scenario time 0
        self.drop = drop
        self.delay = delay
        self._in, self._out = DelayLine(), DelayLine()
        self.replan = replan
        self.validity_s = int(validity_s)
        self.stats = OperatorStats()
        self.now = 0.0
        self.clearance: Optional[TaxiClearance] = None
        self.uploader: Optional[MissionUploader] = None
        self.on_board = False  # the current clearance (or amendment) was accepted by the aircraft
        self._kept: Optional[TaxiClearance] = None  # the clearance on board while an amendment of it goes up
        self._unconfirmed: Optional[TaxiClearance] = None  # an amendment that timed out: maybe on board
        self.amend_after = -math.inf  # scenario s: no amendment before (one failed)
        self.accepted = False  # a clearance set by set_clearance was (its amendments need no approval)
        self.approved = False  # ... and approved by us
        self.denying = False
        self.states: list[tuple[float, int]] = []  # (scenario time, state code), changes only
        self.texts: list[tuple[float, str]] = []
        self.acks: list[tuple[float, int, int]] = []  # (scenario time, command, result)
        self.log: list[tuple[float, str]] = []
        self.performed: list[Action] = []  # scripted actions carried out (their command sent)
        self.replans = 0
        self.amendments = 0
        self.releases = 0
        self.heartbeats_seen = 0
        self.telemetry: Counter = Counter()
        self.last_values: dict[str, float] = {}
        self._next_hb: Optional[float] = None
        self._closed = False
        self._peer_known = False
        #: ``tap(direction, datagram)`` sees what the companion sent (before a fault drops it) and
        #: what went to it, as :class:`hil.mavlink_relay.MavlinkRelay`'s does (the recorder)
        self.tap: Optional[Callable[[str, bytes], None]] = None

    # ---------------------------------------------------------- helpers
    @property
    def port(self) -> int:
        return int(self.conn.port.getsockname()[1])

    @property
    def t(self) -> float:
        """Scenario time."""
        return self.now - self.time_offset

    @property
    def state(self) -> Optional[int]:
        return self.states[-1][1] if self.states else None

    def state_name(self) -> str:
        s = self.state
        return state_name(s)

    @property
    def sent_to_companion(self) -> int:
        return self.stats.sent

    def _write(self, msg: Any) -> None:
        self.conn.mav.send(msg)
        if self.tap is not None:
            self.tap("out", bytes(msg.get_msgbuf()))

    def send(self, msg: Any) -> bool:
        if self._closed or not self._peer_known:
            return False
        if self.drop is not None and self.drop("out", self.now):
            self.stats.dropped_out += 1
            return False
        self._out.push(self.now, self.delay("out", self.now) if self.delay else 0.0, msg)
        self._flush_out()
        return True

    def _flush_out(self) -> None:
        self.stats.sent += send_due(self._out, self.now, self._write)

    def _note(self, text: str) -> None:
        self.log.append((round(self.t, 3), text))

    def set_clearance(self, c: TaxiClearance) -> None:
        """Make ``c`` the clearance to upload (now, if the aircraft is reachable)."""
        self.clearance, self._kept, self._unconfirmed = c, None, None
        self.on_board = self.approved = self.accepted = False
        self.uploader = None
        self._start_upload()

    def amend(self, c: TaxiClearance) -> None:
        """Upload the amendment ``c`` of the clearance on board (now, if reachable); the
        aircraft takes it without a new approval; one that fails leaves it the clearance it has
        (amended again ``AMEND_RETRY_S`` later, as the SOC does)."""
        self._kept = self.clearance if self.on_board else self._kept
        self.clearance = c
        self.on_board = False
        self.uploader = None
        self.amendments += 1
        self._start_upload()

    def release(self, hold: int, clearance_id: int) -> bool:
        """Release hold ``hold`` of clearance ``clearance_id`` (the one on board)."""
        self.releases += 1
        return self.send(release_command(self.system_id, clearance_id, hold))

    def _start_upload(self) -> None:
        if self.clearance is None or not self._peer_known:
            return
        items = self.codec.encode(self.clearance)
        self.uploader = MissionUploader(items, target_system=self.system_id,
                                        target_component=COMP_ONBOARD_COMPUTER, timeout=0.5)
        self.stats.uploads_started += 1
        self._note(f"upload clearance {self.clearance.clearance_id}")
        for m in self.uploader.start(self.now):
            self.send(m)

    # ---------------------------------------------------------- the step
    def fileno(self) -> int:
        """Its socket (readable: a datagram waits for :meth:`step`)."""
        return self.conn.fd

    def step(self, now: float, arrived: bool = True) -> None:
        """Process what arrived (``arrived`` False: the caller polled the socket and nothing
        waits) and do what is due at ``now``."""
        self.now = float(now)
        for m in self._receive(arrived):
            self._handle(m)
        if self.uploader is not None:
            for m in self.uploader.poll(self.now):
                self.send(m)
            self._check_upload()
        while self.actions and self.t >= self.actions[0].t - 1e-9:
            self._act(self.actions.pop(0))
        if self._peer_known and (self._next_hb is None or self.now >= self._next_hb - 1e-9):
            self._next_hb = self.now + 1.0
            self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                        0, 0, mavlink.MAV_STATE_ACTIVE, 3))
        self._flush_out()  # what a link delay held until now

    def _datagrams(self) -> Iterator[bytes]:
        """What the companion sent, datagram by datagram, learning its address as pymavlink's
        ``udpin`` does (the replies go there)."""
        conn = self.conn
        while not self._closed:
            try:
                data, addr = conn.port.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:  # an ICMP error from an earlier send: the next one is data
                continue
            conn.clients.add(addr)
            conn.clients_last_alive[addr] = time.time()
            if self.tap is not None:
                self.tap("in", data)
            yield data

    def _receive(self, arrived: bool) -> list[Any]:
        out = []
        for data in self._datagrams() if arrived else ():
            head = peek(data)
            if head is not None and (head[1] != COMP_ONBOARD_COMPUTER or head[2] in _COUNTED):
                # not decoded: the autopilot's packets the companion routes here (the SOC side
                # deals with the companion) and telemetry only counted; Python's decoding of
                # every one was a tenth of the lockstep run. The drop draws are as for a decoded one.
                if self.drop is not None and self.drop("in", self.now):
                    self.stats.dropped_in += 1
                elif head[:2] == (self.system_id, COMP_ONBOARD_COMPUTER):
                    self._in.push(self.now, self.delay("in", self.now) if self.delay else 0.0,
                                  _Counted(_COUNTED[head[2]]))
                continue
            for m in self.conn.mav.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                if self.drop is not None and self.drop("in", self.now):
                    self.stats.dropped_in += 1
                    continue
                if m.get_srcSystem() != self.system_id or m.get_srcComponent() != COMP_ONBOARD_COMPUTER:
                    continue  # the SOC deals with the companion (its autopilot's routed packets aside)
                self._in.push(self.now, self.delay("in", self.now) if self.delay else 0.0, m)
        out.extend(self._in.pop_due(self.now))
        if out:
            self._peer_known = True
        return out

    def _check_upload(self) -> None:
        up = self.uploader
        if up is None:
            return
        if up.done:
            self.uploader, self._kept, self._unconfirmed = None, None, None
            self.on_board = self.accepted = True
            self.stats.uploads_done += 1
            self._note(f"clearance {self.clearance.clearance_id} accepted on board")
        elif up.failed:
            self.uploader = None
            self.stats.uploads_failed += 1
            self._note(f"upload failed: {up.error}")
            if self._kept is not None:  # an amendment: the aircraft acts on the clearance it had
                if up.result is None and up.all_requested:
                    self._unconfirmed = self.clearance
                self.clearance, self.on_board, self._kept = self._kept, True, None
                self.amend_after = self.t + AMEND_RETRY_S

    def _handle(self, m: Any) -> None:
        mtype = m.get_type()
        self.stats.received[mtype] += 1
        if mtype == "HEARTBEAT":
            self.heartbeats_seen += 1
        elif mtype == "NAMED_VALUE_FLOAT":
            name = m.name if isinstance(m.name, str) else m.name.decode(errors="replace")
            name = name.rstrip("\x00")
            self.last_values[name] = float(m.value)
            if name == "clearance" and self._unconfirmed is not None and self.uploader is None \
                    and m.value == self._unconfirmed.clearance_id and self.on_board:
                self.clearance, self._unconfirmed = self._unconfirmed, None
                self._note(f"clearance {self.clearance.clearance_id} on board (telemetry; its ACKs were lost)")
            if name == "state":
                code = int(round(m.value))
                if self.state != code:
                    self.states.append((round(self.t, 3), code))
                    if code in (0, 1) and self.accepted:
                        self._clearance_lost(code)
        elif mtype == "STATUSTEXT":
            text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
            self.texts.append((round(self.t, 3), text.rstrip("\x00")))
        elif mtype == "COMMAND_ACK":
            self.acks.append((round(self.t, 3), int(m.command), int(m.result)))
        elif mtype == "COMMAND_LONG":
            if int(m.command) == CMD_CLEARANCE_REQUEST and int(m.target_system) in (0, SOC_SYSTEM_ID):
                self._on_request(m)
        elif mtype.startswith("MISSION_") and self.uploader is not None:
            for out in self.uploader.handle(m, self.now):
                self.send(out)
            self._check_upload()
        if mtype in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "NAMED_VALUE_FLOAT"):
            self.telemetry[mtype] += 1

    def _clearance_lost(self, code: int) -> None:
        self._note(f"aircraft reports {state_name(code)}: clearance "
                   f"{self.clearance.clearance_id if self.clearance else '-'} no longer on board")
        self.on_board = self.approved = self.accepted = False
        if self.replan is not None:
            self.replans += 1
            self.set_clearance(self.replan())

    def _on_request(self, m: Any) -> None:
        if int(round(m.param1)) != self.system_id:
            return
        if self.denying:
            self.stats.rejections += 1
            self.send(clearance_ack(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, target_system=self.system_id,
                                    target_component=COMP_ONBOARD_COMPUTER))
            return
        if self.clearance is None:
            return
        if not self.accepted:
            if self.uploader is None:
                self._start_upload()
            return  # approve on the request that follows the accepted upload
        self.approved = True
        self.stats.approvals += 1
        self._note(f"approve clearance {self.clearance.clearance_id}")
        self.send(clearance_ack(mavlink.MAV_RESULT_ACCEPTED, target_system=self.system_id,
                                target_component=COMP_ONBOARD_COMPUTER, validity_s=self.validity_s))

    def _act(self, a: Action) -> None:
        self._note(a.kind)
        done = True
        if a.kind == "hold":
            done = self.send(hold_command(self.system_id))
        elif a.kind == "resume":
            done = self.send(resume_command(self.system_id))
        elif a.kind == "abort":
            done = self.send(abort_command(self.system_id))
        elif a.kind == "deny":
            self.denying = True
        elif a.kind == "approve":
            self.denying = False
        else:
            raise ValueError(f"unknown operator action {a.kind!r}")
        if done:
            self.performed.append(a)

    def summary(self) -> dict[str, Any]:
        s = self.stats
        return {"received": dict(sorted(s.received.items())), "sent": s.sent, "dropped_in": s.dropped_in,
                "dropped_out": s.dropped_out, "uploads": {"started": s.uploads_started, "done": s.uploads_done,
                                                          "failed": s.uploads_failed},
                "approvals": s.approvals, "rejections": s.rejections, "replans": self.replans,
                "amendments": self.amendments, "releases": self.releases,
                "delayed_in": self._in.delayed, "delayed_out": self._out.delayed,
                "signing_rejected": self.policy.stats.total_rejected,
                "states": [[t, state_name(c)] for t, c in self.states]}

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.conn.close()
            except Exception:
                pass


__all__ = ["ScriptedOperator", "Action"]
