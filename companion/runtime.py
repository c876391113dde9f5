"""The companion's event loop: mocap -> estimator -> taxi logic (order guard) -> MPC ->
safety net -> calibration -> actuators, with the FC and SOC MAVLink links.

One :class:`Companion` per process. All decisions happen in :meth:`Companion.step`
(``now`` on the configured clock), in a fixed order:

1. MAVLink input: every waiting message of the FC link, then of the SOC link
   (mocap samples have already reached the estimator through the ``qtm_rt``
   client's callbacks; in lockstep, the frames that arrived since the last TICK
   are taken in just before, on the TICK's time);
2. the control step, when due (every ``controller.dt`` = 0.1 s): failsafe
   causes, taxi state, clearance request, then either the MPC command on the
   order guard's reference (checked by the core's safety net,
   :mod:`safetaxi.core.safety_net`, mapped by the calibration) or the safe
   command; every step sends one actuator command;
3. ODOMETRY to the FC, telemetry to the SOC, ADSB_VEHICLE for each tracked
   obstacle (``[telemetry] obstacle_hz``), heartbeats (1 Hz), STATUSTEXT for
   events; signing-state persistence; flight-log flush.

Clocks (``[clock] source``):

* ``monotonic``: wall time; the loop wakes on mocap frames, on MAVLink input
  and at least every 10 ms, and runs ``step(clock.now())``.
* ``lockstep://HOST:PORT``: :mod:`safetaxi.wire.lockstep`. The clock moves only
  on TICKs; each TICK lets the asyncio loop deliver pending mocap bytes, runs
  one ``step`` at the TICK's time, then answers DONE with :meth:`Companion.next_due`
  (the harness skips the TICKs before it that bring no MAVLink). Simulation time
  is on the Unix time scale, so clearance times compare with it directly.

Stopping: SIGTERM / SIGINT -> the safe command is sent, a STATUSTEXT goes to
the SOC, the links persist their signing state, the flight log is closed,
the restart marker is removed; exit status 0.

Restart marker: ``<state dir>/<aircraft id>.running`` exists while the
process runs; found at start-up, it means the previous run did not stop
cleanly (crash, kill, power loss) and the taxi state machine comes up holding.
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import signal
import time
from collections import Counter
from typing import Any

import numpy as np

from .calibration import Calibration
from safetaxi.clock import MonotonicClock
from .config import CompanionConfig
from .estimator import StateEstimator
from .failsafe import ACTUATOR, FailsafeMonitor
from safetaxi.heap import freeze_startup_heap
from safetaxi.wire.lockstep import LockstepFollower, SimClock
from .links import FcStatus, MavLink
from safetaxi.wire.mavlink.telemetry import (StatusText, adsb_vehicle, attitude, command_ack, global_position_int,
                                             gps_global_origin, heartbeat, local_position_ned,
                                             message_interval_command, named_value_float, odometry, text_of)
from safetaxi.wire.mavlink.clearance import ClearanceCodec, ClearanceError, TaxiClearance
from safetaxi.wire.mavlink.dialect import (CMD_CLEARANCE_REQUEST, COMP_AUTOPILOT, COMP_ONBOARD_COMPUTER, TaxiCommand,
                              classify_command, clearance_request_command, mavlink)
from safetaxi.wire.mavlink.routing import RoutingTable, target_of
from safetaxi.files.foxglove_scene import horizon_entity, obstacle_entity
from safetaxi.wire.mavlink.mission_transfer import MissionReceiver
from safetaxi.wire.mavlink.signing import SigningStateStore, fc_link_whitelist
from safetaxi.core.controller import MpcController
from safetaxi.core.mpc import Status
from safetaxi.core.model import predict_constant_velocity
from safetaxi.core.order_guard import project_near
from safetaxi.core.safety_net import Body, SafetyNet
from .taxi import PlannedRoute, TaxiState, TaxiStateMachine, amended_route, clearance_reference

log = logging.getLogger("companion")

MONOTONIC_POLL_S = 0.01
HEARTBEAT_PERIOD_S = 1.0
MOCAP_RETRY_S = 1.0
ARRIVED_SPEED = 0.05  # m/s
FC_SETUP_RETRY_S = 5.0
SCENE_LIFETIME_S = 0.3  # three control steps: a horizon no longer re-sent disappears
#: the autopilot's telemetry streams: routed to the SOC and every GCS, not copied to the flight
#: log packet by packet (the SOC's and the harness's recordings have them)
ROUTED_STREAMS = frozenset({"SYS_STATUS", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "VFR_HUD",
                            "SERVO_OUTPUT_RAW", "RC_CHANNELS", "HOME_POSITION", "EKF_STATUS_REPORT",
                            "GPS_RAW_INT", "BATTERY_STATUS", "POWER_STATUS", "MEMINFO", "SYSTEM_TIME"})


def clearance_plan(cfg: CompanionConfig, clearance: TaxiClearance, clock_offset: float) -> PlannedRoute:
    """The reference for a clearance with this aircraft's parameters."""
    p = cfg.controller.params
    return clearance_reference(clearance, length=cfg.aircraft.length, phi_max=p.phi_max,
                               speed=min(cfg.aircraft.speed, p.v_max), accel=cfg.aircraft.accel,
                               dt=p.dt, clock_offset=clock_offset)


#: outgoing streams not copied to the flight log's /mavlink/<link>/out: their content is
#: logged once already (/status, /location, /poses, /mocap), and logging each packet
#: (~130 a second) cost about a quarter of the companion's CPU
STREAMED = frozenset({"HEARTBEAT", "ODOMETRY", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE",
                      "NAMED_VALUE_FLOAT", "ADSB_VEHICLE"})


