"""Fault injection from a file (in the spirit of ArduPilot's SIM_ parameters).

A fault file is TOML, one ``[[fault]]`` table per fault; its format (every
kind with its keys, units, defaults and bounds, and the expectations) is
``docs/formats.md``, "Fault file", from the schema below
(:data:`FAULTS`, read by :mod:`safetaxi.files.toml_schema`); examples are
``fixtures/faults/*.toml``. Times are scenario seconds (0 = the clearances'
epoch); the optional top-level ``max_time`` overrides the scenario's (a run
that then ends as ``timeout`` passes only if no fault expects ``completed``).

Each fault is injected where the real thing fails (:class:`FaultInjector`,
asked by the harness each tick) and its expectations are checked on the plant
truth, the SOC's view and the flight logs (:func:`check_expectations`); "the
affected aircraft" are those the fault's ``aircraft`` / ``body`` names, all
for ``*`` and for the frame-level mocap kinds, gust and obstacle. Every fault
is reported with how often it was injected (packets dropped or delayed,
frames hidden / perturbed / delayed / lost, plant steps with wind, frames
with the obstacle visible, kills, operator commands sent) and each
expectation's verdict. Random draws come from one stream per fault, seeded by
the scenario's seed and the fault's index: a run is reproducible, and adding
a fault does not change another fault's draws.
"""
from __future__ import annotations

import math
import random
import re
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence, Union

from safetaxi.constants import COORD_MAX_M
from safetaxi.files.results import ExpectationCheck, RunResult
from safetaxi.files.toml_schema import Format, FormatError, number_text, read_toml

ACTIONS = ("hold", "resume", "abort", "deny", "approve")
EXPECTATIONS = ("no_collision", "completed", "min_clearance", "stops_within", "no_motion_until_resume",
                "failsafe", "no_failsafe", "holding", "moves_after", "tracked")
STOP_SPEED = 0.05
INSTANT_KINDS = ("operator", "companion_kill")  # a time ``t`` instead of [t0, t1]
_T = {"ge": -3600, "le": 86_400, "unit": "s"}  # scenario seconds
_BODY = {"name": True, "doc": "the body, or \"*\" = all"}
_AIRCRAFT = {"name": True, "doc": "the aircraft, or \"*\" = all"}
_LINK = {"choices": ("fc", "soc"), "doc": "which MAVLink link: fc or soc"}


# ---------------------------------------------------------------- the file (schema)
@dataclass(frozen=True, kw_only=True)
class _FaultTable:
    kind: str = field(metadata={"doc": "what fails: one of the kinds below"})
    expect: tuple[str, ...] = field(default=(), metadata={"max_len": 32, "doc": "expectations (below)"})
    note: str = field(default="", metadata={"text": True, "doc": "free text"})


@dataclass(frozen=True, kw_only=True)
class _Window(_FaultTable):
    t0: float = field(metadata={**_T, "doc": "start"})
    t1: float = field(metadata={**_T, "doc": "end"})


@dataclass(frozen=True, kw_only=True)
class MocapDropout(_Window):
    """The body (or all) occluded (QTM NaN) over [t0, t1]."""

    kind: str = "mocap_dropout"
    body: str = field(default="*", metadata=_BODY)


@dataclass(frozen=True, kw_only=True)
class MocapNoise(_Window):
    """Gaussian noise on the body's 6D pose over [t0, t1]."""

    kind: str = "mocap_noise"
    body: str = field(default="*", metadata=_BODY)
    sigma_mm: float = field(default=2.0, metadata={"ge": 0, "le": 1000, "unit": "mm",
                                                   "doc": "per position axis, QTM millimetres"})
    sigma_rad: float = field(default=0.01, metadata={"ge": 0, "le": 0.5, "unit": "rad",
                                                     "doc": "per rotation axis (a small rotation applied to R)"})


@dataclass(frozen=True, kw_only=True)
class MocapLatency(_Window):
    """Every frame captured in [t0, t1] is delivered latency_s later; its QTM timestamp stays the
    capture time. Frames are never reordered: after t1 the stream catches up."""

    kind: str = "mocap_latency"
    latency_s: float = field(metadata={"gt": 0, "le": 10, "unit": "s", "doc": "the delay"})


