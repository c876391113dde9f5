"""The result of one run, ``safetaxi simulate``'s or ``safetaxi hil run``'s: its parts as
types, its pass criteria, and its outputs (the ``--json`` object, Table I, a JUnit report).

    from safetaxi.files.results import RunResult, table, write_junit
    print(table([result]))
    checks = result.criteria()

A simulation's result (:meth:`RunResult.from_sim`) has the Table I part only; a HIL
run's adds ``hil`` (timing, links, processes: :class:`HilStats`), ``faults`` (each
injected fault's verdicts) and, with the real SOC in the loop, ``soc``. The parts a
simulation has no value for are ``None`` and left out of the JSON.

JSON (:meth:`RunResult.to_json`): one object, keys in the order of the fields below (the
``--json`` outputs and the result a recording stores, :mod:`hil.recording`);
:meth:`RunResult.from_json` reads it back. The MAVLink peers' counters
(``hil.links.<id>.fc`` / ``.soc``) stay the emulators' own dictionaries: their keys are
the emulator's (the scripted SOC and the relay to the real one count different things).

Pass criteria (:meth:`RunResult.criteria`): outcome ``completed`` -- unless every fault
of the run declares ``expect`` without ``completed``, i.e. a run with faults passes on
``no_collision`` when its faults say so; no collision ever; every fault's expectations
met; the real SOC (when in the loop) and every companion exited with status 0 after
SIGTERM.
"""
from __future__ import annotations

import json
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Sequence
from xml.sax.saxutils import escape, quoteattr

if TYPE_CHECKING:
    from safetaxi.core.closed_loop import SimResult
    from safetaxi.core.coordination import Unresolvable
    from safetaxi.core.outcome import Incident, OutcomeMonitor

#: a field left out of the JSON while it is None (a part a simulation does not have)
_OPTIONAL_PART = {"omit_none": True}


def _json_value(v: Any) -> Any:
    if is_dataclass(v):
        return v.to_json()
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    return v


def _typed(tp: Any, v: Any) -> Any:
    """A JSON value as the annotated type ``tp`` (dataclasses, lists, tuples, dicts of them)."""
    if v is None:
        return None
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        return _typed(options[0], v) if len(options) == 1 else v
    if isinstance(tp, type) and is_dataclass(tp):
        return tp.from_json(v)
    if origin is list:
        return [_typed(args[0], x) for x in v]
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_typed(args[0], x) for x in v)
        return tuple(_typed(a, x) for a, x in zip(args, v))
    if origin is dict:
        return {k: _typed(args[1], x) for k, x in v.items()}
    return v


