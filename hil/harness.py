"""The HIL harness: the real companion program, one process per aircraft, against
emulated mocap, PPM converters, flight controllers and the SOC, with FMU plants, in
lockstep. This module is the tick loop; its parts are modules of their own.

    from hil.harness import run_scenario
    result = run_scenario("fixtures/scenarios/paper_intersection.toml")  # a RunResult

What runs
---------
* per aircraft: ``python -m companion --config <generated>`` (the deployment
  entry point; only the config differs: lockstep clock, UDP links on free
  loopback ports, the QTM emulator, a PPM pty, a HIL test signing key derived
  from the scenario seed, :func:`hil.scenario_run.hil_signing_key`), in its
  own process group (:mod:`hil.processes`);
* one :class:`hil.emulators.qtm_server.QtmServer` with every aircraft and
  obstacle body (on the harness's asyncio loop), fed by :class:`hil.camera.MocapCamera`;
* per aircraft: its PPM converter (:class:`hil.actuator_port.ActuatorPort`: the
  emulated firmware behind a pty), a :class:`sim_models.plant.TaxiPlant` (FMU) stepped
  at 100 Hz from the PPM pulse widths the converter outputs, a
  :class:`FlightControllerEmulator` and the SOC's side of its link;
* obstacles moved at the scenario's constant velocity from scenario time 0
  (:mod:`hil.bodies`).

The SOC (``soc``)
-----------------
* ``"scripted"`` (default): a :class:`ScriptedOperator` per aircraft in the
  harness uploads the harness's own plan (``scenario_run.make_plan``; every
  method; wait-and-go's crossings from :mod:`hil.wait_and_go_soc`) and approves it;
  fault files' operator actions are its commands.
* ``"real"``: the real SOC process (:mod:`hil.soc_loop`: ``python -m soc``
  on the lockstep clock) plans SAFE-TAXI clearances from the companions'
  requests, uploads them and waits for an operator's approval (or approves
  them itself, ``auto_approve``); a :class:`MavlinkRelay` on each SOC link
  carries the link faults; fault files' operator actions go through the
  console's HTTP API as the operator ``hil``. Scenario time 0 is the SOC's plan
  epoch plus its start delay, so the prelude lasts as long as the SOC takes.

Faults (:mod:`hil.faults`, ``faults=`` a fault file or a :class:`FaultFile`)
are injected where the real thing would fail: mocap dropouts, noise, latency
and lost frames in the frames the QTM emulator streams; MAVLink loss and delay
at the harness's end of each FC and SOC link; an unplugged PPM serial at the
converter's input; wind at the FMU's wind inputs; an unplanned obstacle as an
extra QTM body (defined from the start, occluded until it appears, as a body
of the lab's QTM project would be); operator commands from the SOC; a
companion killed (SIGKILL of its process group) and started again with the
same config. A killed companion is left out of the lockstep while it is
down; its restart happens at the tick ``restart_after_s`` later, and that
tick waits for the new process's first DONE (its clock starts at that TICK)
and for its mocap stream, as the first tick of the run does: the simulation
does not advance while a process boots, so a restart is reproducible.

Time (lockstep)
---------------
The harness owns simulation time, on the Unix scale from a fixed start
(``SIM_START_US``): each 10 ms tick it (1) publishes the mocap frame of the plant
truth at t, (2) lets the FC emulators and the SOC side process what arrived and
send what is due at t (with the real SOC: the relays forward what the companions
sent, the SOC ticks, the relays forward its answers), (3) sends TICK(t) to every
companion with something due at t or MAVLink waiting (the idle-tick rule of
:mod:`safetaxi.wire.lockstep`: about a third of the ticks; mocap frames wait in
the companion for its next TICK) and waits for their DONEs, (4) reads the actuator bytes the companions
wrote (stamped t), (5) steps every plant from t to t + 10 ms with the converters'
pulse widths (the outcome on the plant state at t, :mod:`hil.outcome`, is checked
while the companions compute, in (3)). A camera faster than 100 Hz (``mocap_hz``,
e.g. 240) is served by stepping the plants in sub-steps to each frame time in
between and publishing those frames there: the companions have them before
TICK(t + 10 ms). No wall-clock sleep decides anything; wall-clock waits are only
bounded waits for something that must happen (a DONE, a pty's bytes, start-up).

Scenario time 0 (the clearances' epoch) is ``PRELUDE_S`` after the start:
the companions connect to mocap, request their clearances, get them uploaded
and approved in the prelude; the plants rest until then.

Recording (``record=``, :mod:`hil.recording`): the recorder taps the emulated
peers' links and is called when a mocap frame is published, after every tick
and with the result; :mod:`hil.replay` replays such a file.

Cleanup: every process (SIGTERM, then SIGKILL of its process group), socket,
pty, FMU instance and the temporary directory go away at the end, also on an
exception or Ctrl-C (``try/finally``; asyncio turns SIGINT into cancellation).
"""
from __future__ import annotations