@dataclass(frozen=True, kw_only=True)
class MocapFrameDrop(_Window):
    """Every frame captured in [t0, t1] is lost with probability drop (QTM's frame number still counts it)."""

    kind: str = "mocap_frame_drop"
    drop: float = field(metadata={"gt": 0, "le": 1, "doc": "probability per frame"})


@dataclass(frozen=True, kw_only=True)
class LinkLoss(_Window):
    """MAVLink packets dropped over [t0, t1], both directions."""

    kind: str = "link_loss"
    aircraft: str = field(default="*", metadata=_AIRCRAFT)
    link: str = field(metadata=_LINK)
    loss: float = field(default=1.0, metadata={"gt": 0, "le": 1, "doc": "probability per packet (1.0 = cut)"})


@dataclass(frozen=True, kw_only=True)
class LinkDelay(_Window):
    """Every MAVLink packet the harness's end of the link sends or receives in [t0, t1] is held
    delay_s on the sim clock, order preserved (a packet never overtakes an earlier one, also after t1)."""

    kind: str = "link_delay"
    aircraft: str = field(default="*", metadata=_AIRCRAFT)
    link: str = field(metadata=_LINK)
    delay_s: float = field(metadata={"gt": 0, "le": 60, "unit": "s", "doc": "the delay"})


@dataclass(frozen=True, kw_only=True)
class PpmUnplugged(_Window):
    """The converter receives nothing over [t0, t1] (its 1 s watchdog then outputs the boot
    values: throttle idle)."""

    kind: str = "ppm_unplugged"
    aircraft: str = field(default="*", metadata=_AIRCRAFT)


@dataclass(frozen=True, kw_only=True)
class Gust(_Window):
    """Wind into the FMU (wind_x, wind_y = air velocity over ground): steady_mps for the whole run
    plus a 1-cosine gust of peak gust_mps over [t0, t1],
    w(t) = steady + gust (1 - cos(2 pi (t - t0) / (t1 - t0))) / 2."""

    kind: str = "gust"
    aircraft: str = field(default="*", metadata=_AIRCRAFT)
    steady_mps: float = field(default=0.0, metadata={"ge": 0, "le": 20, "unit": "m/s", "doc": "steady wind"})
    gust_mps: float = field(metadata={"gt": 0, "le": 20, "unit": "m/s", "doc": "the gust's peak"})
    direction_rad: float = field(metadata={"ge": -2 * math.pi, "le": 2 * math.pi, "unit": "rad",
                                           "doc": "where the air moves to, CCW from East (pi/2 = towards North)"})


@dataclass(frozen=True, kw_only=True)
class ObstacleFault(_Window):
    """An unplanned body: in the QTM body list from the start but occluded until t0, then at
    position + (t - t0) velocity; it leaves (occluded again, out of the safety check) at t1.
    Companions track it as an obstacle of radius (their config lists it, as a lab's lists every body)."""

    kind: str = "obstacle"
    id: str = field(metadata={"name": True, "doc": "the body's name (not one of the scenario's)"})
    position: tuple[float, float] = field(metadata={"point": True, "ge": -COORD_MAX_M, "le": COORD_MAX_M,
                                                    "unit": "m", "doc": "where it appears at t0"})
    velocity: tuple[float, float] = field(default=(0.0, 0.0), metadata={"point": True, "ge": -10, "le": 10,
                                                                         "unit": "m/s", "doc": "its velocity"})
    radius: float = field(metadata={"gt": 0, "le": 10, "unit": "m", "doc": "its radius"})
    t1: float = field(default=math.inf, metadata={**_T, "doc": "when it leaves; absent: never"})


@dataclass(frozen=True, kw_only=True)
class CompanionKill(_FaultTable):
    """SIGKILL of that companion's process group at t; the same program with the same config
    starts again restart_after_s later and joins the lockstep at that tick (it finds its restart
    marker: it comes up holding)."""

    kind: str = "companion_kill"
    aircraft: str = field(default="*", metadata={"name": True, "doc": "the companion to kill (not \"*\")"})
    t: float = field(metadata={"ge": 0, "le": 86_400, "unit": "s", "doc": "when (after the prelude's start-up)"})
    restart_after_s: float = field(metadata={"gt": 0, "le": 3600, "unit": "s", "doc": "down this long"})