class Companion:
    def __init__(self, cfg: CompanionConfig, *, clock: Any = None) -> None:
        self.cfg = cfg
        a = cfg.aircraft
        self.lockstep = cfg.clock.lockstep
        if clock is not None:
            self.clock = clock
        else:
            self.clock = SimClock() if self.lockstep else MonotonicClock()
        #: Unix time = clock time + unix_offset (lockstep time is Unix time already)
        self.unix_offset = 0.0 if self.lockstep else time.time() - self.clock.now()
        self.params = cfg.controller.params
        self.dt = self.params.dt
        self.estimator = StateEstimator(cfg.links.mocap.body, dict(cfg.obstacles))
        #: a track older than this is neither avoided by the controller nor reported to the SOC
        self.obstacle_max_age = cfg.failsafe.mocap_timeout_s * 3
        self.calibration = Calibration(offset=cfg.calibration.throttle_offset,
                                       gain_v=cfg.calibration.gain_v, gain_a=cfg.calibration.gain_a,
                                       rudder_travel_rad=cfg.calibration.rudder_travel_rad,
                                       rudder_sign=cfg.calibration.rudder_sign, dt=self.dt)
        self.controller = MpcController(self.params, a.length, cfg.controller.capacity)
        fs = cfg.failsafe
        # the net predicts braking as the aircraft brakes (coasting at idle), never harder
        idle = self.calibration.idle_deceleration()
        self.net = SafetyNet(length=a.length, d_safe=self.params.d_safe, dt=self.dt, beta_max=self.params.beta_max,
                             horizon_s=fs.ra_horizon_s, margin=fs.ra_margin_m,
                             brake_decel=idle[0] if idle else None, brake_drag=idle[1] if idle else 0.0,
                             latency_s=fs.ra_latency_s)
        self.peers = frozenset(a.peers)  # tracked bodies that are aircraft: they brake too
        self.progress = 0.0  # m along the route held: the projection of the own position, only growing
        self.codec = ClearanceCodec(cfg.geo, cfg.map)
        self.status = StatusText()
        self.events: Counter[str] = Counter()
        self.marker = cfg.signing.state_file.parent / f"{a.id}.running"
        self.restarted = self.marker.exists()
        # set in start()
        self.fc: MavLink | None = None
        self.soc: MavLink | None = None
        self.fc_status = FcStatus(cfg.aircraft.system_id)
        #: MAVLink routing between the links (safetaxi.wire.mavlink.routing): the autopilot's
        #: packets reach the SOC and every GCS, theirs addressed to it reach it
        self.router = RoutingTable(cfg.aircraft.system_id, COMP_ONBOARD_COMPUTER)
        self.links: list[MavLink] = []
        self.gcs: list[MavLink] = []
        self.forward_errors = 0
        self._fc_setup_at: float | None = None
        self.fc_origin_confirmed = False
        self._early_texts: list[tuple[str, str]] = []
        self.actuators: Any = None
        self.flightlog: Any = None
        self.mocap: Any = None
        self.monitor: FailsafeMonitor | None = None
        self.taxi: TaxiStateMachine | None = None
        self.receiver: MissionReceiver | None = None
        self.t_start = 0.0
        self._next_control: float | None = None
        self._deadlines: dict[str, float] = {}
        self._heading_prev: dict[str, tuple[float, float]] = {}
        self.last_solve_ms = math.nan
        self.last_min_h = math.nan
        self.last_source = ""
        self.last_command = (0.0, 0.0)
        self.control_steps = 0
        self._last_rejected = 0
        self._last_reject_text = -math.inf
        self._stop: asyncio.Event | None = None
        self._wake: asyncio.Event | None = None
        self._closed = False
        self._started_ok = False

    # =============================================================== set-up
    def start(self) -> None:
        """Open everything except mocap (asyncio: :meth:`run`)."""
        cfg = self.cfg
        now = self.clock.now()
        self.t_start = now
        self.marker.parent.mkdir(parents=True, exist_ok=True)
        self.marker.write_text(f"{os.getpid()}\n")
        try:
            from safetaxi.files.flightlog import FlightLog

            self.flightlog = FlightLog(cfg.log.dir, cfg.log.max_bytes, self.clock, name=cfg.aircraft.id,
                                       unix_offset=self.unix_offset)
        except ImportError:
            self.flightlog = None
        store = SigningStateStore(cfg.signing.state_file)
        sysid = cfg.aircraft.system_id
        if cfg.links.fc is not None:
            self.fc = MavLink("fc", cfg.links.fc, system_id=sysid, key=cfg.signing.key,
                              state_store=store, whitelist=fc_link_whitelist(sysid), link_id=2)
            self.fc.open()
            self.links.append(self.fc)
        self.soc = MavLink("soc", cfg.links.soc, system_id=sysid, key=cfg.signing.key,
                           state_store=store, whitelist=(), link_id=1)
        self.soc.open()
        self.links.append(self.soc)
        for i, url in enumerate(cfg.links.gcs):
            g = MavLink(f"gcs{i}", url, system_id=sysid, key=cfg.signing.key, state_store=store, whitelist=(),
                        link_id=3 + i)
            g.open()
            self.gcs.append(g)
            self.links.append(g)
        for link in self.links:
            # the SOC tells aircraft apart by system id: its link carries this system's packets only
            self.router.add_link(link.name, only_system=sysid if link is self.soc else None)
        from .actuators import open_actuators

        deps = ({"connection": self.fc.conn, "target_system": sysid, "clock": self.clock}
                if cfg.links.actuators.scheme == "mavlink-rc" else {})
        self.actuators = open_actuators(cfg.links.actuators, **deps)
        self.actuators.send_safe()
        if not self.lockstep:
            self._start_clock(now)  # in lockstep: at the first TICK, when the clock has a time
        self.receiver = MissionReceiver(own_system=sysid, own_component=COMP_ONBOARD_COMPUTER,
                                        validator=self._validate_clearance, on_accept=self._on_clearance)
        from .mocap import QtmClient

        self.mocap = QtmClient(cfg.links.mocap, self.estimator, clock=self.clock, on_frame=self._on_frame,
                               deferred=self.lockstep)
        self._warm_up()
        self._started_ok = True
        self._log_text(f"companion {cfg.aircraft.id} (system {sysid}) started"
                       + (" after an unclean stop: holding" if self.restarted else ""), "info")

    def _start_clock(self, now: float) -> None:
        """Everything that measures time from the start: link timeouts, the taxi machine, boot time."""
        cfg = self.cfg
        self.t_start = now
        for text, level in self._early_texts:  # logged before the lockstep clock had a time
            self._log_text(text, level, now)
        self._early_texts.clear()
        self.monitor = FailsafeMonitor.from_config(cfg.failsafe, start=now, fc_enabled=self.fc is not None)
        self.taxi = TaxiStateMachine(system_id=cfg.aircraft.system_id, request_interval_s=cfg.taxi.request_interval_s,
                                     approval_validity_s=cfg.taxi.approval_validity_s,
                                     restarted=self.restarted, now=now)

    def _warm_up(self) -> None:
        """One solve before the loop, so the first real step meets its deadline."""
        n = self.params.horizon
        x = np.zeros(4)
        xref = np.zeros((n + 1, 4))
        try:
            self.controller.control(x, xref, np.zeros((0, n + 1, 2)), np.zeros(0))
        except Exception:
            log.exception("controller warm-up failed")
        self.controller = MpcController(self.params, self.cfg.aircraft.length, self.cfg.controller.capacity)

    # ============================================================ helpers
    def unix_now(self, now: float | None = None) -> float:
        return (self.clock.now() if now is None else now) + self.unix_offset

    def _boot_ms(self, now: float) -> int:
        return max(0, int((now - self.t_start) * 1000))

    def _log(self, topic: str, obj: Any, now: float | None = None) -> None:
        if self.flightlog is None:
            return
        try:
            self.flightlog.log(topic, obj, now)
        except Exception:
            self.events["flightlog_errors"] += 1
            if self.events["flightlog_errors"] <= 3:
                log.exception("flight log write failed")

    def _log_scene(self, now: float, horizon: np.ndarray, source: str, obstacles: list[Any]) -> None:
        """``/scene`` (foxglove.SceneUpdate): the MPC's predicted horizon and the bodies it avoids,
        each shown for SCENE_LIFETIME_S unless the next step re-sends it."""
        try:
            unix = self.flightlog.unix(now)
            aid = self.cfg.aircraft.id
            entities = [horizon_entity(unix, aid, horizon, source, lifetime_s=SCENE_LIFETIME_S)]
            entities += [obstacle_entity(unix, f"{aid}:{o.name}", float(o.position[0]), float(o.position[1]),
                                         o.radius, lifetime_s=SCENE_LIFETIME_S) for o in obstacles]
            self.flightlog.log_scene("/scene", entities, now)
        except Exception:
            self.events["flightlog_errors"] += 1

    def _log_text(self, text: str, level: str = "info", now: float | None = None) -> None:
        getattr(log, "warning" if level == "warning" else "error" if level == "error" else "info")(text)
        if self.lockstep and now is None and not self.clock.started:
            # the flight log's one time base is Unix time: it has none before the first TICK
            self._early_texts.append((text, level))
            return
        if self.flightlog is not None:
            try:
                self.flightlog.log_text("/events", text, level, now)
            except Exception:
                self.events["flightlog_errors"] += 1

    def _send(self, link: MavLink | None, msg: Any, now: float) -> None:
        if link is None:
            return
        if link.send(msg) and self.flightlog is not None and msg.get_type() not in STREAMED:
            try:
                self.flightlog.log_mavlink(f"/mavlink/{link.name}/out", msg, now, "out")
            except Exception:
                self.events["flightlog_errors"] += 1

    def statustext(self, severity: int, text: str, now: float) -> None:
        level = ("error" if severity <= mavlink.MAV_SEVERITY_ERROR else
                 "warning" if severity <= mavlink.MAV_SEVERITY_WARNING else "info")
        self._log_text(text, level, now)
        for m in self.status.build(severity, text):
            self._send(self.soc, m, now)

    def _flush_taxi_events(self, now: float) -> None:
        assert self.taxi is not None
        for ev in self.taxi.drain_events():
            self.statustext(ev.severity, ev.text, now)

    # ===================================================== clearance upload
    def _validate_clearance(self, items: list[Any]) -> PlannedRoute:
        now = self.clock.now()
        unix = self.unix_now(now)
        c = self.codec.decode(items, now=unix, expected_aircraft_id=self.cfg.aircraft.system_id)
        if c.amends is not None:
            held = self.taxi.plan if self.taxi is not None else None
            if held is None:
                raise ClearanceError(None, f"it amends clearance {c.amends}, no clearance is held")
            try:
                return amended_route(held, c, clock_offset=self.unix_offset, progress=self.progress)
            except ValueError as exc:
                raise ClearanceError(None, f"amendment refused: {exc}") from None
        if c.epoch + c.waypoints[-1].t <= unix:
            raise ClearanceError(None, f"route ended {unix - c.epoch - c.waypoints[-1].t:.1f} s ago (in the past)")
        try:
            return clearance_plan(self.cfg, c, self.unix_offset)
        except ValueError as exc:
            raise ClearanceError(None, f"cannot build a reference: {exc}") from None

    def _on_clearance(self, items: list[Any], plan: PlannedRoute) -> None:
        assert self.taxi is not None
        now = self.clock.now()
        c = plan.clearance
        self._log("/clearance", {"clearance_id": c.clearance_id, "epoch": c.epoch, "amends": c.amends,
                                 "waypoints": [[w.east, w.north, w.t] for w in c.waypoints],
                                 "slots": [[s.intersection_id, s.t_in, s.t_out] for s in c.slots],
                                 "holds": [[h.index, h.east, h.north, h.t, h.leader] for h in c.holds],
                                 "t_start": plan.t_start, "t_end": plan.t_end}, now)
        if c.amends is not None:
            v = float(self.estimator.state()[3]) if self.estimator.has_state else 0.0
            self.taxi.on_amendment(plan, now, self.progress, v)
        else:
            self.progress = 0.0
            self.taxi.on_clearance(plan, now)

    # ============================================================== inputs
    def _on_frame(self, t: float, frame_number: int, samples: list) -> None:
        # Every mocap input goes to the flight log as received (QTM mm; null rotation = occluded).
        self._log("/mocap", {"frame": frame_number, "bodies": [
            {"name": name, "position_mm": list(pos), "rotation": None if rot is None else rot.tolist()}
            for name, pos, rot in samples]}, t)
        if self._wake is not None and not self.lockstep:
            self._wake.set()

    def _handle_fc(self, msg: Any, now: float) -> None:
        assert self.monitor is not None
        mtype = msg.get_type()
        if msg.get_srcSystem() != self.fc_status.system_id or msg.get_srcComponent() != COMP_AUTOPILOT:
            return
        if mtype == "HEARTBEAT":
            gap = self.fc_status.last_heartbeat is None or \
                now - self.fc_status.last_heartbeat > self.cfg.failsafe.fc_timeout_s
            if self.fc_status.on_heartbeat(msg, now):
                if self.fc_status.signed:
                    self.monitor.fc_heartbeat(now)
                for text in self.fc_status.changes:
                    self.statustext(mavlink.MAV_SEVERITY_NOTICE, text, now)
                self.fc_status.changes.clear()
                if gap:  # a new (or rebooted) autopilot: tell it the EKF origin again
                    self.fc_origin_confirmed = False
                self._set_up_fc(now)
        elif mtype == "GPS_GLOBAL_ORIGIN":
            self.fc_origin_confirmed = True
        elif mtype == "SERVO_OUTPUT_RAW" and hasattr(self.actuators, "on_servo_output"):
            self.actuators.on_servo_output(msg, now)
        elif mtype == "STATUSTEXT":
            self._log_text(f"FC: {text_of(msg.text)}", "warning" if int(msg.severity) <= 4 else "info", now)

    def _set_up_fc(self, now: float) -> None:
        """What the autopilot needs from its companion (sent until it confirms, every
        FC_SETUP_RETRY_S): the EKF origin for external navigation (SET_GPS_GLOBAL_ORIGIN, answered
        with GPS_GLOBAL_ORIGIN) and, driving it by RC override, SERVO_OUTPUT_RAW at 10 Hz to check
        that the overrides take effect."""
        if self.fc_origin_confirmed or (self._fc_setup_at is not None and now - self._fc_setup_at < FC_SETUP_RETRY_S):
            return
        self._fc_setup_at = now
        sysid = self.cfg.aircraft.system_id
        self._send(self.fc, gps_global_origin(sysid, self.cfg.geo, int(self.unix_now(now) * 1e6)), now)
        if hasattr(self.actuators, "on_servo_output"):
            self._send(self.fc, message_interval_command(sysid, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 10.0), now)

    def _handle_gcs(self, link: MavLink, msg: Any, now: float) -> None:
        """A ground station's packet addressed to the companion itself: only taxi commands that
        stop (HOLD, ABORT) are obeyed; resuming is the SOC's (the operator's) decision."""
        if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT") and target_of(msg) == (self.cfg.aircraft.system_id,
                                                                                   COMP_ONBOARD_COMPUTER):
            self._on_command(msg, (msg.get_srcSystem(), msg.get_srcComponent()), now, reply=link, stop_only=True)

    def _handle_soc(self, msg: Any, now: float) -> None:
        assert self.monitor is not None and self.taxi is not None and self.receiver is not None
        mtype = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        soc_sys = self.cfg.links.soc_system_id
        sysid = self.cfg.aircraft.system_id
        if mtype == "HEARTBEAT":
            if src[0] == soc_sys:
                self.monitor.soc_heartbeat(now)
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if int(msg.target_system) not in (0, sysid) or int(msg.target_component) not in (0, COMP_ONBOARD_COMPUTER):
                return
            self._on_command(msg, src, now, reply=self.soc)
            return
        if mtype == "COMMAND_ACK":
            if int(msg.command) == CMD_CLEARANCE_REQUEST and src[0] == soc_sys \
                    and int(getattr(msg, "target_system", 0)) in (0, sysid):
                self.taxi.on_clearance_ack(int(msg.result), float(msg.result_param2), now)
                self._flush_taxi_events(now)
            return
        if mtype.startswith("MISSION_"):
            before = (self.receiver.uploads_accepted, self.receiver.uploads_rejected)
            try:
                out = self.receiver.handle(msg, now)
            except Exception as exc:  # malformed field values
                self.events["mission_errors"] += 1
                log.warning("mission message %s rejected: %r", mtype, exc)
                return
            for m in out:
                self._send(self.soc, m, now)
            if self.receiver.uploads_rejected != before[1]:
                self.events["clearances_rejected"] += 1
                self.statustext(mavlink.MAV_SEVERITY_WARNING,
                                f"clearance rejected: {self.receiver.last_error}", now)
            self._flush_taxi_events(now)

    def _on_command(self, msg: Any, src: tuple[int, int], now: float, *, reply: MavLink | None,
                    stop_only: bool = False) -> None:
        assert self.taxi is not None
        cmd = int(msg.command)
        kind = classify_command(msg)
        if kind is None or kind.kind is TaxiCommand.CLEARANCE_REQUEST or \
                (stop_only and kind.kind not in (TaxiCommand.HOLD, TaxiCommand.ABORT)):
            result = mavlink.MAV_RESULT_UNSUPPORTED if kind is None else mavlink.MAV_RESULT_DENIED
            if cmd in (mavlink.MAV_CMD_DO_PAUSE_CONTINUE, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                       mavlink.MAV_CMD_DO_FLIGHTTERMINATION):
                result = mavlink.MAV_RESULT_DENIED  # ours, but invalid parameters (or not a GCS's to give)
            self._send(reply, command_ack(cmd, result, *src), now)
            return
        if kind.kind is TaxiCommand.RELEASE:
            result, text = self.taxi.on_release(int(kind.clearance_id), int(kind.hold), now)
            self._send(reply, command_ack(cmd, result, *src, result_param2=int(kind.hold)), now)
            self.events["cmd_release"] += 1
            self._log("/commands", {"command": "release", "clearance_id": kind.clearance_id, "hold": kind.hold,
                                    "result": result, "text": text, "from": list(src)}, now)
            return
        result, text = self.taxi.on_command(kind.kind, now)
        self._send(reply, command_ack(cmd, result, *src), now)
        self.events[f"cmd_{kind.kind.value}"] += 1
        self._log("/commands", {"command": kind.kind.value, "result": result, "text": text,
                                "from": list(src)}, now)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"{kind.kind.value} refused: {text}", now)
        if not self.taxi.moving:
            self._send_safe(now)  # obeyed at once, not at the next control step
        self._flush_taxi_events(now)

    # ============================================================ the step
    def step(self, now: float) -> None:
        """Process inputs and run everything due at ``now`` (see module text)."""
        by_name = {l.name: l for l in self.links}
        for link in self.links:
            for msg in link.receive():
                local, out = self.router.route(link.name, msg)
                for name in out:
                    self._forward(by_name[name], msg)
                # what passes through is logged too (a GCS's command to the autopilot), but the streams
                if self.flightlog is not None and msg.get_type() not in ROUTED_STREAMS:
                    try:
                        self.flightlog.log_mavlink(f"/mavlink/{link.name}/in", msg, now, "in")
                    except Exception:
                        self.events["flightlog_errors"] += 1
                if not local:
                    continue
                try:
                    if link is self.fc:
                        self._handle_fc(msg, now)
                    elif link is self.soc:
                        self._handle_soc(msg, now)
                    else:
                        self._handle_gcs(link, msg, now)
                except Exception as exc:  # out-of-range fields etc.: keep running, keep state
                    self.events["handler_errors"] += 1
                    key = f"handler_errors_{link.name}_{msg.get_type()}"
                    self.events[key] += 1
                    if self.events[key] == 1:  # the traceback once per link and message type, then counted
                        log.exception("error handling %s on link %s", msg.get_type(), link.name)
                    elif self.events[key] % 1000 == 0:
                        log.error("error handling %s on link %s (%d so far): %r", msg.get_type(), link.name,
                                  self.events[key], exc)
        assert self.receiver is not None
        for m in self.receiver.poll(now):
            self._send(self.soc, m, now)
        if self._next_control is None:
            self._next_control = now
        if now >= self._next_control - 1e-9:
            self.control_step(now)
            # the next step on the dt grid after now (no burst after a stall)
            k = math.floor((now - self._next_control) / self.dt + 1e-9) + 1
            self._next_control += k * self.dt
        self._periodic(now)

    def _forward(self, link: MavLink, msg: Any) -> None:
        """Resend a packet another link accepted (routing), signed for ``link``."""
        try:
            data = link.policy.sign_forwarded(bytes(msg.get_msgbuf()))
        except (ValueError, RuntimeError):  # MAVLink 1 (only a SiK radio's RADIO_STATUS gets in): not routed
            self.events["not_routed"] += 1
            return
        if not link.write(data):
            self.forward_errors += 1

    def _mocap_ok(self, now: float) -> tuple[bool, float]:
        age = self.estimator.age(now) if self.estimator.has_state else math.inf
        return age <= self.cfg.failsafe.mocap_timeout_s, age

    def _send_safe(self, now: float) -> None:
        try:
            self.actuators.send_safe()
            self.last_command = (0.0, 0.0)
            self._log("/actuators", {"throttle": 0.0, "rudder": 0.0, "safe": True}, now)
        except Exception as exc:
            assert self.monitor is not None
            self.monitor.actuator_failed()
            self.events["actuator_errors"] += 1
            if self.events["actuator_errors"] <= 3:
                log.error("actuator send failed: %s", exc)

    def control_step(self, now: float) -> None:
        assert self.taxi is not None and self.monitor is not None
        t0 = time.perf_counter()
        self.control_steps += 1
        ok, age = self._mocap_ok(now)
        causes = self.monitor.causes(now, age)
        at_goal = False
        plan = self.taxi.plan
        if plan is not None and ok:
            x = self.estimator.state()
            self.progress = project_near(plan.route, np.asarray(x[:2], float), self.progress)
        if plan is not None and self.taxi.moving and ok and self.taxi.guard is not None:
            at_goal = (float(np.hypot(*(x[:2] - plan.goal))) <= self.cfg.aircraft.goal_tolerance
                       and now >= self.taxi.guard.reference.t_end - self.dt
                       and abs(float(x[3])) < ARRIVED_SPEED)
        if not ok:
            self.mocap.own_streak = 0  # good frames count from the end of the gap
        need = self.cfg.failsafe.mocap_recover_frames
        recovered = (need > 0 and ok and self.mocap.own_streak >= need
                     and abs(float(self.estimator.state()[3])) < ARRIVED_SPEED)
        self.taxi.update(now, mocap_ok=ok, causes=causes, at_goal=at_goal, mocap_recovered=recovered)
        if self.taxi.request_due(now):
            self._send(self.soc, clearance_request_command(self.cfg.aircraft.system_id,
                                                           self.cfg.links.soc_system_id), now)
        self._flush_taxi_events(now)
        if not self.taxi.moving:
            self.monitor.idle()
            self._send_safe(now)
            self.last_source = ""
            return
        self._drive(now, t0)

    def _drive(self, now: float, t0: float) -> None:
        assert self.taxi is not None and self.monitor is not None and self.taxi.plan is not None
        n = self.params.horizon
        x = np.asarray(self.estimator.state(), float)
        obstacles = self.estimator.obstacles(now, max_age=self.obstacle_max_age)
        holding_before = self.taxi.holding_for()
        xref = self.taxi.reference(now, self.progress, float(x[3])).window(now, n)
        holding = self.taxi.holding_for()
        if holding is not None and holding != holding_before:
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"holding for aircraft {holding}", now)
        if obstacles:
            obs = np.array([predict_constant_velocity(o.position, o.velocity, n, self.dt) for o in obstacles])
            radii = np.array([o.radius for o in obstacles], float)
        else:
            obs, radii = np.zeros((0, n + 1, 2)), np.zeros(0)
        try:
            cmd = self.controller.control(x, xref, obs, radii, deadline_s=self.cfg.controller.deadline_s)
            u, source, solve_ms = cmd.u, cmd.source, float(cmd.result.solve_ms)
            plan_x = cmd.result.x
            # at rest (one step's braking stops it) and no motion satisfies the constraints: it waits
            waits = source == "brake" and cmd.result.status is Status.INFEASIBLE \
                and float(x[3]) <= self.params.beta_max * self.dt
        except Exception:
            log.exception("controller raised")
            u, source, solve_ms, plan_x, waits = self.controller.brake(x), "brake", math.nan, None, False
        bodies = [Body(o.name, o.position, o.velocity, o.radius, self.params.beta_max if o.name in self.peers else 0.0)
                  for o in obstacles]
        verdict = self.net.check(x, u, bodies)
        if not verdict.safe:
            self.events["ra_brake"] += 1
            if self.events["ra_brake"] == 1 or self.events["ra_brake"] % 20 == 0:
                self.statustext(mavlink.MAV_SEVERITY_WARNING, f"giving way to {verdict.body}" if verdict.giving_way
                                else f"safety net: {verdict.body} in {verdict.t_hit:.1f}s", now)
        u = verdict.u
        try:
            throttle, rudder = self.calibration.to_actuators(float(u[0]), float(u[1]), float(x[3]))
        except ValueError:
            throttle, rudder = 0.0, 0.0
        actuator_error = None
        try:
            self.actuators.send(throttle, rudder)
            self.last_command = (throttle, rudder)
        except Exception as exc:
            actuator_error = exc
            self.events["actuator_errors"] += 1
            log.error("actuator send failed: %s", exc)
        if len(obstacles):
            d2 = np.sum((x[None, :2] - obs[:, 0, :]) ** 2, axis=1) - (radii + self.params.d_safe) ** 2
            self.last_min_h = float(np.min(d2))
        else:
            self.last_min_h = math.nan
        self.last_solve_ms, self.last_source = solve_ms, source
        if source != "mpc":
            self.events[f"fallback_{source}"] += 1
        step_s = time.perf_counter() - t0
        raised = self.monitor.control_step(source, step_s, waits)
        if actuator_error is not None:  # after control_step, which starts the step's events afresh
            self.monitor.actuator_failed()
            raised.add(ACTUATOR)
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"actuators: {actuator_error}", now)
        self._log("/controller", {"x": x, "xref0": xref[0], "u": u, "source": source,
                                  "solve_ms": solve_ms, "step_ms": step_s * 1000,
                                  "min_h": self.last_min_h, "net_safe": verdict.safe,
                                  "net_min_h": verdict.min_h if math.isfinite(verdict.min_h) else None,
                                  "progress": float(self.progress),
                                  "plan": plan_x, "obstacles": [o.name for o in obstacles]}, now)
        self._log("/actuators", {"throttle": throttle, "rudder": rudder, "safe": False}, now)
        if plan_x is not None and self.flightlog is not None:
            self._log_scene(now, np.asarray(plan_x)[:, :2], source, obstacles)
        if raised:
            ok, age = self._mocap_ok(now)
            self.taxi.update(now, mocap_ok=ok, causes=self.monitor.causes(now, age))
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL,
                            "safe stop: " + ", ".join(sorted(raised)), now)
            self._flush_taxi_events(now)
            self._send_safe(now)

    # ============================================================ periodic
    def _periodic(self, now: float) -> None:
        assert self.taxi is not None
        st = self.taxi.state
        tel = self.cfg.telemetry
        # the stream's grid runs from the first step, not from the first pose, so that when the
        # pose arrives does not move it (nor, in lockstep, when the frames were taken in)
        if self.fc is not None and self._due("odometry", now, 1.0 / tel.odometry_hz):
            ok, _age = self._mocap_ok(now)  # False without a pose
            if ok:
                x = self.estimator.state()
                self._send(self.fc, odometry(int(self.unix_now(now) * 1e6), x, self.estimator.own.velocity,
                                             self._yaw_rate("odometry", now, float(x[2]))), now)
        if self._due("heartbeat", now, HEARTBEAT_PERIOD_S):
            hb = heartbeat(st.code, moving=self.taxi.moving, failsafe=st is TaxiState.FAILSAFE)
            for link in self.links:
                self._send(link, hb, now)
        if self._due("telemetry", now, 1.0 / tel.rate_hz):
            self._telemetry(now)
        if self._due("obstacles", now, 1.0 / tel.obstacle_hz):
            self._report_obstacles(now)
        self._rejections(now)
        if self._due("signing", now, 1.0):
            for link in self.links:
                link.policy.advance_clock(time.time())
                link.maybe_persist(now)
        if self.flightlog is not None:
            try:
                self.flightlog.maybe_flush(now)
            except Exception:
                self.events["flightlog_errors"] += 1

    def next_due(self) -> float | None:
        """The earliest clock time at which :meth:`step` has something to do if no input
        arrives (the lockstep DONE's ``next_us``); None before the first step: now."""
        if self._next_control is None:
            return None
        due = [self._next_control, *self._deadlines.values()]
        if self.receiver is not None and self.receiver.deadline is not None:
            due.append(self.receiver.deadline)
        return min(due)

    def _due(self, stream: str, now: float, period: float) -> bool:
        """Is a periodic stream due at ``now``? Its next deadline is the previous one plus the
        period (no drift: the average rate is the configured one, whatever the loop's wake-up
        grid); the first one, and the one after a stall longer than a period, is ``now`` (no burst)."""
        deadline = self._deadlines.get(stream)
        if deadline is not None and now < deadline - 1e-9:
            return False
        nxt = (now if deadline is None else deadline) + period
        self._deadlines[stream] = nxt if nxt > now else now + period
        return True

    def _yaw_rate(self, stream: str, now: float, theta: float) -> float:
        """The heading's rate (rad/s, ENU, CCW), from the estimates at a stream's successive sends."""
        prev = self._heading_prev.get(stream)
        self._heading_prev[stream] = (now, theta)
        if prev is None or now - prev[0] <= 0 or now - prev[0] > 1.0:
            return 0.0
        return math.atan2(math.sin(theta - prev[1]), math.cos(theta - prev[1])) / (now - prev[0])

    def rejected_total(self) -> int:
        return sum(l.policy.stats.total_rejected for l in self.links)

    def _rejections(self, now: float) -> None:
        total = self.rejected_total()
        if total == self._last_rejected:
            return
        new = total - self._last_rejected
        self._last_rejected = total
        stats = {l.name: l.policy.stats.as_dict() for l in self.links}
        self._log("/signing", {"rejected_total": total, "links": stats}, now)
        if now - self._last_reject_text >= 1.0:
            self._last_reject_text = now
            last = next((l.policy.stats.last_rejection for l in reversed(self.links)
                         if l.policy.stats.last_rejection is not None), None)
            what = f" last: {last.message} {last.reason.value}" if last is not None else ""
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"rejected {new} packet(s), {total} total;{what}", now)

    def _report_obstacles(self, now: float) -> None:
        """ADSB_VEHICLE for every obstacle the controller would avoid now, except the
        peers (other aircraft report themselves; a GCS would draw them twice)."""
        peers = self.cfg.aircraft.peers
        for o in self.estimator.obstacles(now, max_age=self.obstacle_max_age):
            if o.name not in peers:
                self._send(self.soc, adsb_vehicle(self.cfg.geo, o), now)

    def _telemetry(self, now: float) -> None:
        assert self.taxi is not None
        ms = self._boot_ms(now)
        if self.estimator.has_state:
            x = self.estimator.state()
            vel = self.estimator.own.velocity
            self._send(self.soc, global_position_int(ms, self.cfg.geo, x, vel), now)
            self._send(self.soc, local_position_ned(ms, x, vel), now)
            self._send(self.soc, attitude(ms, float(x[2]), self._yaw_rate("attitude", now, float(x[2]))), now)
            lat, lon = self.cfg.geo.to_geodetic(float(x[0]), float(x[1]))
            if self.flightlog is not None:
                try:
                    self.flightlog.log_location("/location", lat, lon, self.cfg.geo.h0, now)
                    poses = [(float(x[0]), float(x[1]), float(x[2]))]
                    poses += [(float(o.position[0]), float(o.position[1]), 0.0)
                              for o in self.estimator.obstacles(now)]
                    self.flightlog.log_poses("/poses", poses, now)
                except Exception:
                    self.events["flightlog_errors"] += 1
        fallbacks = sum(v for k, v in self.events.items() if k.startswith("fallback_"))
        values = {"state": float(self.taxi.state.code), "solve_ms": self.last_solve_ms,
                  "min_h": self.last_min_h, "fallbacks": float(fallbacks),
                  "sig_rej": float(self.rejected_total()), "ra_brakes": float(self.events["ra_brake"]),
                  "deadlines": float(self.monitor.deadline_misses),
                  "clearance": float(plan.clearance.clearance_id) if (plan := self.taxi.plan) is not None else math.nan}
        for name, v in values.items():
            self._send(self.soc, named_value_float(ms, name, v), now)
        self._log("/status", {**values, "state": self.taxi.state.value, "causes": sorted(self.taxi.active_causes),
                              "latched": sorted(self.taxi.latched), "waits": self.monitor.waits,
                              "fc_armed": self.fc_status.armed, "fc_mode": self.fc_status.mode,
                              **self._mocap_status(now)}, now)

    def _mocap_status(self, now: float) -> dict[str, Any]:
        """The mocap input's health for ``/status``: the own body's track (the estimate's age,
        null before the first sample; its gaps and resets) and the client's sample counters."""
        est, client = self.estimator, self.mocap
        return {"mocap_dropouts": est.dropouts, "mocap_ignored": dict(est.ignored),
                "mocap_frame": client.last_frame_number, "mocap_age_s": est.age(now),
                "mocap_longest_gap_s": est.longest_gap_s, "mocap_resets": est.own.resets,
                "mocap_accepted": client.samples_accepted, "mocap_rejected": client.samples_rejected,
                "mocap_callback_errors": client.callback_errors, "mocap_malformed": client.malformed_packets,
                "mocap_framing_errors": client.framing_errors, "mocap_stalls": client.stalls,
                "mocap_pending_dropped": client.pending_dropped}

    # ============================================================ asyncio
    async def _mocap_task(self) -> None:
        from .mocap import STALL_S, MocapError

        if self.lockstep:
            # the client maps QTM time onto the clock by the smallest observed
            # latency: it must not see a clock that has not been set yet
            while not self.clock.started:
                await asyncio.sleep(0.01)
        warned = False
        while True:
            if self.mocap.stalled(self.clock.now()):  # the frame clock, not the socket, says it is alive
                self._log_text(f"mocap stream wedged: connected but no frame for {STALL_S:.0f} s: reconnecting",
                               "warning")
                await self.mocap.restart()
            if not self.mocap.connected:
                try:
                    await self.mocap.connect()
                    await self.mocap.start()
                    self._log_text(f"mocap connected: bodies {self.mocap.body_names}")
                    warned = False
                except (MocapError, OSError, asyncio.TimeoutError) as exc:
                    if not warned:
                        self._log_text(f"mocap: {exc}; retrying every {MOCAP_RETRY_S:.0f} s", "warning")
                        warned = True
                    try:
                        await self.mocap.close()
                    except Exception:
                        pass
                except Exception:
                    log.exception("mocap client failed")
            await asyncio.sleep(MOCAP_RETRY_S)

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._wake = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.add_signal_handler(sig, self._stop.set)
            except (NotImplementedError, RuntimeError):
                pass
        mocap = asyncio.ensure_future(self._mocap_task())
        try:
            if self.lockstep:
                await self._run_lockstep(loop)
            else:
                await self._run_monotonic(loop)
        finally:
            mocap.cancel()
            try:
                await mocap
            except (asyncio.CancelledError, Exception):
                pass
            await self.shutdown()
        return 0

    async def _run_monotonic(self, loop: asyncio.AbstractEventLoop) -> None:
        assert self._stop is not None and self._wake is not None
        fds = [l.fileno() for l in self.links]
        for fd in fds:
            if fd is not None:
                try:
                    loop.add_reader(fd, self._wake.set)
                except (OSError, ValueError, NotImplementedError):
                    pass
        try:
            while not self._stop.is_set():
                try:
                    await asyncio.wait_for(self._wake.wait(), MONOTONIC_POLL_S)
                except asyncio.TimeoutError:
                    pass
                self._wake.clear()
                self.step(self.clock.now())
        finally:
            for fd in fds:
                if fd is not None:
                    try:
                        loop.remove_reader(fd)
                    except Exception:
                        pass

    async def _run_lockstep(self, loop: asyncio.AbstractEventLoop) -> None:
        assert self._stop is not None
        follower = LockstepFollower(self.cfg.clock.lockstep_host, self.cfg.clock.lockstep_port, self.clock,
                                    self._on_tick, next_due=self.next_due)
        self.lockstep_port = follower.port
        task = asyncio.ensure_future(follower.run())
        stop = asyncio.ensure_future(self._stop.wait())
        try:
            await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
            if task.done():
                task.result()  # a follower that ended on its own raised: let it be seen
        finally:
            for f in (task, stop):
                f.cancel()
            await asyncio.gather(task, stop, return_exceptions=True)
            self.bad_ticks = follower.bad
            follower.close()

    async def _on_tick(self, now: float, first: bool) -> None:
        if first:
            self._start_clock(now)
        # one loop pass: the mocap bytes were in the socket before the TICK (the harness
        # writes them first, loopback delivers at once), so the pass that woke us for the
        # TICK has run their read callback too; this pass lets qtm_rt finish its parse.
        # The frames are taken in now, on the TICK's time, however many ticks they waited.
        await asyncio.sleep(0)
        self.mocap.take_pending()
        self.step(now)

    async def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        now = self.clock.now()
        if self.actuators is not None:
            try:
                self.actuators.send_safe()
            except Exception as exc:
                log.error("final safe command failed: %s", exc)
        try:
            self.statustext(mavlink.MAV_SEVERITY_NOTICE, "companion stopping: safe command sent", now)
        except Exception:
            pass
        if self.mocap is not None:
            try:
                await asyncio.wait_for(self.mocap.close(), 2.0)
            except Exception:
                pass
        if self.actuators is not None:
            try:
                self.actuators.close()
            except Exception:
                pass
        for link in self.links:
            link.close()
        self._log_text("companion stopped", "info", now)
        if self.flightlog is not None:
            try:
                self.flightlog.close()
            except Exception:
                log.exception("flight log close failed")
        if self._started_ok:  # a failed start keeps a crashed run's marker
            try:
                self.marker.unlink()
            except FileNotFoundError:
                pass


async def run_companion(cfg: CompanionConfig) -> int:
    comp = Companion(cfg)
    try:
        comp.start()
    except BaseException:
        await comp.shutdown()
        raise
    freeze_startup_heap()
    return await comp.run()


__all__ = ["Companion", "run_companion", "clearance_plan"]
