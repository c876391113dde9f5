"""One aircraft of a HIL run: its plant (the FMU), its PPM converter, its FC emulator,
the SOC's side of its MAVLink link and its companion process(es), and what the SOC side
saw of it."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from safetaxi.core.scenario import AircraftSpec
from safetaxi.wire.mavlink.dialect import TaxiState, state_name

from .actuator_port import ActuatorPort
from .faults import FaultInjector
from .processes import CompanionProc
from .scenario_run import initial_state


@dataclass(frozen=True)
class SocView:
    """The SOC side's view of one aircraft: its link counters, and the taxi states and
    STATUSTEXTs it saw, in scenario time."""

    counters: dict[str, Any]
    states: list[tuple[float, str]]
    statustexts: list[tuple[float, str]]


@dataclass
class AircraftSim:
    spec: AircraftSpec
    system_id: int
    key: bytes  # its HIL test signing key
    plant: Any = None  # sim_models.plant.TaxiPlant
    ppm: Optional[ActuatorPort] = None
    fc: Any = None  # hil.emulators.flight_controller.FlightControllerEmulator
    op: Any = None  # the SOC side of its link: a ScriptedOperator, or the MavlinkRelay to the real SOC
    comp: Optional[CompanionProc] = None
    killed: list[CompanionProc] = field(default_factory=list)  # processes a kill fault ended
    down: bool = False  # its companion is killed and not restarted yet
    first_tick: int = 0  # its companion's first TICK (a restart's: its control grid runs from it)
    state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # plant truth: px, py, theta, v

    @property
    def id(self) -> str:
        return self.spec.id

    def start_hardware(self, now: Callable[[], float], injector: FaultInjector,
                       scenario_time: Callable[[], float]) -> None:
        """What its companion's config points at: its PPM converter and its FC emulator (with
        the FC link's faults); its plant rests at the route's start (:meth:`start_plant`)."""
        from hil.emulators.flight_controller import MODE_MANUAL, FlightControllerEmulator

        aid = self.id
        self.state = initial_state(self.spec)
        self.ppm = ActuatorPort(now)
        # a lab's Rover: SYSID_MYGCS set to its companion (the same system id)
        self.fc = FlightControllerEmulator(system_id=self.system_id, key=self.key, mode=MODE_MANUAL, armed=True,
                                           params={"SYSID_MYGCS": float(self.system_id)},
                                           drop=lambda d, t: injector.link_drop(aid, "fc", scenario_time()),
                                           delay=lambda d, t: injector.link_delay(aid, "fc", scenario_time()))

    def start_plant(self) -> None:
        """Its FMU plant, at rest at the route's start (loaded while its companion starts)."""
        from sim_models.plant import TaxiPlant

        self.plant = TaxiPlant(params=dict(self.spec.plant), start_state=self.state, instance_name=self.id)

    def soc_link_faults(self, injector: FaultInjector, scenario_time: Callable[[], float]
                        ) -> tuple[Callable[[Any, float], bool], Callable[[Any, float], float]]:
        """The SOC link's ``drop`` and ``delay`` hooks (the harness's end of the link)."""
        aid = self.id
        return (lambda d, t: injector.link_drop(aid, "soc", scenario_time()),
                lambda d, t: injector.link_delay(aid, "soc", scenario_time()))

    def sent_to_companion(self) -> int:
        """Datagrams its FC emulator and SOC side have sent its companion so far: when this
        grows, the companion gets the tick's TICK (:mod:`safetaxi.wire.lockstep`, idle ticks)."""
        return self.fc.stats.sent + self.op.sent_to_companion

    def last_word(self) -> str:
        """What its companion last told the SOC: its taxi state and last STATUSTEXT."""
        state = state_name(self.op.states[-1][1]) if self.op.states else "no state yet"
        return f"{state}: {self.op.texts[-1][1]}" if self.op.texts else state

    def has_taxied(self) -> bool:
        """Whether the SOC side has seen it taxiing."""
        return any(code == TaxiState.TAXIING.code for _t, code in self.op.states)

    def soc_view(self, real_soc: bool, epoch_unix: float) -> SocView:
        if real_soc:  # the relay keeps Unix times
            s = self.op.summary(epoch_unix)
            texts = s["statustexts"]
        else:
            s = self.op.summary()
            texts = self.op.texts
        return SocView(s, [(t, name) for t, name in s["states"]], [(t, text) for t, text in texts])

    def processes(self) -> list[CompanionProc]:
        return [c for c in (*self.killed, self.comp) if c is not None]

    def close(self) -> None:
        """Its peers and plant (its processes: :meth:`processes`)."""
        for obj in (self.op, self.fc, self.ppm, self.plant):
            if obj is not None:
                try:
                    obj.close()
                except Exception:
                    pass


__all__ = ["AircraftSim", "SocView"]