@dataclass(frozen=True, kw_only=True)
class OperatorFault(_FaultTable):
    """A scripted SOC command at t."""

    kind: str = "operator"
    aircraft: str = field(default="*", metadata=_AIRCRAFT)
    action: str = field(metadata={"choices": ACTIONS, "doc": "hold, resume, abort, deny or approve"})
    t: float = field(metadata={**_T, "doc": "when"})


FaultTable = Union[MocapDropout, MocapNoise, MocapLatency, MocapFrameDrop, LinkLoss, LinkDelay, PpmUnplugged,
                   CompanionKill, Gust, ObstacleFault, OperatorFault]
KINDS = tuple(c.kind for c in typing.get_args(FaultTable))  # type: ignore[attr-defined]
_COMMON = {f.name for f in fields(_Window)}


@dataclass(frozen=True)
class FaultFileTable:
    description: str = field(default="", metadata={"text": True, "doc": "what the file tests"})
    max_time: float | None = field(default=None, metadata={
        "gt": 0, "le": 86_400, "unit": "s", "doc": "overrides the scenario's max_time (the run ends as timeout)"})
    fault: tuple[FaultTable, ...] = field(default=(), metadata={"tag": "kind", "max_len": 1000})


def _expect_problems(f: Any) -> Iterator[tuple[str, str]]:
    for e in f.expect:
        name, colon, arg = e.partition(":")
        if name not in EXPECTATIONS:
            yield "expect", f"{e!r} is not one of {', '.join(EXPECTATIONS)}"
        elif name in ("stops_within", "min_clearance"):
            try:
                ok = math.isfinite(float(arg)) and (float(arg) > 0 or name == "min_clearance")
            except ValueError:
                ok = False
            if not ok:
                yield "expect", f"{e!r} needs a number ({name}:SECONDS or METRES)"
        elif name == "moves_after":
            if arg not in ("resume", "t1"):
                yield "expect", f"{e!r}: moves_after:resume or moves_after:t1"
            elif arg == "t1" and f.kind in INSTANT_KINDS:
                yield "expect", f"{e!r}: an instant fault has no t1"
        elif colon:
            yield "expect", f"{e!r} takes no argument"
        if name == "tracked" and f.kind != "obstacle":
            yield "expect", "'tracked' is for obstacle faults"


def _window_problems(f: Any) -> Iterator[tuple[str, str]]:
    if not f.t1 > f.t0:
        yield "t1", f"{number_text(f.t1)} must be after t0 {number_text(f.t0)}"


def _noise_problems(f: Any) -> Iterator[tuple[str, str]]:
    if f.sigma_mm == 0 and f.sigma_rad == 0:
        yield "sigma_mm", "sigma_mm and sigma_rad: at least one must be > 0"


def _kill_problems(f: Any) -> Iterator[tuple[str, str]]:
    if f.aircraft == "*":
        yield "aircraft", "name the one companion to kill"


def _file_problems(f: Any) -> Iterator[tuple[str, str]]:
    seen: set[str] = set()
    for i, x in enumerate(f.fault):
        if isinstance(x, ObstacleFault):
            if x.id in seen:
                yield f"fault[{i}].id", f"obstacle id {x.id!r} given more than once"
            seen.add(x.id)


FAULTS = Format(FaultFileTable, {_FaultTable: _expect_problems, _Window: _window_problems,
                                 MocapNoise: _noise_problems, CompanionKill: _kill_problems,
                                 FaultFileTable: _file_problems})


