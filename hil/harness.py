"""The HIL harness: the real companion program, one process per aircraft,
against emulated mocap, PPM converters, flight controllers and the SOC, with
FMU plants, in lockstep.

    from hil.harness import run_scenario
    result = run_scenario("fixtures/scenarios/paper_intersection.toml")

What runs
---------
* per aircraft: ``python -m companion --config <generated>`` (the deployment
  entry point; only the config differs: lockstep clock, UDP links on free
  loopback ports, the QTM emulator, a PPM pty, a HIL test signing key derived
  from the scenario seed, :func:`hil.scenario_run.hil_signing_key`), in its
  own process group (:func:`start_companion`);
* one :class:`hil.emulators.qtm_server.QtmServer` with every aircraft and
  obstacle body (on the harness's asyncio loop);
* per aircraft: a :class:`PtyPpmConverter`'s firmware (fed from the pty by
  the harness), a :class:`sim_models.plant.TaxiPlant` (FMU) stepped at 100 Hz
  from the PPM pulse widths the converter outputs, a
  :class:`FlightControllerEmulator` and a :class:`ScriptedOperator`;
* obstacles moved at the scenario's constant velocity from scenario time 0.

The SOC (``soc``)
-----------------
* ``"scripted"`` (default): a :class:`ScriptedOperator` per aircraft in the
  harness uploads the harness's own plan (``scenario_run.make_plan``; every
  method) and approves it; fault files' operator actions are its commands.
* ``"real"``: the real SOC process (``hil.soc_process``: ``python -m soc``
  on the lockstep clock) plans SAFE-TAXI clearances from the companions'
  requests, uploads them and waits for an operator's approval (or approves
  them itself, ``auto_approve``); a :class:`MavlinkRelay` on each SOC link
  carries the link faults; fault files' operator actions go through the
  console's HTTP API as the operator ``hil``. Scenario time 0 is the SOC's plan
  epoch plus its start delay (learned from the console's state), so the
  prelude lasts as long as the SOC takes. Lockstep order each tick: the relays
  forward what the companions sent, the SOC ticks, the relays forward its
  answers, the companions tick.

Faults (:mod:`hil.faults`, ``faults=`` a fault file or a :class:`FaultFile`)
are injected where the real thing would fail: mocap dropouts, noise, latency
and lost frames in the frames the QTM emulator streams; MAVLink loss and delay
at the harness's end of each FC and SOC link; an unplugged PPM serial at the
converter's input; wind at the FMU's wind inputs; an unplanned obstacle as an
extra QTM body (defined from the start, occluded until it appears, as a body
of the lab's QTM project would be); operator commands from the scripted SOC;
a companion killed (SIGKILL of its process group) and started again with the
same config. A killed companion is left out of the lockstep while it is
down; its restart happens at the tick ``restart_after_s`` later, and that
tick waits for the new process's first DONE (its clock starts at that TICK)
and for its mocap stream, as the first tick of the run does: the simulation
does not advance while a process boots, so a restart is reproducible.

Time (lockstep)
---------------
The harness owns simulation time, on the Unix scale from a fixed start
(``SIM_START_US``): each 10 ms tick it (1) publishes the mocap frame of the plant
truth at t, (2) lets the FC emulators and operators process what arrived and
send what is due at t, (3) sends TICK(t) to every companion and waits for all
DONEs, (4) reads the actuator bytes the companions wrote (stamped t), (5)
steps every plant from t to t + 10 ms with the converters' pulse widths (the
outcome on the plant state at t is checked while the companions compute, in
(3)). A camera faster than 100 Hz (``mocap_hz``, e.g. 240) is served by
stepping the plants in sub-steps to each frame time in between and
publishing those frames there: the companions have them before TICK(t + 10
ms). No wall-clock sleep decides anything; wall-clock waits
are only bounded waits for something that must happen (a DONE, a pty's
bytes, start-up).

Scenario time 0 (the clearances' epoch) is ``PRELUDE_S`` after the start:
the companions connect to mocap, request their clearances, get them uploaded
and approved in the prelude; the plants rest until then.

Outcome (on the plant truth, as ``closed_loop.simulate``): ``completed``
(every aircraft within ``goal_tolerance`` of its goal), ``collision`` (a
clearance < 0), ``deadlock`` (``deadlock_time`` without any started,
unarrived aircraft faster than 0.02 m/s), ``timeout`` (``max_time``).

Recording (``record=``, :mod:`hil.recording`): the recorder taps the emulated
peers' links and is called when a mocap frame is published, after every tick
and with the result; :mod:`hil.replay` replays such a file.

Cleanup: every process (SIGTERM, then SIGKILL of its process group), socket,
pty, FMU instance and the temporary directory go away at the end, also on an
exception or Ctrl-C (``try/finally``; asyncio turns SIGINT into cancellation).
"""
from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional

import numpy as np

from safetaxi.constants import HIL_TICK_US, SIM_START_US
from safetaxi.paths import program_env
from safetaxi.wire.lockstep import LockstepDriver
from safetaxi.wire import ppm as ppm_proto
from safetaxi.core.closed_loop import PROGRESS_SPEED
from safetaxi.files.scenario_file import load_scenario
from safetaxi.core.scenario import Scenario

from .faults import Fault, FaultFile, FaultInjector, check_expectations, check_targets, load_faults
from .mavlink_relay import MavlinkRelay
from .operator import Action, ScriptedOperator
from .processes import stop_process_group
from .scenario_run import (GEO, CompanionSetup, Plan, companion_config, crossing_clearance, hil_signing_key,
                           initial_state, make_plan, system_id_of)

PRELUDE_S = 3.0
IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
STARTUP_TIMEOUT_S = 120.0  # wall: imports + solver set-up of every companion on a loaded machine
TICK_TIMEOUT_S = 20.0  # wall: one tick of every companion
DEPLOYMENT_STEP_BUDGET_MS = 100.0  # the control period: a step longer than this misses its deadline
EPOCH_UNKNOWN_K = 1 << 40  # the scenario's start tick before the real SOC has planned (far in the future)
SOC_PLAN_TIMEOUT_S = 30.0  # simulation time: the real SOC must have planned by then
SOC_MODES = ("scripted", "real")
MOCAP_HZ = 100.0  # QTM camera frequency by default: one frame per lockstep tick
MAX_MOCAP_HZ = 1000.0
REPLAN_LEAD_S = 0.5  # a re-clearance starts this long after it is made (upload + approval take ~0.2 s)