class _Json:
    """JSON by the dataclass's fields, in field order; an ``_OPTIONAL_PART`` field is left
    out while None."""

    def to_json(self) -> dict[str, Any]:
        return {f.name: _json_value(getattr(self, f.name)) for f in fields(self)
                if not (f.metadata.get("omit_none") and getattr(self, f.name) is None)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Any:
        hints = typing.get_type_hints(cls)
        return cls(**{f.name: _typed(hints[f.name], d[f.name]) for f in fields(cls) if f.name in d})


# ====================================================================== the Table I part
@dataclass(frozen=True)
class SolveStats(_Json):
    """MPC solve times over every step of every aircraft, ms."""

    median: Optional[float]
    p99: Optional[float]
    max: Optional[float]


@dataclass(frozen=True)
class AircraftResult(_Json):
    id: str
    arrival_s: Optional[float]  # scenario time it reached its goal
    acc_var: Optional[float]  # variance of its longitudinal acceleration, start to arrival
    # HIL: the taxi states and STATUSTEXTs the SOC side saw, (scenario time, what)
    states: Optional[list[tuple[float, str]]] = field(default=None, metadata=_OPTIONAL_PART)
    statustexts: Optional[list[tuple[float, str]]] = field(default=None, metadata=_OPTIONAL_PART)


@dataclass(frozen=True)
class IncidentResult(_Json):
    """An episode with h < 0 (:class:`safetaxi.core.outcome.Incident`): a collision, a near
    miss, or an obstacle striking an aircraft at rest."""

    kind: str  # collision | h_violation | struck_while_stopped
    bodies: tuple[str, str]  # the aircraft first
    t: float  # s, when it began
    position: tuple[float, float]  # ENU m, the aircraft's
    speeds: tuple[float, float]  # m/s, the aircraft's and the other body's, when it began
    min_h: float  # m^2, the worst D-CBF value of the episode
    min_clearance_m: float  # the worst centre distance minus both radii
    t_end: Optional[float]  # s, None while it lasted to the end


@dataclass(frozen=True)
class StuckResult(_Json):
    """An aircraft of a deadlock: where it stood, since when, and its last reason."""

    aircraft: str
    position: tuple[float, float]  # ENU m
    since: float  # s
    reason: str


@dataclass(frozen=True)
class Refusal(_Json):
    """Why the planner refused a scenario before anyone moved (outcome ``refused``)."""

    reason: str
    aircraft: list[str]
    where: list[tuple[float, float]]  # ENU m


# ====================================================================== faults
@dataclass(frozen=True)
class ExpectationCheck(_Json):
    """One of a fault's ``expect`` entries, with its verdict."""

    expect: str
    ok: bool
    detail: str


@dataclass(frozen=True)
class FaultReport(_Json):
    fault: str  # its description
    kind: str
    injected: int  # how often it acted (frames hidden, packets dropped, ...)
    checks: list[ExpectationCheck]
    ok: bool


# ====================================================================== the HIL part
ACTUATOR_LATENCY_WHAT = ("sim time from the control step's command (serial write) to the first PPM frame "
                         "carrying it")
REALTIME_WHAT = ("wall-clock lateness of a tick's work against its due time (speed factor); "
                 "control_ticks_late: control ticks more than one 100 ms period late")


@dataclass(frozen=True)
class StepStats(_Json):
    """The companions' control step times (their own timing, from their flight logs), ms."""

    median: Optional[float]
    max: Optional[float]


@dataclass(frozen=True)
class LatencyStats(_Json):
    median: Optional[float]  # ms
    max: Optional[float]  # ms
    samples: int
    what: str = ACTUATOR_LATENCY_WHAT


@dataclass(frozen=True)
class RealtimeStats(_Json):
    """A run at a real-time factor: how far the harness fell behind the wall clock."""

    ticks: int
    ticks_behind: int
    max_lag_ms: Optional[float]
    control_ticks_late: int
    what: str = REALTIME_WHAT


@dataclass(frozen=True)
class QtmLinkStats(_Json):
    frames_published: int
    frames_sent: int  # summed over the streaming clients
    frames_dropped: int


@dataclass(frozen=True)
class LockstepStats(_Json):
    ticks: int
    resends: int
    rejected: int
    ticks_sent: int = 0  # TICKs to the companions (each idle companion skipped at a tick: one less)
    ticks_skipped: int = 0


@dataclass(frozen=True)
class PpmLinkStats(_Json):
    bytes: int
    bytes_dropped: int  # while a fault unplugged the converter
    valid_packets: int
    bad_checksums: int
    watchdog_trips: int


@dataclass(frozen=True)
class AircraftLinks(_Json):
    fc: dict[str, Any]  # the FC emulator's counters
    soc: dict[str, Any]  # the SOC side's counters (scripted operator or relay)
    soc_telemetry_hz: dict[str, Optional[float]]  # message type -> rate the SOC side received
    ppm: PpmLinkStats


@dataclass(frozen=True)
class LinkStats:
    """JSON: ``qtm``, ``lockstep`` and one key per aircraft id, side by side."""

    qtm: QtmLinkStats
    lockstep: LockstepStats
    aircraft: dict[str, AircraftLinks]

    def to_json(self) -> dict[str, Any]:
        return {"qtm": self.qtm.to_json(), "lockstep": self.lockstep.to_json(),
                **{aid: a.to_json() for aid, a in self.aircraft.items()}}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> LinkStats:
        return cls(QtmLinkStats.from_json(d["qtm"]), LockstepStats.from_json(d["lockstep"]),
                   {k: AircraftLinks.from_json(v) for k, v in d.items() if k not in ("qtm", "lockstep")})


@dataclass(frozen=True)
class ObstacleStats(_Json):
    min_clearance_m: Optional[float]
    first_tracked_s: dict[str, float]  # aircraft -> scenario time its controller first avoided it


@dataclass(frozen=True)
class HilStats(_Json):
    """How a HIL run went: time, the companions' timing, links, processes."""

    speed: str | float  # "lockstep" or the real-time factor
    sim_time_s: float  # from scenario time 0
    prelude_s: float
    total_sim_s: float  # prelude included
    wall_time_s: Optional[float]  # the tick loop's
    wall_setup_s: Optional[float]
    wall_startup_s: Optional[float]
    real_time_factor: Optional[float]
    control_steps: int
    deadline_misses: int  # control steps longer than the 100 ms control period
    step_ms: StepStats
    actuator_latency_ms: LatencyStats
    ppm_late_reads: int
    realtime: Optional[RealtimeStats]
    links: LinkStats
    companion_exit_codes: dict[str, Optional[int]]
    trace_sha256: str  # of every plant's trace: equal for equal lockstep runs
    companion_pids: dict[str, int]
    killed_companion_pids: dict[str, list[int]]
    obstacles: dict[str, ObstacleStats]


@dataclass(frozen=True)
class SocCommand(_Json):
    """An operator command a fault file sent through the real SOC's console API."""

    t: float
    planned_t: float
    aircraft: str
    command: str
    status: int  # HTTP
    body: str


@dataclass(frozen=True)
class SocResult(_Json):
    """The real SOC's side at the end of a run (its console state and audit trail)."""

    console: str
    clock: str
    auto_approve: bool
    plan_epoch_unix: Optional[float]
    queue: dict[str, str]
    alerts: list[Optional[str]]
    audit_rows: dict[str, int]
    decisions: list[tuple[str, str, Optional[str]]]  # (operator, aircraft, command)
    exit_code: Optional[int]
    commands: list[SocCommand]


# ====================================================================== the run
@dataclass(frozen=True)
class Criterion(_Json):
    """A named pass criterion with its verdict."""

    name: str
    ok: bool
    detail: str


@dataclass(frozen=True)
class RunResult(_Json):
    scenario: str
    method: str
    outcome: str  # completed | collision | deadlock | timeout | refused
    comp_time_s: Optional[float]
    avg_acc_var: Optional[float]
    min_clearance_m: Optional[float]
    min_cbf_h: Optional[float]
    collisions: int
    passing_order: dict[str, list[str]]  # zone -> the order the aircraft entered it
    solve_ms: SolveStats
    fallbacks: dict[str, int]
    aircraft: list[AircraftResult]
    planned_order: dict[str, list[str]] = field(default_factory=dict)  # zone -> the order the plan has
    incidents: list[IncidentResult] = field(default_factory=list)  # collisions and h < 0
    struck_while_stopped: list[IncidentResult] = field(default_factory=list)
    stuck: list[StuckResult] = field(default_factory=list)  # a deadlock's aircraft
    replans: int = 0
    hold_stops: int = 0  # references re-timed to stop at a hold
    refusal: Optional[Refusal] = field(default=None, metadata=_OPTIONAL_PART)
    hil: Optional[HilStats] = field(default=None, metadata=_OPTIONAL_PART)
    soc: Optional[SocResult] = field(default=None, metadata=_OPTIONAL_PART)
    faults: Optional[list[FaultReport]] = field(default=None, metadata=_OPTIONAL_PART)

    @classmethod
    def from_sim(cls, sim: SimResult) -> RunResult:
        """A closed-loop simulation's result (:func:`safetaxi.core.closed_loop.simulate`)."""
        import numpy as np

        ms = np.array(sim.solve_ms, float)
        acc = sim.acc_vars
        return cls(
            scenario=sim.scenario, method=sim.method, outcome=sim.outcome,
            comp_time_s=_round(sim.comp_time_s), avg_acc_var=_round(sim.avg_acc_var, 4),
            min_clearance_m=_round(min(sim.min_clearance, default=None), 4),
            min_cbf_h=_round(min(sim.min_h, default=None), 5),
            collisions=sim.collisions, passing_order=sim.passing_order,
            solve_ms=SolveStats(_round(float(np.median(ms)), 3), _round(float(np.percentile(ms, 99)), 3),
                                _round(float(np.max(ms)), 3)) if len(ms) else SolveStats(None, None, None),
            fallbacks=dict(sorted(sim.events.items())),
            aircraft=[AircraftResult(i, _round(tr.arrival_s), _round(acc[i], 4)) for i, tr in sim.traces.items()],
            **explanation(sim.monitor, sim.planned_order, sim.refusal),
            replans=sim.replans, hold_stops=sim.hold_stops)

    def criteria(self) -> list[Criterion]:
        """The pass criteria with their verdicts (module text)."""
        faults = self.faults or []
        tolerate = bool(faults) and all(
            f.checks and not any(c.expect == "completed" for c in f.checks) for f in faults)
        if tolerate:
            out = [Criterion("outcome", self.outcome in ("completed", "timeout", "deadlock"),
                             f"{self.outcome} (faults injected: completion not required)")]
        else:
            out = [Criterion("outcome", self.outcome == "completed", str(self.outcome))]
        out.append(Criterion("no_collision", self.outcome != "collision" and not self.collisions,
                             f"min clearance {self.min_clearance_m} m"))
        for f in faults:
            out.append(Criterion(f"fault: {f.fault}", all(c.ok for c in f.checks),
                                 "; ".join(f"{c.expect}: {'ok' if c.ok else 'FAILED'} {c.detail}" for c in f.checks)
                                 or "no expectation declared"))
        if self.soc is not None:
            code = self.soc.exit_code
            out.append(Criterion("soc_exits_cleanly", code == 0, f"exit status {code}"))
        codes = self.hil.companion_exit_codes if self.hil is not None else {}
        out.append(Criterion("companions_exit_cleanly", all(c == 0 for c in codes.values()), json.dumps(codes)))
        return out

    def to_json(self, criteria: Optional[Sequence[Criterion]] = None) -> dict[str, Any]:
        """The JSON object (module text); given its ``criteria`` (:meth:`criteria`), followed
        by ``pass`` (all of them hold) and ``criteria``, as ``safetaxi hil run --json`` prints it."""
        out = super().to_json()
        if criteria is not None:
            out["pass"] = all(c.ok for c in criteria)
            out["criteria"] = [c.to_json() for c in criteria]
        return out


def explanation(monitor: OutcomeMonitor, planned_order: dict[str, list[str]],
                refusal: Optional[Unresolvable] = None) -> dict[str, Any]:
    """The fields of a :class:`RunResult` that explain its outcome, from the outcome monitor
    (the same for a simulation and a HIL run)."""
    def incident(i: Incident) -> IncidentResult:
        return IncidentResult(i.kind, i.bodies, round(i.t, 2), _point(i.position),
                              (round(i.speeds[0], 3), round(i.speeds[1], 3)), round(i.min_h, 5),
                              round(i.min_clearance, 4), _round(i.t_end))

    return {
        "planned_order": planned_order,
        "incidents": [incident(i) for i in monitor.violations],
        "struck_while_stopped": [incident(i) for i in monitor.struck_while_stopped],
        "stuck": [StuckResult(s.aircraft, _point(s.position), round(s.since, 2), s.reason) for s in monitor.stuck],
        "refusal": None if refusal is None else Refusal(refusal.reason, list(refusal.aircraft),
                                                        [_point(w) for w in refusal.where]),
    }


def _point(p: Sequence[float]) -> tuple[float, float]:
    return round(float(p[0]), 3), round(float(p[1]), 3)


def _round(v: Any, nd: int = 2) -> Optional[float]:
    return None if v is None else round(float(v), nd)


# ====================================================================== outputs
def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(results: Sequence[RunResult]) -> str:
    """Table I, one row per result; fallbacks = the shifted-plan and braking steps."""
    head = (f"{'method':<12} {'outcome':<10} {'comp-time (s)':>13} {'avg-acc-var':>11} {'min clear (m)':>13} "
            f"{'min h':>8} {'solve ms med/p99/max':>22} {'fallbacks':>9}")
    lines = [f"scenario: {results[0].scenario}" if results else "", head, "-" * len(head)]
    for r in results:
        ms = r.solve_ms
        fb = sum(v for k, v in r.fallbacks.items() if k in ("shifted", "brake"))
        lines.append(
            f"{r.method:<12} {r.outcome:<10} {_fmt(r.comp_time_s, '.1f'):>13} {_fmt(r.avg_acc_var, '.4f'):>11} "
            f"{_fmt(r.min_clearance_m, '.3f'):>13} {_fmt(r.min_cbf_h, '.4f'):>8} "
            f"{_fmt(ms.median, '7.2f')}/{_fmt(ms.p99, '6.2f')}/{_fmt(ms.max, '6.2f')} {fb:>9}")
    return "\n".join(lines)


def write_junit(path: str | Path, result: Optional[RunResult], checks: Sequence[Criterion], *, name: str,
                wall_s: float, error: Optional[str] = None) -> None:
    """One <testsuite> with one <testcase> per pass criterion (or one error: the run failed)."""
    cases = []
    if error is not None:
        cases.append(f'    <testcase classname="hil.{escape(name)}" name="run" time="{wall_s:.3f}">\n'
                     f'      <error message={quoteattr(error.splitlines()[0] if error else "error")}>'
                     f'{escape(error)}</error>\n    </testcase>')
    for c in checks:
        body = "" if c.ok else f'\n      <failure message={quoteattr(c.detail[:200])}>{escape(c.detail)}</failure>\n    '
        cases.append(f'    <testcase classname="hil.{escape(name)}" name={quoteattr(c.name)} time="0">{body}</testcase>')
    failures = sum(1 for c in checks if not c.ok)
    props = ""
    if result is not None:
        h = result.hil
        items = {"outcome": result.outcome, "comp_time_s": result.comp_time_s,
                 "real_time_factor": h.real_time_factor if h else None,
                 "deadline_misses": h.deadline_misses if h else None}
        props = "    <properties>\n" + "".join(
            f'      <property name={quoteattr(k)} value={quoteattr(str(v))}/>\n' for k, v in items.items()) \
            + "    </properties>\n"
    xml = ('<?xml version="1.0" encoding="UTF-8"?>\n'
           f'<testsuites>\n  <testsuite name={quoteattr("hil." + name)} tests="{len(cases)}" '
           f'failures="{failures}" errors="{1 if error else 0}" time="{wall_s:.3f}">\n'
           + props + "\n".join(cases) + "\n  </testsuite>\n</testsuites>\n")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(xml)


__all__ = ["RunResult", "SolveStats", "AircraftResult", "IncidentResult", "StuckResult", "Refusal", "explanation", "ExpectationCheck", "FaultReport", "HilStats", "StepStats",
           "LatencyStats", "RealtimeStats", "LinkStats", "QtmLinkStats", "LockstepStats", "PpmLinkStats",
           "AircraftLinks", "ObstacleStats", "SocResult", "SocCommand", "Criterion", "table", "write_junit",
           "ACTUATOR_LATENCY_WHAT", "REALTIME_WHAT"]