@dataclass(frozen=True)
class Fault:
    kind: str
    t0: float
    t1: float  # == t0 for an operator action; restart time for a kill; inf: never ends
    target: str = "*"  # body or aircraft id, "*" = all
    expect: tuple[str, ...] = ()
    params: Mapping[str, Any] = field(default_factory=dict)  # the kind's own keys (docs/formats.md)
    file: str = field(default="<faults>", compare=False)  # for error messages
    key: str = field(default="", compare=False)  # "fault[i]"

    @property
    def where(self) -> str:
        return f"{self.file}: {self.key}"

    def active(self, t: float) -> bool:
        return self.t0 <= t < self.t1

    def applies(self, who: str) -> bool:
        return self.target in ("*", who)

    def describe(self) -> str:
        p = self.params
        if self.kind == "operator":
            return f"operator {p['action']} {self.target} at {self.t0:g} s"
        if self.kind == "companion_kill":
            return f"companion {self.target} killed at {self.t0:g} s, restarted at {self.t1:g} s"
        what = {"mocap_dropout": f"mocap dropout of {self.target}",
                "mocap_noise": f"mocap noise {p.get('sigma_mm')} mm / {p.get('sigma_rad')} rad on {self.target}",
                "mocap_latency": f"mocap latency {p.get('latency_s')} s",
                "mocap_frame_drop": f"mocap frame drop {p.get('drop', 0):.0%}",
                "link_loss": f"{str(p.get('link')).upper()} link loss {p.get('loss', 0):.0%} for {self.target}",
                "link_delay": f"{str(p.get('link')).upper()} link delay {p.get('delay_s')} s for {self.target}",
                "ppm_unplugged": f"PPM unplugged on {self.target}",
                "gust": f"gust {p.get('steady_mps')} + {p.get('gust_mps')} m/s towards "
                        f"{p.get('direction_rad', 0):.2f} rad on {self.target}",
                "obstacle": f"obstacle {p.get('id')} (r {p.get('radius')} m) from {p.get('position')} "
                            f"at {p.get('velocity')} m/s"}[self.kind]
        end = "end" if math.isinf(self.t1) else f"{self.t1:g}"
        return f"{what} over [{self.t0:g}, {end}] s"


@dataclass(frozen=True)
class FaultFile:
    faults: tuple[Fault, ...] = ()
    description: str = ""
    max_time: Optional[float] = None  # scenario override (module text)
    source: str = "<faults>"


# ---------------------------------------------------------------- reading
def _fault(t: Any, file: str, i: int) -> Fault:
    target = getattr(t, "body", getattr(t, "aircraft", "*"))
    own = {f.name: getattr(t, f.name) for f in fields(t) if f.name not in _COMMON | {"body", "aircraft", "t"}}
    if t.kind in INSTANT_KINDS:
        t1 = t.t + own["restart_after_s"] if t.kind == "companion_kill" else t.t
        return Fault(t.kind, t.t, t1, target, t.expect, own, file, f"fault[{i}]")
    return Fault(t.kind, t.t0, t.t1, target, t.expect, own, file, f"fault[{i}]")


_IN_FAULT = re.compile(r"^(fault\[\d+\])\.(.+)$")


def _per_fault(exc: FormatError) -> FormatError:
    """A fault file's messages name the fault, then its key (``f.toml: fault[2]: t1: ...``), as
    they always have: the fault is what a reader looks for."""
    m = _IN_FAULT.match(exc.key or "")
    return FormatError(exc.file, m.group(1), f"{m.group(2)}: {exc.problem}") if m else exc


def parse_faults(doc: dict, source: str = "<faults>") -> FaultFile:
    try:
        f = FAULTS.parse(doc, source)
    except FormatError as exc:
        raise _per_fault(exc) from None
    return FaultFile(tuple(_fault(t, source, i) for i, t in enumerate(f.fault)), f.description, f.max_time, source)


def load_faults(path: str | Path) -> FaultFile:
    return parse_faults(read_toml(path), str(path))


def check_targets(ff: FaultFile, aircraft: Sequence[str], bodies: Sequence[str]) -> None:
    """Names in the faults against the scenario's (FormatError naming the file, fault and key);
    an obstacle fault's body counts as a body for the other faults."""
    all_bodies = list(bodies) + [f.params["id"] for f in ff.faults if f.kind == "obstacle"]
    for f in ff.faults:
        if f.target == "*":
            pass
        elif f.kind in ("mocap_dropout", "mocap_noise"):
            if f.target not in all_bodies:
                raise FormatError(f.file, f.key, f"body: {f.target!r} is not a body of the scenario "
                                                 f"({', '.join(all_bodies)})")
        elif f.target not in aircraft:
            raise FormatError(f.file, f.key, f"aircraft: {f.target!r} is not an aircraft of the scenario "
                                             f"({', '.join(aircraft)})")
        if f.kind == "obstacle" and f.params["id"] in bodies:
            raise FormatError(f.file, f.key, f"id: {f.params['id']!r} is already a body of the scenario")


# ---------------------------------------------------------------- injection
def _small_rotation(w: Sequence[float]) -> tuple[tuple[float, ...], ...]:
    """exp([w]x) (Rodrigues): the rotation by |w| rad about w."""
    a = math.sqrt(sum(x * x for x in w))
    if a < 1e-15:
        return ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    kx, ky, kz = (x / a for x in w)
    c, s, v = math.cos(a), math.sin(a), 1.0 - math.cos(a)
    return ((c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s),
            (ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s),
            (kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v))