class HarnessError(RuntimeError):
    pass


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _rot_z(theta: float) -> tuple:
    c, s = math.cos(theta), math.sin(theta)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


def _r(v: Any, nd: int = 2) -> Any:
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else round(float(v), nd)


# ====================================================================== PPM
class ActuatorPort:
    """The PPM converter on a pty, read by the harness each tick.

    Owns a :class:`PtyPpmConverter` (for its pty and firmware) but reads the
    master fd itself, so it can (a) drop bytes while "unplugged" and (b) note
    each packet's values and arrival time for the latency measurement."""

    def __init__(self, now) -> None:
        from hil.emulators.ppm_converter import PtyPpmConverter

        self.conv = PtyPpmConverter(now=now)
        self.firmware = self.conv.firmware
        self.device = self.conv.device
        self._now = now
        self.parser = ppm_proto.PacketParser()
        self.bytes_received = 0
        self.bytes_dropped = 0
        self.packets: list[tuple[float, tuple[int, ...]]] = []  # (t, values) pending latency match
        self.latencies: list[float] = []
        # every packet the companion wrote (t read, values, whether the converter was unplugged then):
        # the companion's outputs, which recordings keep and replays compare
        self.parser_packets: list[tuple[float, tuple[int, ...], bool]] = []
        self.last_output: tuple[int, ...] = tuple(self.firmware.current_values(now()))

    def read(self, unplugged: bool = False) -> int:
        chunks = []
        fd = self.conv.fileno()
        while True:
            try:
                chunk = os.read(fd, 4096)
            except BlockingIOError:
                break
            except OSError:
                break
            if not chunk:
                break
            chunks.append(chunk)
        data = b"".join(chunks)
        t = self._now()
        new = [tuple(values) for values in self.parser.feed(data)]
        self.parser_packets.extend((t, v, unplugged) for v in new)
        if data and not unplugged:
            self.bytes_received += len(data)
            self.firmware.receive(data, t)
            for v in new:
                prev = self.packets[-1][1] if self.packets else self.last_output
                if v != prev:  # only a change of the output has a latency to measure
                    self.packets.append((t, v))
                    del self.packets[:-20]  # never shown (superseded within a frame): forget
        else:
            if data:
                self.bytes_dropped += len(data)
            self.firmware.advance(t)
        return len(data)

    def collect(self, control_tick: bool, unplugged: bool = False) -> bool:
        """Read what the companion wrote in this tick; False when a control tick's packet is late.

        On a control tick the companion always writes a packet, so an empty
        read waits (bounded) for the pty to deliver it instead of stamping it
        one tick late."""
        if self.read(unplugged) == 0 and control_tick:
            if not self.wait_packet(0.5):
                return False
            self.read(unplugged)
        return True

    def wait_packet(self, timeout_s: float = 0.5) -> bool:
        """Bounded wait until at least one more byte arrives (the pty's flip buffer)."""
        import select

        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            r, _, _ = select.select([self.conv.fileno()], [], [], max(0.0, end - time.monotonic()))
            if r:
                return True
        return False

    def output(self, t: float) -> tuple[int, ...]:
        """Pulse widths on the PPM output at t; matches pending packets for latency."""
        vals = tuple(self.firmware.pulse_widths(t))
        for i in range(len(self.packets) - 1, -1, -1):
            t_in, pv = self.packets[i]
            if pv == vals and vals != self.last_output:
                self.latencies.append(t - t_in)  # the newest one shown; older ones were superseded
                del self.packets[: i + 1]
                break
        self.last_output = vals
        return vals

    def close(self) -> None:
        self.conv.close()


# ====================================================================== companions
@dataclass
class CompanionProc:
    aircraft: str
    setup: CompanionSetup
    proc: subprocess.Popen
    stderr_path: Path
    stderr_file: Any
    addr: tuple[str, int]

    def stderr_tail(self, n: int = 2000) -> str:
        try:
            self.stderr_file.flush()
            return self.stderr_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def close(self) -> None:
        """Stop the process and whatever it left in its group (SIGTERM, then SIGKILL)."""
        stop_process_group(self.proc)
        try:
            self.stderr_file.close()
        except Exception:
            pass


def start_companion(scenario: Scenario, setup: CompanionSetup, key: bytes) -> CompanionProc:
    """``python -m companion`` with the harness's generated config, in its own process group.

    Writes the key file and the config into ``setup.dir`` (the process's
    working directory: its signing state and flight log end up there)."""
    d = setup.dir
    setup.key_file.write_text(key.hex() + "\n")
    os.chmod(setup.key_file, 0o600)
    (d / f"{setup.aircraft.id}.toml").write_text(companion_config(scenario, setup))
    return spawn_companion(setup)


def spawn_companion(setup: CompanionSetup) -> CompanionProc:
    """``python -m companion`` with the config already in ``setup.dir`` (a restart: the same
    config and state dir; stderr appended, so a restart's output follows the killed process's)."""
    d = setup.dir
    err_path = d / "stderr.txt"
    err = open(err_path, "ab")
    env = program_env()
    proc = subprocess.Popen([sys.executable, "-m", "companion", "--config", str(d / f"{setup.aircraft.id}.toml")],
                            cwd=str(d), env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                            start_new_session=True)
    return CompanionProc(setup.aircraft.id, setup, proc, err_path, err, ("127.0.0.1", setup.lockstep_port))