import asyncio
import math
import os
import select
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from safetaxi.constants import HIL_TICK_US, SIM_START_US
from safetaxi.core.planner import route_of
from safetaxi.core.scenario import Scenario
from safetaxi.core.coordination import Unresolvable
from safetaxi.files.foxglove_scene import map_entities
from safetaxi.files.results import (AircraftResult, HilStats, LinkStats, LockstepStats, QtmLinkStats, Refusal,
                                    RunResult, SolveStats, explanation)
from safetaxi.files.scenario_file import load_scenario
from safetaxi.wire.lockstep import LockstepDriver

from .aircraft_sim import AircraftSim, SocView
from .bodies import obstacle_bodies
from .camera import MocapCamera
from .faults import FaultFile, FaultInjector, check_targets, load_faults
from .mavlink_relay import MavlinkRelay
from .operator import Action, ScriptedOperator
from .outcome import OutcomeMonitor
from .ports import free_udp_port
from .processes import (STARTUP_TIMEOUT_S, TICK_TIMEOUT_S, HarnessError, spawn_companion,
                        start_companion, stop_companions)
from .recording import AircraftTap, Recorder, RunInfo, RunTaps
from .run_result import (DEPLOYMENT_STEP_BUDGET_MS, FlightLogStats, aircraft_links, control_steps, deadline_misses,
                         fallback_counts, fault_reports, latency_stats, obstacle_stats, read_flight_logs,
                         realtime_stats, rounded, solve_stats)
from .scenario_run import (GEO, CompanionSetup, Plan, crossing_clearance, hil_signing_key, make_plan, map_bounds,
                           system_id_of)
from .scratch import scratch_dir
from .soc_loop import SocLoop
from .traffic_soc import TrafficSoc
from .wait_and_go_soc import WaitAndGoSoc

PRELUDE_S = 3.0
EPOCH_UNKNOWN_K = 1 << 40  # the scenario's start tick before the real SOC has planned (far in the future)
SOC_MODES = ("scripted", "real")
MOCAP_HZ = 100.0  # QTM camera frequency by default: one frame per lockstep tick
MAX_MOCAP_HZ = 1000.0
REPLAN_LEAD_S = 0.5  # a re-clearance starts this long after it is made (upload + approval take ~0.2 s)
CONTROL_TICKS = 10  # ticks per control period: the companions' 0.1 s grid from T0


class _RealTime:
    """A run at a real-time factor: holds each tick to its wall-clock due time and notes how
    late the ticks it could not hold were done."""

    def __init__(self, factor: float, start: float) -> None:
        self.factor, self.start = factor, start
        self.lag_s: list[float] = []
        self.control_ticks_late = 0  # control ticks done more than a control period late

    async def hold(self, k: int) -> None:
        delay = self.start + (k * HIL_TICK_US / 1e6) / self.factor - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
            return
        self.lag_s.append(-delay)
        if k % CONTROL_TICKS == 0 and -delay > DEPLOYMENT_STEP_BUDGET_MS / 1000.0:
            self.control_ticks_late += 1


def _speed_factor(speed: Any) -> Optional[float]:
    """None for lockstep as fast as it goes, else the real-time factor."""
    if speed == "lockstep" or speed is None:
        return None
    factor = float(speed)
    if not factor > 0:
        raise ValueError(f"speed {speed!r}: use 'lockstep' or a real-time factor > 0")
    return factor


def _fault_file(faults: Any) -> FaultFile:
    if faults is None:
        return FaultFile()
    return faults if isinstance(faults, FaultFile) else load_faults(faults)