def _matmul(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)) for i in range(3))


@dataclass
class FaultInjector:
    """What the harness asks each tick (``t`` = scenario time)."""

    faults: Sequence[Fault] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        self.faults = list(self.faults)
        self._rng = [random.Random(f"{self.seed}/{i}") for i in range(len(self.faults))]
        self.injected: dict[int, int] = {}  # fault index -> count (module text)

    def hit(self, i: int, n: int = 1) -> None:
        self.injected[i] = self.injected.get(i, 0) + n

    def _active(self, kind: str, t: float, who: Optional[str] = None) -> Iterator[tuple[int, Fault]]:
        for i, f in enumerate(self.faults):
            if f.kind == kind and f.active(t) and (who is None or f.applies(who)):
                yield i, f

    def of_kind(self, kind: str) -> list[tuple[int, Fault]]:
        return [(i, f) for i, f in enumerate(self.faults) if f.kind == kind]

    # -- mocap
    def mocap_hidden(self, body: str, t: float) -> bool:
        for i, _f in self._active("mocap_dropout", t, body):
            self.hit(i)
            return True
        return False

    def mocap_noise(self, body: str, t: float, pos_mm: Sequence[float],
                    rot: Sequence[Sequence[float]]) -> tuple[tuple[float, ...], Any]:
        """The pose QTM reports for a body: truth plus every active noise fault's draw."""
        pos, r = tuple(pos_mm), rot
        for i, f in self._active("mocap_noise", t, body):
            rng, sm, sr = self._rng[i], f.params["sigma_mm"], f.params["sigma_rad"]
            pos = tuple(x + rng.gauss(0.0, sm) for x in pos)
            r = _matmul(_small_rotation([rng.gauss(0.0, sr) for _ in range(3)]), r)
            self.hit(i)
        return pos, r

    def frame_dropped(self, t: float) -> bool:
        for i, f in self._active("mocap_frame_drop", t):
            if self._rng[i].random() < f.params["drop"]:
                self.hit(i)
                return True
        return False

    def mocap_latency(self, t: float) -> float:
        """Extra delivery delay (s) of the frame captured at t (the largest active one)."""
        best, who = 0.0, None
        for i, f in self._active("mocap_latency", t):
            if f.params["latency_s"] > best:
                best, who = f.params["latency_s"], i
        if who is not None:
            self.hit(who)
        return best

    # -- links
    def link_drop(self, aircraft: str, link: str, t: float) -> bool:
        for i, f in self._active("link_loss", t, aircraft):
            if f.params["link"] == link and (f.params["loss"] >= 1.0 or self._rng[i].random() < f.params["loss"]):
                self.hit(i)
                return True
        return False

    def link_delay(self, aircraft: str, link: str, t: float) -> float:
        best, who = 0.0, None
        for i, f in self._active("link_delay", t, aircraft):
            if f.params["link"] == link and f.params["delay_s"] > best:
                best, who = f.params["delay_s"], i
        if who is not None:
            self.hit(who)
        return best

    def ppm_unplugged(self, aircraft: str, t: float) -> bool:
        for i, _f in self._active("ppm_unplugged", t, aircraft):
            self.hit(i)
            return True
        return False

    # -- plant
    def wind(self, aircraft: str, t: float) -> tuple[float, float]:
        """(wind_x, wind_y) m/s ENU at t: every gust fault's steady part plus its 1-cosine gust."""
        wx = wy = 0.0
        for i, f in self.of_kind("gust"):
            if not f.applies(aircraft):
                continue
            p = f.params
            w = p["steady_mps"]
            if f.active(t):
                w += p["gust_mps"] * 0.5 * (1.0 - math.cos(2.0 * math.pi * (t - f.t0) / (f.t1 - f.t0)))
            if w > 0.0:
                wx += w * math.cos(p["direction_rad"])
                wy += w * math.sin(p["direction_rad"])
                self.hit(i)
        return wx, wy

    # -- the SOC
    def operator_actions(self, aircraft: str) -> list[tuple[float, str, int]]:
        """(t, action, fault index) of every operator fault for the aircraft."""
        return [(f.t0, f.params["action"], i) for i, f in self.of_kind("operator") if f.applies(aircraft)]