async def stop_companions(comps: list[CompanionProc], timeout_s: float = 20.0) -> dict[str, Optional[int]]:
    """SIGTERM every companion (its shutdown sends the safe command), then wait; exit codes (None: still running)."""
    for c in comps:
        if c.proc.poll() is None:
            try:
                os.killpg(c.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    codes: dict[str, Optional[int]] = {}
    end = time.monotonic() + timeout_s
    for c in comps:
        while c.proc.poll() is None and time.monotonic() < end:
            await asyncio.sleep(0.02)
        codes[c.aircraft] = c.proc.poll()
    return codes


# ====================================================================== the harness
@dataclass(frozen=True)
class ObstacleBody:
    """A body that is not an aircraft: a scenario obstacle (on the floor throughout,
    moving from scenario time 0) or a fault's unplanned one (on the floor over
    [t_on, t_off), moving from t_on)."""

    p0: np.ndarray  # ENU m
    v: np.ndarray  # ENU m/s
    radius: float  # m
    t_move: float = 0.0
    t_on: float = -math.inf
    t_off: float = math.inf
    fault: Optional[int] = None  # index of the obstacle fault

    def position(self, t_scn: float) -> Optional[np.ndarray]:
        """Where it is at scenario time t; None while it is not on the floor."""
        if not self.t_on <= t_scn < self.t_off:
            return None
        return self.p0 + max(0.0, t_scn - self.t_move) * self.v


@dataclass
class AircraftSim:
    spec: Any
    system_id: int
    key: bytes
    plant: Any = None
    ppm: Optional[ActuatorPort] = None
    fc: Any = None
    op: Any = None  # the SOC side of its link: a ScriptedOperator, or the MavlinkRelay to the real SOC
    comp: Optional[CompanionProc] = None
    killed: list[CompanionProc] = field(default_factory=list)  # processes a kill fault ended
    down: bool = False  # its companion is killed and not restarted yet
    goal: np.ndarray = field(default_factory=lambda: np.zeros(2))
    arrival_s: Optional[float] = None
    v_trace: list[tuple[float, float]] = field(default_factory=list)  # (t, v) every 0.1 s
    x_trace: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


class Harness:
    def __init__(self, scenario_path: str | os.PathLike, method: str = "safetaxi", speed: Any = "lockstep",
                 faults: Any = None, record: Optional[str | os.PathLike] = None,
                 keep_dir: Optional[str | os.PathLike] = None, verbose: bool = False, soc: str = "scripted",
                 auto_approve: bool = True, web_port: int = 0, soc_accounts: Optional[str | os.PathLike] = None,
                 on_console: Any = None, mocap_hz: float = MOCAP_HZ) -> None:
        self.scenario_path = Path(scenario_path)
        self.scenario: Scenario = load_scenario(self.scenario_path)
        self.method = method
        self.speed = speed
        if speed == "lockstep" or speed is None:
            self.rt_factor = None
        else:
            self.rt_factor = float(speed)
            if not self.rt_factor > 0:
                raise ValueError(f"speed {speed!r}: use 'lockstep' or a real-time factor > 0")
        if faults is None:
            self.fault_file = FaultFile()
        elif isinstance(faults, FaultFile):
            self.fault_file = faults
        else:
            self.fault_file = load_faults(faults)
        ids = [a.id for a in self.scenario.aircraft]
        check_targets(self.fault_file, ids, ids + [o.id for o in self.scenario.obstacles])
        if self.fault_file.max_time is not None:
            self.scenario = replace(self.scenario, max_time=self.fault_file.max_time)
        self.fault_list: list[Fault] = list(self.fault_file.faults)
        self.injector = FaultInjector(self.fault_list, seed=self.scenario.seed)
        if soc not in SOC_MODES:
            raise ValueError(f"soc {soc!r}: use one of {', '.join(SOC_MODES)}")
        if soc == "real" and method != "safetaxi":
            raise ValueError(f"the real SOC plans SAFE-TAXI clearances only; run {method} with the scripted SOC")
        self.soc_mode = soc
        if not MOCAP_HZ <= float(mocap_hz) <= MAX_MOCAP_HZ:
            raise ValueError(f"mocap rate {mocap_hz!r} Hz: use {MOCAP_HZ:.0f} .. {MAX_MOCAP_HZ:.0f} "
                             f"(the lockstep tick is {1e6 / HIL_TICK_US:.0f} Hz; frames in between come from sub-steps)")
        self.mocap_hz = float(mocap_hz)
        self._frame_j = 0  # the next camera frame to capture (frame j at j / mocap_hz from T0)
        self.auto_approve = auto_approve
        self.web_port = int(web_port)
        self.soc_accounts = Path(soc_accounts) if soc_accounts else None
        self.on_console = on_console
        self.soc: Any = None  # hil.soc_process.SocProcess
        self.soc_lockstep: Optional[LockstepDriver] = None
        self.soc_actions: list[tuple[float, str, str, int]] = []  # (scenario time, aircraft, command, fault)
        self.soc_commands: list[dict[str, Any]] = []
        self.soc_final: dict[str, Any] = {}
        if soc == "real" and self.soc_accounts is not None and \
                any(self.injector.operator_actions(a.id) for a in self.scenario.aircraft):
            raise ValueError("operator faults need the harness's own operator account (no soc_accounts)")
        self.record = Path(record) if record else None
        self.keep_dir = Path(keep_dir) if keep_dir else None
        self.verbose = verbose
        self.tmp: Optional[Path] = None
        self.aircraft: dict[str, AircraftSim] = {}
        self.qtm: Any = None
        self.lockstep: Optional[LockstepDriver] = None
        self.k = 0
        self.frame = 0
        self.plan: Optional[Plan] = None
        self.epoch_k = int(round(PRELUDE_S * 1e6 / HIL_TICK_US))
        self.obstacles = {o.id: ObstacleBody(np.array(o.position, float), np.array(o.velocity, float), o.radius)
                          for o in self.scenario.obstacles}
        for i, f in self.injector.of_kind("obstacle"):
            p = f.params
            self.obstacles[p["id"]] = ObstacleBody(np.array(p["position"], float), np.array(p["velocity"], float),
                                                   p["radius"], f.t0, f.t0, f.t1, i)
        self.obs_min_clear = {oid: math.inf for oid in self.obstacles}
        self.min_clear: list[float] = []
        self.min_h: list[float] = []
        self.entered: dict[str, list[str]] = {i.id: [] for i in self.scenario.intersections}
        self.wall = {}
        self.ppm_late = 0
        self.lag_s: list[float] = []  # real-time mode: lateness of the ticks done after their wall time
        self.control_ticks_late = 0  # real-time mode: control ticks done more than a control period late
        self.recorder: Any = None
        self._wag: Any = None
        # frames captured, not yet delivered (mocap latency): (due tick, frame, QTM us, poses)
        self._mocap_queue: deque[tuple[int, int, int, dict[str, Any]]] = deque()
        self._kills_done: set[int] = set()
        self._restarts_done: set[int] = set()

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

    @property
    def epoch_unix(self) -> float:
        """Unix (simulation) time of scenario time 0."""
        return (SIM_START_US + self.epoch_k * HIL_TICK_US) / 1e6

    # ------------------------------------------------------------ set-up
    async def _setup(self) -> None:
        from hil.emulators.flight_controller import MODE_MANUAL, FlightControllerEmulator
        from hil.emulators.qtm_server import QtmServer
        from sim_models.plant import TaxiPlant

        sc = self.scenario
        if self.keep_dir is not None:
            self.keep_dir.mkdir(parents=True, exist_ok=True)
            self.tmp = Path(tempfile.mkdtemp(prefix="hil-", dir=self.keep_dir))
        else:
            self.tmp = Path(tempfile.mkdtemp(prefix="safetaxi-hil-"))
        if self.soc_mode == "real":
            self.epoch_k = EPOCH_UNKNOWN_K
        else:
            self.plan = make_plan(sc, self.method, self.epoch_unix)
        system_ids = {spec.id: system_id_of(i) for i, spec in enumerate(sc.aircraft)}
        bodies = [a.id for a in sc.aircraft] + list(self.obstacles)
        self.qtm = QtmServer("127.0.0.1", 0, bodies, frequency_hz=self.mocap_hz)
        await self.qtm.start()
        for spec in sc.aircraft:
            a = AircraftSim(spec, system_ids[spec.id], hil_signing_key(sc.seed, spec.id),
                            goal=np.array(spec.waypoints[-1], float))
            self.aircraft[spec.id] = a
        if self.soc_mode == "real":
            await self._start_soc()
        for spec in sc.aircraft:
            a = self.aircraft[spec.id]
            x0 = initial_state(spec)
            a.state = x0
            a.plant = TaxiPlant(params=dict(spec.plant), start_state=x0, instance_name=spec.id)
            a.ppm = ActuatorPort(self.now)
            aid = spec.id
            a.fc = FlightControllerEmulator(system_id=a.system_id, key=a.key, mode=MODE_MANUAL, armed=True,
                                            drop=lambda d, now, aid=aid: self.injector.link_drop(aid, "fc", self.t_scn),
                                            delay=lambda d, now, aid=aid: self.injector.link_delay(aid, "fc", self.t_scn))
            soc_drop = lambda d, now, aid=aid: self.injector.link_drop(aid, "soc", self.t_scn)  # noqa: E731
            soc_delay = lambda d, now, aid=aid: self.injector.link_delay(aid, "soc", self.t_scn)  # noqa: E731
            if self.soc is not None:
                a.op = MavlinkRelay(aid, a.system_id, ("127.0.0.1", self.soc.mavlink_port), drop=soc_drop,
                                    delay=soc_delay)
                self.soc_actions += [(t, aid, kind, i) for t, kind, i in self.injector.operator_actions(aid)]
            else:
                actions = tuple(Action(t, kind, i) for t, kind, i in self.injector.operator_actions(aid))
                a.op = ScriptedOperator(aid, a.system_id, a.key, GEO, actions=actions, time_offset=self.epoch_unix,
                                        drop=soc_drop, delay=soc_delay, replan=lambda aid=aid: self._replan(aid))
                a.op.set_clearance(self.plan.clearances[aid])
        self.soc_actions.sort()
        if self.method == "wait-and-go":
            self._wag = _WaitAndGoSoc(self)
        self.lockstep = LockstepDriver()
        await self.lockstep.open()
        extra = {oid: o.radius for oid, o in self.obstacles.items() if o.fault is not None}
        addrs = []
        for spec in sc.aircraft:
            a = self.aircraft[spec.id]
            d = self.tmp / spec.id
            d.mkdir()
            setup = CompanionSetup(spec, a.system_id, a.fc.port, a.op.port, self.qtm.port, a.ppm.device,
                                   _free_udp_port(), d, d / "signing.key", extra_obstacles=extra)
            a.comp = start_companion(sc, setup, a.key)
            addrs.append(a.comp.addr)
        self.lockstep.members = addrs
        if self.record is not None:
            from .recording import Recorder

            self.recorder = Recorder(self.record, self)

    async def _start_soc(self) -> None:
        from .soc_process import SocProcess

        port = _free_udp_port()
        soc_dir = self.tmp / "soc"
        soc_dir.mkdir()
        for aid, a in self.aircraft.items():  # the SOC's own copy of each aircraft's key, as deployed
            key_file = soc_dir / f"{aid}.key"
            key_file.write_text(a.key.hex() + "\n")
            os.chmod(key_file, 0o600)
        self.soc = SocProcess(soc_dir, self.scenario_path,
                              [(aid, a.system_id, soc_dir / f"{aid}.key") for aid, a in self.aircraft.items()],
                              lockstep_port=port, auto_approve=self.auto_approve, web_port=self.web_port,
                              accounts_file=self.soc_accounts)
        await self.soc.start()
        self.soc_lockstep = LockstepDriver([("127.0.0.1", port)])
        await self.soc_lockstep.open()
        if self.on_console is not None:
            self.on_console(self.soc)

    async def _soc_step(self, timeout_s: float) -> None:
        """The real SOC's part of a tick (see the module text for the order)."""
        now = self.now()
        for a in self.aircraft.values():
            a.op.step(now)
        await self.soc_lockstep.tick(self.t_us, timeout_s, on_wait=self._alive)
        for a in self.aircraft.values():
            a.op.step(now)
        if self.epoch_k == EPOCH_UNKNOWN_K and self.k % 10 == 0:
            st = await self.soc.state()
            sched = st.get("schedule")
            if sched and sched.get("epoch") is not None:
                t0 = float(sched["epoch"]) + self.soc.start_delay_s
                self.epoch_k = int(round((t0 * 1e6 - SIM_START_US) / HIL_TICK_US))
            elif self.k * HIL_TICK_US / 1e6 > SOC_PLAN_TIMEOUT_S:
                raise HarnessError(f"the SOC planned no clearance within {SOC_PLAN_TIMEOUT_S:.0f} s "
                                   f"(simulation time):\n{self.soc.stderr_tail()}")
        t = self.t_scn
        while self.soc_actions and self.soc_actions[0][0] <= t + 1e-9:
            t_act, aid, what, fault = self.soc_actions.pop(0)
            r = await self.soc.command(aid, what)
            if r["status"] == 200:
                self.injector.hit(fault)
            self.soc_commands.append({"t": round(t, 3), "planned_t": t_act, "aircraft": aid, "command": what, **r})

    def _alive(self) -> None:
        if self.soc is not None and not self.soc.alive():
            raise HarnessError(f"the SOC exited with {self.soc.proc.returncode}:\n{self.soc.stderr_tail()}")
        for a in self.aircraft.values():
            if a.comp is not None and not a.down and a.comp.proc.poll() is not None:
                raise HarnessError(f"companion {a.spec.id} exited with {a.comp.proc.returncode}:\n"
                                   + a.comp.stderr_tail())

    # ------------------------------------------------------------ one tick
    def _frame_us(self, j: int) -> int:
        """Capture time of camera frame j, microseconds since T0."""
        return int(round(j * 1e6 / self.mocap_hz))

    def _publish_mocap(self) -> None:
        """Capture the camera frame due at this tick's time (every tick at 100 Hz; at a higher
        camera rate the frames between ticks are captured in ``_step_plants``)."""
        if self._frame_us(self._frame_j) <= self.k * HIL_TICK_US:
            self._capture(self._frame_us(self._frame_j), self.now())
            self._frame_j += 1

    def _capture(self, ts_us: int, log_t: float) -> None:
        """Capture one frame at ``ts_us`` (plant truth, which is at that time, through the mocap
        faults, QTM mm) and deliver every captured frame that is due, in capture order.
        ``log_t``: the harness time it reaches the companions by (for the recording)."""
        t = (ts_us - self.epoch_k * HIL_TICK_US) / 1e6  # scenario time of the capture
        truth: dict[str, Any] = {}
        for aid, a in self.aircraft.items():
            px, py, th, _v = a.state
            truth[aid] = ((px * 1000.0, py * 1000.0, 0.0), _rot_z(th))
        for oid, ob in self.obstacles.items():
            p = ob.position(t)
            if p is None:
                continue  # not on the floor: occluded (NaN), as QTM reports a defined body it cannot see
            truth[oid] = ((float(p[0]) * 1000.0, float(p[1]) * 1000.0, 0.0), IDENTITY)
            if ob.fault is not None:
                self.injector.hit(ob.fault)
        poses = {name: self.injector.mocap_noise(name, t, *pose) for name, pose in truth.items()
                 if not self.injector.mocap_hidden(name, t)}
        self.frame += 1  # QTM numbers every camera frame, also a lost one
        if not self.injector.frame_dropped(t):
            late_us = int(round(self.injector.mocap_latency(t) * 1e6))
            self._mocap_queue.append((ts_us + late_us, self.frame, ts_us, poses))
        while self._mocap_queue and self._mocap_queue[0][0] <= ts_us:
            _due, fn, ts, p = self._mocap_queue.popleft()
            self.qtm.publish(fn, ts, p)  # stamped with the capture time, as QTM does
            if self.recorder is not None:
                self.recorder.mocap(log_t, fn, ts, p)

    def _live(self) -> int:
        return sum(1 for a in self.aircraft.values() if not a.down)

    async def _wait_streaming(self, n: int) -> None:
        """Bounded wall wait until exactly n companions stream mocap (one per live companion)."""
        end = time.monotonic() + STARTUP_TIMEOUT_S
        while self.qtm.streaming_client_count != n:
            self._alive()
            if time.monotonic() > end:
                raise HarnessError(f"{self.qtm.streaming_client_count} companions stream mocap, expected {n}")
            await asyncio.sleep(0.02)

    async def _kill(self, a: AircraftSim) -> None:
        c = a.comp
        try:
            os.killpg(c.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            c.proc.wait(5)  # SIGKILL: at once
        except subprocess.TimeoutExpired:
            raise HarnessError(f"companion {a.spec.id} (pid {c.proc.pid}) survived SIGKILL") from None
        c.stderr_file.close()
        a.killed.append(c)
        a.down = True
        self.lockstep.leave(c.addr)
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
                a.comp = spawn_companion(a.comp.setup)  # same config, same state dir
                a.down = False
                self.lockstep.join(a.comp.addr)
                joining = True
        return joining

    def _replan(self, aid: str) -> Any:
        """The SOC's re-clearance of an aircraft that lost its clearance: the rest of its
        route from where it stands (as mocap sees it), starting REPLAN_LEAD_S from now,
        without a slot (the aircraft's D-CBF separates it from the others)."""
        from safetaxi.core.planner import route_of

        a = self.aircraft[aid]
        route = route_of(a.spec, self.scenario.controller.phi_max)
        s = float(route.project(np.array(a.state[:2])))
        return crossing_clearance(self.scenario, a.spec, s, self.t_scn + REPLAN_LEAD_S, self.plan.epoch,
                                  a.system_id, clearance_id=a.op.clearance.clearance_id + 1)

    async def _tick(self, timeout_s: float = TICK_TIMEOUT_S, while_waiting: Any = None) -> None:
        now = self.now()
        joining = await self._companion_faults()
        self._publish_mocap()
        for a in self.aircraft.values():
            a.fc.step(now)
        if self.soc is not None:
            await self._soc_step(timeout_s)
        else:
            for a in self.aircraft.values():
                a.op.step(now)
        if self._wag is not None:
            self._wag.update()
        await self.lockstep.tick(self.t_us, STARTUP_TIMEOUT_S if joining else timeout_s, on_wait=self._alive,
                                 while_waiting=while_waiting)
        if joining:
            await self._wait_streaming(self._live())
        control_tick = self.k % 10 == 0  # every companion's control grid (0.1 s from T0): one packet each
        t = self.t_scn
        for aid, a in self.aircraft.items():
            if not a.ppm.collect(control_tick and self.k > 0 and not a.down, self.injector.ppm_unplugged(aid, t)):
                self.ppm_late += 1

    def _step_plants(self) -> None:
        """Every plant from this tick to the next with the pulse widths on the PPM outputs now;
        in sub-steps at a camera rate above 100 Hz, capturing each frame in between (the
        companions get those before the next TICK, as mocap faster than their loop)."""
        now = self.now()
        t0_us, t1_us = self.k * HIL_TICK_US, (self.k + 1) * HIL_TICK_US
        cuts = []
        while self._frame_us(self._frame_j) < t1_us:
            cuts.append(self._frame_us(self._frame_j))
            self._frame_j += 1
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
                self._capture(end_us, (SIM_START_US + t1_us) / 1e6)
            t_us = end_us

    # ------------------------------------------------------------ outcome
    def _safety(self) -> tuple[float, float]:
        # scalar math, not numpy: every tick, every pair (2-vectors cost more in numpy calls)
        d_safe = self.scenario.controller.d_safe
        ids = list(self.aircraft)
        clear, hmin = math.inf, math.inf
        t = self.t_scn
        obstacles = [(oid, ob, ob.position(t)) for oid, ob in self.obstacles.items()]
        for n, i in enumerate(ids):
            ai = self.aircraft[i]
            px, py = ai.state[0], ai.state[1]
            for j in ids[n + 1:]:
                aj = self.aircraft[j]
                dist = math.hypot(px - aj.state[0], py - aj.state[1])
                clear = min(clear, dist - ai.spec.radius - aj.spec.radius)
                hmin = min(hmin, dist ** 2 - (aj.spec.radius + d_safe) ** 2, dist ** 2 - (ai.spec.radius + d_safe) ** 2)
            for oid, ob, q in obstacles:
                if q is None:
                    continue
                dist = math.hypot(px - float(q[0]), py - float(q[1]))
                c = dist - ai.spec.radius - ob.radius
                self.obs_min_clear[oid] = min(self.obs_min_clear[oid], c)
                clear = min(clear, c)
                hmin = min(hmin, dist ** 2 - (ob.radius + d_safe) ** 2)
        return clear, hmin

    def _check(self, last_progress: float) -> tuple[Optional[str], float]:
        """Outcome at the current tick (plant truth), once the scenario started."""
        sc = self.scenario
        t = self.t_scn
        clear, hmin = self._safety()
        sample = self.k % 10 == 0
        if sample:
            self.min_clear.append(clear)
            self.min_h.append(hmin)
            for a in self.aircraft.values():
                a.v_trace.append((round(t, 3), a.state[3]))
                a.x_trace.append((round(t, 3), *a.state))
        if clear < 0:
            self.min_clear.append(clear)
            self.min_h.append(hmin)
            return "collision", last_progress
        for aid, a in self.aircraft.items():
            px, py = a.state[0], a.state[1]
            if a.arrival_s is None and math.hypot(px - a.goal[0], py - a.goal[1]) <= sc.goal_tolerance:
                a.arrival_s = round(t, 3)
            for inter in sc.intersections:
                if aid not in self.entered[inter.id] and \
                        math.hypot(px - inter.center[0], py - inter.center[1]) < inter.radius:
                    self.entered[inter.id].append(aid)
        if all(a.arrival_s is not None for a in self.aircraft.values()):
            return "completed", last_progress
        if sample:
            active = [a for a in self.aircraft.values() if a.arrival_s is None and t >= a.spec.start_time]
            waiting = any(t < a.spec.start_time for a in self.aircraft.values())
            if self.soc is not None and not self.auto_approve:  # an operator decides when they start
                waiting = waiting or any(not self._has_taxied(a) for a in active)
            if waiting or any(a.state[3] > PROGRESS_SPEED for a in active):
                last_progress = t
            elif t - last_progress >= sc.deadlock_time:
                return "deadlock", last_progress
        if t >= sc.max_time - 1e-9:
            return "timeout", last_progress
        return None, last_progress

    # ------------------------------------------------------------ run
    async def run(self) -> dict[str, Any]:
        wall0 = time.monotonic()
        try:
            await self._setup()
            wall_setup = time.monotonic()
            # first TICK: sets every companion's clock; start-up (imports, solver) before its DONE
            await self._tick(STARTUP_TIMEOUT_S)
            if self.recorder is not None:
                self.recorder.tick(self.now())
            await self._wait_streaming(len(self.aircraft))
            self._step_plants()
            wall_start = time.monotonic()
            outcome, last_progress = None, 0.0

            def check() -> None:  # on the plant state at k: runs while the companions compute tick k
                nonlocal outcome, last_progress
                if self.k >= self.epoch_k:
                    outcome, last_progress = self._check(last_progress)

            while outcome is None:
                self.k += 1
                await self._tick(while_waiting=check)
                if self.recorder is not None:
                    self.recorder.tick(self.now())
                if outcome is not None:
                    break
                self._step_plants()
                if self.rt_factor is not None:
                    due = wall_start + (self.k * HIL_TICK_US / 1e6) / self.rt_factor
                    delay = due - time.monotonic()
                    if delay > 0:
                        await asyncio.sleep(delay)
                    else:  # behind the wall clock: how late this tick's work was done
                        self.lag_s.append(-delay)
                        if self.k % 10 == 0 and -delay > DEPLOYMENT_STEP_BUDGET_MS / 1000.0:
                            self.control_ticks_late += 1
            wall_end = time.monotonic()
            if self.soc is not None:
                await self._collect_soc()
            self.wall = {"setup_s": wall_setup - wall0, "startup_s": wall_start - wall_setup,
                         "run_s": wall_end - wall_start}
            codes = await self._stop_companions()
            if self.soc is not None:
                self.soc_final["exit_code"] = await self.soc.stop()
            result = self._result(outcome, codes)
            if self.recorder is not None:
                self.recorder.finish(result)  # merges the companions' flight logs: they are stopped now
            return result
        finally:
            await self._cleanup()

    async def _collect_soc(self) -> None:
        """What the SOC planned and recorded (its console state and audit trail) at the end."""
        st = await self.soc.state()
        rows = await self.soc.audit()
        sched = st.get("schedule") or {}
        self.soc_final = {
            "console": self.soc.web_url,
            "clock": "lockstep",
            "auto_approve": self.auto_approve,
            "plan_epoch_unix": sched.get("epoch"),
            "planned_order": {i["id"]: i["order"] for i in sched.get("intersections", [])},
            "queue": {q["aircraft"]: q["status"] for q in st.get("queue", [])},
            "alerts": [a.get("kind") for a in st.get("alerts", [])],
            "audit_rows": dict(sorted(Counter(r["kind"] for r in rows).items())),
            "decisions": [[r["operator"], r["aircraft"], r["details"].get("command")] for r in rows
                          if r["kind"] == "decision"],
        }

    async def _stop_companions(self) -> dict[str, Optional[int]]:
        codes = await stop_companions([a.comp for a in self.aircraft.values() if a.comp is not None])
        # the final safe commands
        for a in self.aircraft.values():
            try:
                a.ppm.read()
            except Exception:
                pass
        return codes

    async def _cleanup(self) -> None:
        for c in [c for a in self.aircraft.values() for c in (*a.killed, a.comp) if c is not None]:
            c.close()
        if self.recorder is not None:
            try:
                self.recorder.close()
            except Exception:
                pass
        for a in self.aircraft.values():
            for obj in (a.op, a.fc, a.ppm, a.plant):
                if obj is not None:
                    try:
                        obj.close()
                    except Exception:
                        pass
        if self.lockstep is not None:
            self.lockstep.close()
        if self.soc_lockstep is not None:
            self.soc_lockstep.close()
        if self.soc is not None:
            try:
                await self.soc.stop()  # idempotent: the normal end already stopped it
            except Exception:
                pass
        if self.qtm is not None:
            try:
                await asyncio.wait_for(self.qtm.stop(), 5)
            except Exception:
                pass
        if self.tmp is not None and self.keep_dir is None:
            shutil.rmtree(self.tmp, ignore_errors=True)

    # ------------------------------------------------------------ result
    def _soc_summary(self, a: AircraftSim) -> dict[str, Any]:
        """The SOC side's view of one aircraft (states and STATUSTEXTs in scenario time)."""
        if self.soc is not None:
            return a.op.summary(self.epoch_unix)
        return {**a.op.summary(), "statustexts": [[t, text] for t, text in a.op.texts]}

    def _has_taxied(self, a: AircraftSim) -> bool:
        from safetaxi.wire.mavlink.dialect import TaxiState

        return any(code == TaxiState.TAXIING.code for _t, code in a.op.states)

    def _flight_logs(self, a: AircraftSim) -> dict[str, Any]:
        from safetaxi.files.flightlog import read_messages

        solve, step, sources = [], [], Counter()
        first_tracked: dict[str, float] = {}  # obstacle body -> scenario time the controller first had it
        if a.comp is None:
            return {"solve_ms": solve, "step_ms": step, "sources": sources, "first_tracked": first_tracked}
        epoch = self.epoch_unix
        for f in sorted((a.comp.setup.dir / "log").glob("*.mcap")):  # a restart's files included
            try:
                for _s, ch, m in read_messages(str(f)):
                    if ch.topic != "/controller":
                        continue
                    d = json.loads(m.data)
                    for name in d.get("obstacles", ()):
                        t = round(m.log_time / 1e9 - epoch, 3)
                        first_tracked[name] = min(first_tracked.get(name, math.inf), t)
                    if d.get("solve_ms") is not None:
                        solve.append(float(d["solve_ms"]))
                    if d.get("step_ms") is not None:
                        step.append(float(d["step_ms"]))
                    sources[d.get("source", "?")] += 1
            except Exception as exc:  # a damaged log must not hide the run's result
                sources[f"log_error:{type(exc).__name__}"] += 1
        return {"solve_ms": solve, "step_ms": step, "sources": sources, "first_tracked": first_tracked}

    def _result(self, outcome: str, codes: dict[str, Optional[int]]) -> dict[str, Any]:
        sc = self.scenario
        dt = 0.1
        arrivals = {aid: a.arrival_s for aid, a in self.aircraft.items()}
        comp_time = max(arrivals.values()) if outcome == "completed" else None
        acc_vars: dict[str, Optional[float]] = {}
        for aid, a in self.aircraft.items():
            tr = np.array(a.v_trace) if a.v_trace else np.zeros((0, 2))
            if len(tr) < 3:
                acc_vars[aid] = None
                continue
            end = a.arrival_s if a.arrival_s is not None else tr[-1, 0]
            acc = np.diff(tr[:, 1]) / dt
            mask = (tr[:-1, 0] >= a.spec.start_time) & (tr[:-1, 0] < end)
            acc_vars[aid] = float(np.var(acc[mask])) if mask.any() else None
        vals = [v for v in acc_vars.values() if v is not None]
        avg_acc_var = float(np.mean(vals)) if vals and outcome == "completed" else None
        logs = {aid: self._flight_logs(a) for aid, a in self.aircraft.items()}
        solve = [x for l in logs.values() for x in l["solve_ms"] if math.isfinite(x)]
        steps = [x for l in logs.values() for x in l["step_ms"] if math.isfinite(x)]
        ms = np.array(solve) if solve else np.array([np.nan])
        fallbacks: Counter = Counter()
        for l in logs.values():
            for k, v in l["sources"].items():
                if k != "mpc":
                    fallbacks[k] += v
        lat = [x for a in self.aircraft.values() for x in a.ppm.latencies]
        sim_s = (self.k - self.epoch_k) * HIL_TICK_US / 1e6
        total_sim_s = self.k * HIL_TICK_US / 1e6
        run_wall = self.wall.get("run_s", float("nan"))
        links: dict[str, Any] = {"qtm": {"frames_published": self.qtm.frames_published,
                                         "frames_sent": self.qtm.frames_sent,
                                         "frames_dropped": self.qtm.frames_dropped},
                                 "lockstep": {"ticks": self.lockstep.seq, "resends": self.lockstep.resends,
                                              "rejected": self.lockstep.rejected}}
        for aid, a in self.aircraft.items():
            fw = a.ppm.firmware
            links[aid] = {
                "fc": a.fc.summary(),
                "soc": {k: v for k, v in self._soc_summary(a).items() if k not in ("states", "statustexts")},
                "soc_telemetry_hz": {k: _r(v / max(total_sim_s, 1e-9), 1) for k, v in sorted(a.op.telemetry.items())},
                "ppm": {"bytes": a.ppm.bytes_received, "bytes_dropped": a.ppm.bytes_dropped,
                        "valid_packets": fw.valid_packets, "bad_checksums": fw.bad_checksums,
                        "watchdog_trips": fw.watchdog_trips},
            }
        result: dict[str, Any] = {
            "scenario": sc.name,
            "method": self.method,
            "outcome": outcome,
            "comp_time_s": _r(comp_time),
            "avg_acc_var": _r(avg_acc_var, 4),
            "min_clearance_m": _r(min(self.min_clear), 4) if self.min_clear else None,
            "min_cbf_h": _r(min(self.min_h), 5) if self.min_h else None,
            "collisions": 1 if outcome == "collision" else 0,
            "passing_order": self.entered,
            "solve_ms": {"median": _r(float(np.median(ms)), 3), "p99": _r(float(np.percentile(ms, 99)), 3),
                         "max": _r(float(np.max(ms)), 3)},
            "fallbacks": dict(sorted(fallbacks.items())),
            "aircraft": [{"id": aid, "arrival_s": _r(a.arrival_s), "acc_var": _r(acc_vars[aid], 4),
                          "states": self._soc_summary(a)["states"],
                          # the SOC's view of why (e.g. "safe stop: solver"), for reading a faulted run
                          "statustexts": self._soc_summary(a)["statustexts"]}
                         for aid, a in self.aircraft.items()],
            "hil": {
                "speed": "lockstep" if self.rt_factor is None else self.rt_factor,
                "sim_time_s": round(sim_s, 2),
                "prelude_s": round(self.epoch_k * HIL_TICK_US / 1e6, 2),
                "total_sim_s": round(total_sim_s, 2),
                "wall_time_s": _r(run_wall, 2),
                "wall_setup_s": _r(self.wall.get("setup_s"), 2),
                "wall_startup_s": _r(self.wall.get("startup_s"), 2),
                "real_time_factor": _r(total_sim_s / run_wall, 2) if run_wall and run_wall > 0 else None,
                "control_steps": len(steps),
                "deadline_misses": sum(1 for s in steps if s > DEPLOYMENT_STEP_BUDGET_MS),
                "step_ms": {"median": _r(float(np.median(steps)), 3) if steps else None,
                            "max": _r(float(np.max(steps)), 3) if steps else None},
                "actuator_latency_ms": {"median": _r(float(np.median(lat)) * 1000, 1) if lat else None,
                                        "max": _r(float(np.max(lat)) * 1000, 1) if lat else None,
                                        "samples": len(lat),
                                        "what": "sim time from the control step's command (serial write) to "
                                                "the first PPM frame carrying it"},
                "ppm_late_reads": self.ppm_late,
                "realtime": None if self.rt_factor is None else {
                    "ticks": self.k, "ticks_behind": len(self.lag_s),
                    "max_lag_ms": _r(max(self.lag_s, default=0.0) * 1000, 1),
                    "control_ticks_late": self.control_ticks_late,
                    "what": "wall-clock lateness of a tick's work against its due time (speed factor); "
                            "control_ticks_late: control ticks more than one 100 ms period late"},
                "links": links,
                "companion_exit_codes": codes,
                "planned_order": self.plan.planned_order if self.plan else {},
            },
        }
        if self._wag is not None:
            result["hil"]["planned_order"] = {self._wag.zone: list(self._wag.grants)}
        if self.soc is not None:
            result["hil"]["planned_order"] = self.soc_final.get("planned_order", {})
            result["soc"] = {k: v for k, v in self.soc_final.items() if k != "planned_order"}
            result["soc"]["commands"] = self.soc_commands
        import hashlib

        h = hashlib.sha256()
        for aid, a in self.aircraft.items():
            h.update(aid.encode())
            h.update(np.round(np.array(a.x_trace, float), 6).tobytes())
        result["hil"]["trace_sha256"] = h.hexdigest()
        result["hil"]["companion_pids"] = {aid: a.comp.proc.pid for aid, a in self.aircraft.items() if a.comp}
        result["hil"]["killed_companion_pids"] = {aid: [c.proc.pid for c in a.killed]
                                                  for aid, a in self.aircraft.items() if a.killed}
        result["hil"]["obstacles"] = {
            oid: {"min_clearance_m": _r(self.obs_min_clear[oid], 4),
                  "first_tracked_s": {aid: l["first_tracked"][oid] for aid, l in logs.items()
                                      if oid in l["first_tracked"]}}
            for oid in self.obstacles}
        if self.soc is None:
            for a in self.aircraft.values():
                for act in a.op.performed:
                    self.injector.hit(act.tag)
        result["faults"] = self._fault_report(result)
        return result

    def _fault_report(self, result: dict) -> list[dict[str, Any]]:
        speeds = {aid: a.v_trace for aid, a in self.aircraft.items()}
        states = {aid: [(t, s) for t, s in self._soc_summary(a)["states"]] for aid, a in self.aircraft.items()}
        resumes = {aid: [t for t, k, _i in self.injector.operator_actions(aid) if k == "resume"]
                   for aid in self.aircraft}
        out = []
        for i, f in enumerate(self.fault_list):
            checks = check_expectations(f, result, speeds, states, resumes)
            out.append({"fault": f.describe(), "kind": f.kind, "injected": self.injector.injected.get(i, 0),
                        "checks": checks, "ok": all(c["ok"] for c in checks)})
        return out


class _WaitAndGoSoc:
    """The SOC's side of wait-and-go through the harness: approach clearances,
    then one crossing clearance at a time, by priority, when the granted
    aircraft is clear of the zone (truth from the mocap the SOC also sees)."""

    STOP_RADIUS, STOP_SPEED = 0.15, 0.05

    def __init__(self, h: Harness) -> None:
        from safetaxi.core.planner import route_of

        self.h = h
        plans = h.plan.intersections
        self.plan = plans[0] if plans else None
        self.zone = self.plan.intersection.id if self.plan else ""
        self.grants: list[str] = []
        self.state: dict[str, str] = {}
        self.stopped_at: dict[str, float] = {}
        self.routes = {}
        if self.plan is not None:
            for i, aid in enumerate(self.plan.aircraft):
                spec = h.aircraft[aid].spec
                self.routes[aid] = (route_of(spec, h.scenario.controller.phi_max),
                                    float(self.plan.s_in[i]), float(self.plan.s_out[i]))
                self.state[aid] = "approach"

    def update(self) -> None:
        h = self.h
        if self.plan is None or h.k < h.epoch_k or h.k % 10:
            return
        t = h.t_scn
        for aid, st in self.state.items():
            a = h.aircraft[aid]
            route, s_in, s_out = self.routes[aid]
            p = np.array(a.state[:2])
            if st == "approach":
                if np.linalg.norm(p - route.point_at(s_in)) < self.STOP_RADIUS and abs(a.state[3]) < self.STOP_SPEED:
                    self.state[aid], self.stopped_at[aid] = "waiting", t
            elif st == "crossing" and route.project(p) > s_out + a.spec.radius:
                self.state[aid] = "clear"
        if any(s == "crossing" for s in self.state.values()):
            return
        waiting = [aid for aid, s in self.state.items() if s == "waiting"]
        if not waiting:
            return
        aid = min(waiting, key=lambda i: (h.aircraft[i].spec.priority, self.stopped_at[i], i))
        self.state[aid] = "crossing"
        self.grants.append(aid)
        a = h.aircraft[aid]
        _route, s_in, _ = self.routes[aid]
        c = crossing_clearance(h.scenario, a.spec, s_in, t + 0.5, h.plan.epoch, a.system_id,
                               clearance_id=len(self.grants) + 1)
        a.op.set_clearance(c)


def run_scenario(scenario_path: str | os.PathLike, method: str = "safetaxi", speed: Any = "lockstep",
                 faults: Any = None, record: Optional[str | os.PathLike] = None, **kw: Any) -> dict[str, Any]:
    """Run one scenario through the full stack; returns the result dict (see module text)."""
    h = Harness(scenario_path, method, speed, faults, record, **kw)
    return asyncio.run(h.run())


__all__ = ["Harness", "HarnessError", "run_scenario", "PRELUDE_S"]