class Harness:
    def __init__(self, scenario_path: str | os.PathLike, method: str = "safetaxi", speed: Any = "lockstep",
                 faults: Any = None, record: Optional[str | os.PathLike] = None,
                 keep_dir: Optional[str | os.PathLike] = None, soc: str = "scripted",
                 auto_approve: bool = True, web_port: int = 0, soc_accounts: Optional[str | os.PathLike] = None,
                 on_console: Optional[Callable[[Any], None]] = None, mocap_hz: float = MOCAP_HZ,
                 foxglove_port: Optional[int] = None, record_flight_logs: bool = True,
                 tick_all: bool = False) -> None:
        self.scenario_path = Path(scenario_path)
        self.scenario: Scenario = load_scenario(self.scenario_path)
        self.method = method
        self.rt_factor = _speed_factor(speed)
        fault_file = _fault_file(faults)
        ids = [a.id for a in self.scenario.aircraft]
        check_targets(fault_file, ids, ids + [o.id for o in self.scenario.obstacles])
        if fault_file.max_time is not None:
            self.scenario = replace(self.scenario, max_time=fault_file.max_time)
        self.fault_list = list(fault_file.faults)
        self.injector = FaultInjector(self.fault_list, seed=self.scenario.seed)
        self.soc_accounts = Path(soc_accounts) if soc_accounts else None
        self._check_modes(soc, method, float(mocap_hz))
        self.soc_mode = soc
        self.mocap_hz = float(mocap_hz)
        self.auto_approve = auto_approve
        self.web_port = int(web_port)
        self.on_console = on_console
        self.record = Path(record) if record else None
        self.record_flight_logs = record_flight_logs  # the companions' flight logs merged into the recording
        self.foxglove_port = foxglove_port  # a live Foxglove WebSocket view of the run (0: any free port)
        self.live: Any = None
        self.keep_dir = Path(keep_dir) if keep_dir else None
        #: TICK every companion at every tick, idle or not: the reference the idle-tick rule is
        #: checked against (the same run, tests/hil/test_idle_ticks.py)
        self.tick_all = tick_all
        self._sent_seen: dict[str, int] = {}
        self._peer_sockets = select.poll()  # the FC emulators' and scripted operators' sockets
        self.obstacles = obstacle_bodies(self.scenario, self.injector)
        self.epoch_k = int(round(PRELUDE_S * 1e6 / HIL_TICK_US))
        self.k = 0
        self.tmp: Optional[Path] = None
        self.aircraft: dict[str, AircraftSim] = {}
        self.plan: Optional[Plan] = None
        self.qtm: Any = None
        self.lockstep: Optional[LockstepDriver] = None
        self.soc: Optional[SocLoop] = None
        self.camera: Optional[MocapCamera] = None
        self.monitor: Optional[OutcomeMonitor] = None
        self.recorder: Optional[Recorder] = None
        self._wag: Optional[WaitAndGoSoc] = None
        self._traffic: Optional[TrafficSoc] = None
        self._realtime: Optional[_RealTime] = None
        self.wall: dict[str, float] = {}
        self.ppm_late = 0
        self._kills_done: set[int] = set()
        self._restarts_done: set[int] = set()

    def _check_modes(self, soc: str, method: str, mocap_hz: float) -> None:
        if soc not in SOC_MODES:
            raise ValueError(f"soc {soc!r}: use one of {', '.join(SOC_MODES)}")
        if soc == "real" and method != "safetaxi":
            raise ValueError(f"the real SOC plans SAFE-TAXI clearances only; run {method} with the scripted SOC")
        if not MOCAP_HZ <= mocap_hz <= MAX_MOCAP_HZ:
            raise ValueError(f"mocap rate {mocap_hz!r} Hz: use {MOCAP_HZ:.0f} .. {MAX_MOCAP_HZ:.0f} "
                             f"(the lockstep tick is {1e6 / HIL_TICK_US:.0f} Hz; frames in between come from sub-steps)")
        if soc == "real" and self.soc_accounts is not None and \
                any(self.injector.operator_actions(a.id) for a in self.scenario.aircraft):
            raise ValueError("operator faults need the harness's own operator account (no soc_accounts)")

    # ------------------------------------------------------------ time
    @property
    def t_us(self) -> int:
        return SIM_START_US + self.k * HIL_TICK_US

    def now(self) -> float:
        return self.t_us / 1e6

    @property
    def t_scn(self) -> float:
        """Scenario time (0 = the clearances' epoch)."""
        return (self.k - self.epoch_k) * HIL_TICK_US / 1e6

    def _scenario_time_of(self, us_since_t0: int) -> float:
        return (us_since_t0 - self.epoch_k * HIL_TICK_US) / 1e6

    @property
    def epoch_unix(self) -> float:
        """Unix (simulation) time of scenario time 0."""
        return (SIM_START_US + self.epoch_k * HIL_TICK_US) / 1e6

    # ------------------------------------------------------------ set-up
    async def _setup(self) -> None:
        from hil.emulators.qtm_server import QtmServer

        sc = self.scenario
        if self.keep_dir is not None:
            self.keep_dir.mkdir(parents=True, exist_ok=True)
        self.tmp = scratch_dir("hil-" if self.keep_dir else "safetaxi-hil-", self.keep_dir)
        if self.soc_mode == "real":
            self.epoch_k = EPOCH_UNKNOWN_K
        else:
            self.plan = make_plan(sc, self.method, self.epoch_unix)  # Unresolvable: refused, before anything starts
        self.qtm = QtmServer("127.0.0.1", 0, [a.id for a in sc.aircraft] + list(self.obstacles),
                             frequency_hz=self.mocap_hz, hold_frames=True)
        await self.qtm.start()
        for i, spec in enumerate(sc.aircraft):
            self.aircraft[spec.id] = AircraftSim(spec, system_id_of(i), hil_signing_key(sc.seed, spec.id))
        if self.soc_mode == "real":
            self.soc = await SocLoop.start(self.tmp / "soc", self.scenario_path,
                                           [(aid, a.system_id, a.key) for aid, a in self.aircraft.items()],
                                           self.injector, auto_approve=self.auto_approve, web_port=self.web_port,
                                           accounts=self.soc_accounts, paced=self.rt_factor is not None)
            if self.on_console is not None:
                self.on_console(self.soc.process)
        for a in self.aircraft.values():
            self._start_peers(a)
        await self._start_companions()  # they start while the harness loads the plants
        for a in self.aircraft.values():
            a.start_plant()
        # with a person approving through the real SOC, an aircraft starts when they say so
        started = None if self.soc is None or self.auto_approve else (lambda aid: self.aircraft[aid].has_taxied())
        self.monitor = OutcomeMonitor(sc, self.aircraft, self.obstacles, operator_started=started,
                                      reason=lambda aid: self.aircraft[aid].last_word())
        if self.method == "wait-and-go":
            self._wag = WaitAndGoSoc(sc, self.plan, self.aircraft)
        elif self.plan is not None and self.plan.traffic is not None:
            self._traffic = TrafficSoc(self.plan, self.aircraft, lambda: set(self.monitor.core.arrivals))
        if self.foxglove_port is not None:
            from safetaxi.wire.foxglove_live import LiveView

            self.live = LiveView("safetaxi-hil", port=self.foxglove_port)
            print(f"Foxglove live view: {self.live.url}", file=sys.stderr, flush=True)
        if self.record is not None or self.live is not None:
            self.recorder = Recorder(self.record, self._recorder_taps(), live=self.live,
                                     flight_logs=self.record_flight_logs)
        self.camera = MocapCamera(self.qtm, self.mocap_hz, self.aircraft, self.obstacles, self.injector,
                                  self._scenario_time_of, self.recorder.mocap if self.recorder else None)

    def _start_peers(self, a: AircraftSim) -> None:
        """The aircraft's PPM converter, FC emulator and the SOC side of its link."""
        a.start_hardware(self.now, self.injector, lambda: self.t_scn)
        self._peer_sockets.register(a.fc.fileno(), select.POLLIN)
        drop, delay = a.soc_link_faults(self.injector, lambda: self.t_scn)
        if self.soc is not None:
            a.op = MavlinkRelay(a.id, a.system_id, ("127.0.0.1", self.soc.mavlink_port), drop=drop, delay=delay)
            return
        actions = tuple(Action(t, kind, i) for t, kind, i in self.injector.operator_actions(a.id))
        a.op = ScriptedOperator(a.id, a.system_id, a.key, GEO, actions=actions, time_offset=self.epoch_unix,
                                drop=drop, delay=delay, replan=lambda: self._replan(a.id))
        self._peer_sockets.register(a.op.fileno(), select.POLLIN)
        a.op.set_clearance(self.plan.clearances[a.id])

    async def _start_companions(self) -> None:
        self.lockstep = LockstepDriver()
        await self.lockstep.open()
        extra = {oid: o.radius for oid, o in self.obstacles.items() if o.fault is not None}
        for a in self.aircraft.values():
            d = self.tmp / a.spec.id
            d.mkdir()
            setup = CompanionSetup(a.spec, a.system_id, a.fc.port, a.op.port, self.qtm.port, a.ppm.device,
                                   free_udp_port(), d, d / "signing.key", extra_obstacles=extra)
            a.comp = start_companion(self.scenario, setup, a.key, paced=self.rt_factor is not None)
        self.lockstep.members = [a.comp.addr for a in self.aircraft.values()]

    def _recorder_taps(self) -> RunTaps:
        aircraft = {aid: AircraftTap(fc_conn=a.fc.conn, soc_link=a.op, plant_state=lambda a=a: a.state,
                                     pulse_us=lambda a=a: a.ppm.last_output, ppm_packets=a.ppm.parser_packets,
                                     log_dir=lambda a=a: a.comp.log_dir if a.comp is not None else None)
                    for aid, a in self.aircraft.items()}
        sc = self.scenario
        routes = [(a.id, route_of(a, sc.controller.phi_max).points[::4].tolist() + [list(a.waypoints[-1])])
                  for a in sc.aircraft]
        bounds = map_bounds(sc)
        box = None if bounds is None else (bounds.east_min, bounds.east_max, bounds.north_min, bounds.north_max)

        def scene_map(t: float) -> list[dict]:
            return map_entities(t, taxiways=[(a.id, a.waypoints) for a in sc.aircraft], routes=routes,
                                zones=[(z.id, z.center, z.radius) for z in sc.intersections], bounds=box)

        return RunTaps(now=self.now, scenario_time=lambda: self.t_scn, faults=self.fault_list,
                       bodies=self.qtm.bodies, aircraft=aircraft, run_info=self._run_info, scene_map=scene_map,
                       shapes={a.id: (a.length, a.radius) for a in sc.aircraft},
                       obstacle_radii={oid: o.radius for oid, o in self.obstacles.items()})

    def _run_info(self) -> RunInfo:
        return RunInfo(self.scenario_path, self.method, self.fault_list, self.epoch_k, PRELUDE_S, self.mocap_hz,
                       [(aid, a.system_id) for aid, a in self.aircraft.items()], list(self.qtm.bodies))

    # ------------------------------------------------------------ processes
    def _alive(self) -> None:
        if self.soc is not None:
            self.soc.check_alive()
        for a in self.aircraft.values():
            if a.comp is not None and not a.down and a.comp.proc.poll() is not None:
                raise HarnessError(f"companion {a.spec.id} exited with {a.comp.proc.returncode}:\n"
                                   + a.comp.stderr_tail())

    def _live(self) -> int:
        return sum(1 for a in self.aircraft.values() if not a.down)

    async def _wait_streaming(self, n: int) -> None:
        """Bounded wall wait until exactly n companions stream mocap (one per live companion)."""
        end = time.monotonic() + STARTUP_TIMEOUT_S
        while self.qtm.streaming_client_count != n:
            self._alive()
            if time.monotonic() > end:
                raise HarnessError(f"{self.qtm.streaming_client_count} companions stream mocap, expected {n}")
            await asyncio.sleep(0.005)

    async def _kill(self, a: AircraftSim) -> None:
        a.comp.kill()
        a.killed.append(a.comp)
        a.down = True
        self.lockstep.leave(a.comp.addr)
        await self._wait_streaming(self._live())  # its QTM session ended with the process

    async def _companion_faults(self) -> bool:
        """Kills and restarts due at this tick; True if a restarted companion joins at it."""
        t = self.t_scn
        joining = False
        for i, f in self.injector.of_kind("companion_kill"):
            a = self.aircraft[f.target]
            if i not in self._kills_done and t >= f.t0 - 1e-9:
                self._kills_done.add(i)
                await self._kill(a)
                self.injector.hit(i)
            elif i in self._kills_done and i not in self._restarts_done and t >= f.t1 - 1e-9:
                self._restarts_done.add(i)
                a.comp = spawn_companion(a.comp.setup, paced=self.rt_factor is not None)  # same config, state dir
                a.down = False
                a.first_tick = self.k
                self.lockstep.join(a.comp.addr)
                joining = True
        return joining

    def _replan(self, aid: str) -> Any:
        """The SOC's re-clearance of an aircraft that lost its clearance: SAFE-TAXI's traffic
        times it again, with the aircraft its new timing pushes back (:meth:`TrafficSoc.reclear`);
        otherwise the rest of its route from where it stands (as mocap sees it), starting
        REPLAN_LEAD_S from now, without a slot (the aircraft's D-CBF separates it from the
        others)."""
        if self._traffic is not None:
            return self._traffic.reclear(aid, self.t_scn)
        a = self.aircraft[aid]
        route = route_of(a.spec, self.scenario.controller.phi_max)
        s = float(route.project(np.array(a.state[:2])))
        return crossing_clearance(self.scenario, a.spec, s, self.t_scn + REPLAN_LEAD_S, self.plan.epoch,
                                  a.system_id, clearance_id=a.op.clearance.clearance_id + 1)

    # ------------------------------------------------------------ one tick
    async def _soc_step(self, timeout_s: float) -> None:
        """The real SOC's part of a tick (:mod:`hil.soc_loop`)."""
        await self.soc.tick(self.now(), self.t_us, [a.op for a in self.aircraft.values()], timeout_s, self._alive)
        if self.epoch_k == EPOCH_UNKNOWN_K and self.k % CONTROL_TICKS == 0:
            start = await self.soc.planned_start_tick(self.k)
            if start is not None:
                self.epoch_k = start
        await self.soc.operator_commands(self.t_scn)

    async def _tick(self, timeout_s: float = TICK_TIMEOUT_S, while_waiting: Any = None) -> None:
        now = self.now()
        joining = await self._companion_faults()
        self.camera.at_tick(self.k * HIL_TICK_US, now)
        arrived = {fd for fd, _ev in self._peer_sockets.poll(0)}  # one poll, not an empty read per peer
        for a in self.aircraft.values():
            a.fc.step(now, a.fc.fileno() in arrived)
        if self.soc is not None:
            await self._soc_step(timeout_s)
        else:
            for a in self.aircraft.values():
                a.op.step(now, a.op.fileno() in arrived)
        if self.k >= self.epoch_k and self.k % CONTROL_TICKS == 0:
            if self._wag is not None:
                self._wag.update(self.t_scn)
            if self._traffic is not None:
                self._traffic.update(self.t_scn)
        wake = self._woken()
        if self.lockstep.targets(self.t_us, wake):
            self.qtm.flush()  # the frames since the last TICK, for the companions ticked now
        await self.lockstep.tick(self.t_us, STARTUP_TIMEOUT_S if joining else timeout_s, on_wait=self._alive,
                                 while_waiting=while_waiting, wake=wake)
        if joining:
            await self._wait_streaming(self._live())
        t = self.t_scn
        for aid, a in self.aircraft.items():
            # every companion writes one packet on its control grid, which runs from its first TICK
            control_tick = (self.k - a.first_tick) % CONTROL_TICKS == 0 and self.k > a.first_tick
            if not a.ppm.collect(control_tick and not a.down, self.injector.ppm_unplugged(aid, t)):
                self.ppm_late += 1

    def _woken(self) -> Optional[list[tuple[str, int]]]:
        """The companions their peers sent MAVLink since their last TICK (every one: ``tick_all``)."""
        if self.tick_all:
            return None
        woken = []
        for a in self.aircraft.values():
            sent = a.sent_to_companion()
            if a.comp is not None and not a.down and sent != self._sent_seen.get(a.id):
                self._sent_seen[a.id] = sent
                woken.append(a.comp.addr)
        return woken

    def _step_plants(self) -> None:
        """Every plant from this tick to the next with the pulse widths on the PPM outputs now;
        in sub-steps at a camera rate above 100 Hz, capturing each frame in between (the
        companions get those before the next TICK, as mocap faster than their loop)."""
        now = self.now()
        t0_us, t1_us = self.k * HIL_TICK_US, (self.k + 1) * HIL_TICK_US
        cuts = self.camera.frames_within(t1_us)
        for aid, a in self.aircraft.items():
            pw = a.ppm.output(now)
            a.plant.set_inputs(pw[0], pw[3], self.injector.wind(aid, self.t_scn))
        t_plant = self.k * (HIL_TICK_US / 1e6)  # plant time: seconds since T0
        t_us = t0_us
        for end_us in cuts + [t1_us]:
            for a in self.aircraft.values():
                a.plant.step(t_plant + (t_us - t0_us) / 1e6, (end_us - t_us) / 1e6)
                a.state = tuple(float(v) for v in a.plant.state())
            if end_us < t1_us:
                self.camera.capture(end_us, (SIM_START_US + t1_us) / 1e6)
            t_us = end_us

    # ------------------------------------------------------------ run
    async def run(self) -> RunResult:
        wall0 = time.monotonic()
        try:
            try:
                await self._setup()
            except Unresolvable as exc:
                return self._refused(exc)
            wall_setup = time.monotonic()
            # first TICK: sets every companion's clock; start-up (imports, solver) before its DONE
            await self._tick(STARTUP_TIMEOUT_S)
            if self.recorder is not None:
                self.recorder.tick(self.now())
            await self._wait_streaming(len(self.aircraft))
            self._step_plants()
            wall_start = time.monotonic()
            outcome = await self._loop(wall_start)
            wall_end = time.monotonic()
            if self.soc is not None:
                await self.soc.collect()
            self.wall = {"setup_s": wall_setup - wall0, "startup_s": wall_start - wall_setup,
                         "run_s": wall_end - wall_start}
            codes = await self._stop_companions()
            if self.soc is not None:
                await self.soc.stop()
            result = self._result(outcome, codes)
            if self.recorder is not None:
                self.recorder.finish(result)  # merges the companions' flight logs: they are stopped now
            return result
        finally:
            await self._cleanup()

    async def _loop(self, wall_start: float) -> str:
        """Tick until the outcome is decided; the outcome."""
        outcome: Optional[str] = None
        if self.rt_factor is not None:
            self._realtime = _RealTime(self.rt_factor, wall_start)

        def check() -> None:  # on the plant state at k: runs while the companions compute tick k
            nonlocal outcome
            if self.k >= self.epoch_k:
                outcome = self.monitor.check(self.t_scn, self.k % CONTROL_TICKS == 0)

        while outcome is None:
            self.k += 1
            await self._tick(while_waiting=check)
            if self.recorder is not None:
                self.recorder.tick(self.now())
            if outcome is not None:
                break
            self._step_plants()
            if self._realtime is not None:
                await self._realtime.hold(self.k)
        return outcome

    async def _stop_companions(self) -> dict[str, Optional[int]]:
        codes = await stop_companions([a.comp for a in self.aircraft.values() if a.comp is not None])
        for a in self.aircraft.values():  # the final safe commands
            try:
                a.ppm.read()
            except Exception:
                pass
        return codes

    async def _cleanup(self) -> None:
        for c in [c for a in self.aircraft.values() for c in a.processes()]:
            c.close()
        if self.recorder is not None:
            try:
                self.recorder.close()
            except Exception:
                pass
        if self.live is not None:
            self.live.close()
        for a in self.aircraft.values():
            a.close()
        if self.lockstep is not None:
            self.lockstep.close()
        if self.soc is not None:
            await self.soc.close()
        if self.qtm is not None:
            try:
                await asyncio.wait_for(self.qtm.stop(), 5)
            except Exception:
                pass
        if self.tmp is not None and self.keep_dir is None:
            shutil.rmtree(self.tmp, ignore_errors=True)

    # ------------------------------------------------------------ result
    def _result(self, outcome: str, codes: dict[str, Optional[int]]) -> RunResult:
        mon = self.monitor
        views = {aid: a.soc_view(self.soc is not None, self.epoch_unix) for aid, a in self.aircraft.items()}
        logs = {aid: read_flight_logs(a.comp.log_dir if a.comp is not None else None, self.epoch_unix)
                for aid, a in self.aircraft.items()}
        acc = {aid: mon.acc_var(aid) for aid in self.aircraft}
        vals = [v for v in acc.values() if v is not None]
        done = outcome == "completed"
        hold_stops = sum(1 for v in views.values() for _t, text in v.statustexts if text.startswith("holding for"))
        result = RunResult(
            scenario=self.scenario.name, method=self.method, outcome=outcome,
            comp_time_s=rounded(max(tr.arrival_s for tr in mon.tracks.values())) if done else None,
            avg_acc_var=rounded(float(np.mean(vals)), 4) if vals and done else None,
            min_clearance_m=rounded(min(mon.min_clear), 4) if mon.min_clear else None,
            min_cbf_h=rounded(min(mon.min_h), 5) if mon.min_h else None,
            collisions=1 if outcome == "collision" else 0, passing_order=mon.entered,
            solve_ms=solve_stats(logs), fallbacks=fallback_counts(logs),
            aircraft=[AircraftResult(aid, rounded(mon.tracks[aid].arrival_s), rounded(acc[aid], 4),
                                     views[aid].states, views[aid].statustexts) for aid in self.aircraft],
            **explanation(mon.core, self._planned_order()),
            replans=self._traffic.traffic.replans if self._traffic is not None else 0, hold_stops=hold_stops,
            hil=self._hil_stats(codes, logs, views), soc=self.soc.result() if self.soc is not None else None)
        if self.soc is None:  # the scripted SOC's operator actions act when it sends them
            for a in self.aircraft.values():
                for act in a.op.performed:
                    self.injector.hit(act.tag)
        states = {aid: v.states for aid, v in views.items()}
        return replace(result, faults=fault_reports(self.fault_list, self.injector, result, mon, states))

    def _refused(self, exc: Unresolvable) -> RunResult:
        """The result of a scenario the planner refused before anyone moved (as ``simulate``'s)."""
        return RunResult(scenario=self.scenario.name, method=self.method, outcome="refused", comp_time_s=None,
                         avg_acc_var=None, min_clearance_m=None, min_cbf_h=None, collisions=0, passing_order={},
                         solve_ms=SolveStats(None, None, None), fallbacks={},
                         aircraft=[AircraftResult(a.id, None, None) for a in self.scenario.aircraft],
                         refusal=Refusal(exc.reason, list(exc.aircraft), [(round(w[0], 3), round(w[1], 3))
                                                                          for w in exc.where]))

    def _hil_stats(self, codes: dict[str, Optional[int]], logs: dict[str, FlightLogStats],
                   views: dict[str, SocView]) -> HilStats:
        total_sim_s = self.k * HIL_TICK_US / 1e6
        run_wall = self.wall.get("run_s", math.nan)
        steps, step_ms = control_steps(logs)
        rt = self._realtime
        return HilStats(
            speed="lockstep" if self.rt_factor is None else self.rt_factor,
            sim_time_s=round((self.k - self.epoch_k) * HIL_TICK_US / 1e6, 2),
            prelude_s=round(self.epoch_k * HIL_TICK_US / 1e6, 2), total_sim_s=round(total_sim_s, 2),
            wall_time_s=rounded(run_wall, 2), wall_setup_s=rounded(self.wall.get("setup_s"), 2),
            wall_startup_s=rounded(self.wall.get("startup_s"), 2),
            real_time_factor=rounded(total_sim_s / run_wall, 2) if run_wall and run_wall > 0 else None,
            control_steps=len(steps), deadline_misses=deadline_misses(steps), step_ms=step_ms,
            actuator_latency_ms=latency_stats([a.ppm for a in self.aircraft.values()]), ppm_late_reads=self.ppm_late,
            realtime=None if rt is None else realtime_stats(self.k, rt.lag_s, rt.control_ticks_late),
            links=LinkStats(QtmLinkStats(self.qtm.frames_published, self.qtm.frames_sent, self.qtm.frames_dropped),
                            LockstepStats(self.lockstep.seq, self.lockstep.resends, self.lockstep.rejected,
                                          self.lockstep.ticks_sent, self.lockstep.ticks_skipped),
                            {aid: aircraft_links(a.fc.summary(), views[aid].counters, a.op.telemetry, a.ppm,
                                                 total_sim_s) for aid, a in self.aircraft.items()}),
            companion_exit_codes=codes, trace_sha256=self.monitor.trace_sha256(),
            companion_pids={aid: a.comp.proc.pid for aid, a in self.aircraft.items() if a.comp},
            killed_companion_pids={aid: [c.proc.pid for c in a.killed] for aid, a in self.aircraft.items() if a.killed},
            obstacles=obstacle_stats(self.monitor, logs))

    def _planned_order(self) -> dict[str, list[str]]:
        if self.soc is not None:
            return self.soc.planned_order
        if self._wag is not None:
            return {self._wag.zone: list(self._wag.grants)}
        return self.plan.planned_order if self.plan else {}


def run_scenario(scenario_path: str | os.PathLike, method: str = "safetaxi", speed: Any = "lockstep",
                 faults: Any = None, record: Optional[str | os.PathLike] = None, **kw: Any) -> RunResult:
    """Run one scenario through the full stack; its result (module text)."""
    h = Harness(scenario_path, method, speed, faults, record, **kw)
    return asyncio.run(h.run())


__all__ = ["Harness", "HarnessError", "run_scenario", "PRELUDE_S"]