# ---------------------------------------------------------------- verdicts
def _speeds_after(trace: list[tuple[float, float]], t0: float) -> list[tuple[float, float]]:
    return [(t, v) for t, v in trace if t >= t0 - 1e-9]


def check_expectations(fault: Fault, result: RunResult, speeds: dict[str, list[tuple[float, float]]],
                       states: dict[str, list[tuple[float, str]]],
                       resumes: dict[str, list[float]]) -> list[ExpectationCheck]:
    """Verdicts of one fault's expectations. ``speeds``: aircraft -> [(t, true v)];
    ``states``: aircraft -> [(t, taxi state)] as the SOC saw them; ``resumes``:
    aircraft -> times of resume actions; ``result``: the run's result (outcome,
    min_clearance_m, hil.obstacles; its faults not yet)."""
    who = [a for a in speeds if fault.applies(a)]
    out = []
    for e in fault.expect:
        name, _, arg = e.partition(":")
        ok, detail = True, ""
        if name == "no_collision":
            ok = result.outcome != "collision"
            detail = result.outcome
        elif name == "completed":
            ok = result.outcome == "completed"
            detail = result.outcome
        elif name == "min_clearance":
            got = result.min_clearance_m
            ok = got is not None and got >= float(arg) - 1e-9
            detail = f"min clearance {got} m"
        elif name == "stops_within":
            lim = float(arg)
            for a in who:
                tr = _speeds_after(speeds[a], fault.t0)
                if not tr or tr[0][1] < STOP_SPEED:
                    detail += f"{a}: not moving at {fault.t0:g} s; "
                    continue
                stop = next((t for t, v in tr if v < STOP_SPEED), None)
                if stop is None or stop - fault.t0 > lim + 1e-6:
                    ok = False
                    detail += f"{a}: stopped {'never' if stop is None else f'after {stop - fault.t0:.2f} s'}; "
                else:
                    detail += f"{a}: stopped after {stop - fault.t0:.2f} s; "
        elif name in ("no_motion_until_resume", "moves_after"):
            for a in who:
                tr = _speeds_after(speeds[a], fault.t0)
                stop = next((t for t, v in tr if v < STOP_SPEED), None)
                later = [r for r in resumes.get(a, []) if r >= fault.t0]
                until = later[0] if later else float("inf")
                if name == "moves_after" and arg == "t1":
                    until = fault.t1
                if name == "no_motion_until_resume":
                    if stop is not None:
                        moved = [t for t, v in tr if stop < t < until and v > STOP_SPEED]
                        if moved:
                            ok = False
                            detail += f"{a}: moved at {moved[0]:.2f} s before a resume; "
                else:
                    moved = [t for t, v in tr if t > until and v > STOP_SPEED]
                    if not moved:
                        ok = False
                        detail += f"{a}: did not move after the {arg} at {until:g} s; "
                    else:
                        detail += f"{a}: moved again at {moved[0]:.2f} s; "
        elif name in ("failsafe", "holding", "no_failsafe"):
            state = "failsafe" if name == "no_failsafe" else name
            for a in who:
                seen = [t for t, s in states.get(a, []) if s == state and t >= fault.t0 - 1e-6]
                if name == "no_failsafe":
                    if seen:
                        ok = False
                        detail += f"{a}: failsafe at {seen[0]:.2f} s; "
                elif not seen:
                    ok = False
                    detail += f"{a}: never reported {name}; "
                else:
                    detail += f"{a}: {name} at {seen[0]:.2f} s; "
        elif name == "tracked":
            ob = result.hil.obstacles.get(fault.params.get("id")) if result.hil is not None else None
            first = ob.first_tracked_s if ob is not None else {}
            early = {a: t for a, t in first.items() if t < fault.t0 - 1e-6}
            ok = bool(first) and not early
            detail = ("tracked by " + ", ".join(f"{a} from {t:.2f} s" for a, t in sorted(first.items()))
                      if first else "no controller tracked it")
            if early:
                detail += f"; before it appeared: {early}"
        out.append(ExpectationCheck(e, ok, detail.strip().rstrip(";")))
    return out


__all__ = ["Fault", "FaultFile", "FAULTS", "FormatError", "FaultInjector", "KINDS", "ACTIONS", "EXPECTATIONS",
           "parse_faults", "load_faults", "check_targets", "check_expectations"]
