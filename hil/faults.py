"""Fault injection from a file (in the spirit of ArduPilot's SIM_ parameters).

A fault file is TOML, one ``[[fault]]`` table per fault; times are scenario
seconds (0 = the clearances' epoch); ENU metres, radians, m/s, except where a
key says otherwise (QTM millimetres for mocap noise). Optional top-level keys:
``description`` (text) and ``max_time`` (scenario seconds: overrides the
scenario's ``max_time``, for a file whose checks are over before the run
would complete; the run then ends as ``timeout``, which passes only if no
fault of the file expects ``completed``).

Every kind, with its keys (``[...]`` = optional, with its default)::

    [[fault]]
    kind = "mocap_dropout"     # the body (or "*" = all) occluded (QTM NaN) over [t0, t1]
    body = "nv1"               # [*]
    t0 = 4.0
    t1 = 4.6

    [[fault]]
    kind = "mocap_noise"       # Gaussian noise on the body's 6D pose over [t0, t1]
    body = "*"                 # [*]
    sigma_mm = 2.0             # [2.0] per position axis, QTM millimetres
    sigma_rad = 0.01           # [0.01] per rotation axis (a small rotation applied to R)
    t0 = 0.0
    t1 = 30.0

    [[fault]]
    kind = "mocap_latency"     # every frame captured in [t0, t1] is delivered latency_s
    latency_s = 0.1            # later; its QTM timestamp stays the capture time. Frames
    t0 = 2.0                   # are never reordered: after t1 the stream catches up
    t1 = 12.0                  # (frames queued behind late ones go out with them)

    [[fault]]
    kind = "mocap_frame_drop"  # every frame captured in [t0, t1] is lost with probability
    drop = 0.25                # drop (QTM's frame number still counts it)
    t0 = 2.0
    t1 = 20.0

    [[fault]]
    kind = "link_loss"         # MAVLink packets dropped over [t0, t1], both directions
    aircraft = "nv2"           # [*]
    link = "soc"               # "fc" or "soc"
    loss = 1.0                 # [1.0] probability per packet (1.0 = cut)
    t0 = 4.0
    t1 = 9.0

    [[fault]]
    kind = "link_delay"        # every MAVLink packet the harness's end of the link sends or
    aircraft = "nv2"           # receives in [t0, t1] is held delay_s on the sim clock,
    link = "soc"               # order preserved (a packet never overtakes an earlier
    delay_s = 0.2              # one, also after t1)
    t0 = 2.0
    t1 = 20.0

    [[fault]]
    kind = "ppm_unplugged"     # the converter receives nothing over [t0, t1] (its 1 s
    aircraft = "nv3"           # watchdog then outputs the boot values: throttle idle)
    t0 = 3.0
    t1 = 6.0

    [[fault]]
    kind = "companion_kill"    # SIGKILL of that companion's process group at t; the same
    aircraft = "nv2"           # program with the same config starts again restart_after_s
    t = 12.0                   # later and joins the lockstep at that tick (it finds its
    restart_after_s = 2.0      # restart marker: it comes up holding)

    [[fault]]
    kind = "gust"              # wind into the FMU (wind_x, wind_y = air velocity over
    aircraft = "*"             # ground): steady_mps for the whole run plus a 1-cosine
    steady_mps = 0.5           # [0.0] gust of peak gust_mps over [t0, t1]
    gust_mps = 1.5             #   w(t) = steady + gust (1 - cos(2 pi (t - t0) / (t1 - t0))) / 2
    direction_rad = 1.5708     # where the air moves to, CCW from East (pi/2 = towards North)
    t0 = 5.0
    t1 = 9.0

    [[fault]]
    kind = "obstacle"          # an unplanned body: in the QTM body list from the start but
    id = "walker"              # occluded until t0, then at position + (t - t0) velocity;
    position = [3.0, -1.0]     # it leaves (occluded again, out of the safety check) at t1
    velocity = [0.0, 0.3]      # [[0, 0]]; companions track it as an obstacle of radius
    radius = 0.25              # (their config lists it, as a lab's lists every body)
    t0 = 3.0
    t1 = 12.0                  # [never]

    [[fault]]
    kind = "operator"          # a scripted SOC command at t: hold | resume | abort | deny | approve
    aircraft = "nv1"           # [*]
    action = "hold"
    t = 4.0

Every table may carry ``expect`` (a list, below) and ``note`` (text).

Expectations (``expect``; checked on the plant truth, the SOC's view and the
flight logs; "the affected aircraft" are those the fault's ``aircraft`` /
``body`` names, all for ``*`` and for the frame-level mocap kinds, gust and
obstacle):

* ``no_collision``: the run's outcome is not ``collision``;
* ``completed``: the run completed;
* ``min_clearance:M``: the run's smallest clearance (plant truth, every pair
  and obstacle) stayed at or above M metres;
* ``stops_within:S``: each affected aircraft's true speed is below 0.05 m/s
  within S seconds after the fault's start (t0 / t) -- only required if it
  was moving then;
* ``no_motion_until_resume``: after stopping it does not move (v > 0.05) until
  a later ``resume`` action for it (or the end of the run);
* ``failsafe``: the aircraft reported the ``failsafe`` taxi state after t0;
* ``no_failsafe``: ... it never reported ``failsafe`` after t0;
* ``holding``: it reported ``holding`` after t;
* ``moves_after:resume``: it moved again (v > 0.05) after a later resume;
* ``moves_after:t1``: it moved again after the fault's end, without a resume;
* ``tracked`` (obstacle only): some companion's controller had the body in
  its obstacle set, and none before t0.

Every fault is reported with how often it was injected (packets dropped or
delayed, frames hidden / perturbed / delayed / lost, plant steps with wind,
frames with the obstacle visible, kills, operator commands sent) and each
expectation's verdict. Random draws come from one stream per fault, seeded by
the scenario's seed and the fault's index: a run is reproducible, and adding
a fault does not change another fault's draws.
"""
from __future__ import annotations

import math
import random
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence

from safetaxi.files.results import ExpectationCheck, RunResult

KINDS = ("mocap_dropout", "mocap_noise", "mocap_latency", "mocap_frame_drop", "link_loss", "link_delay",
         "ppm_unplugged", "companion_kill", "gust", "obstacle", "operator")
ACTIONS = ("hold", "resume", "abort", "deny", "approve")
EXPECTATIONS = ("no_collision", "completed", "min_clearance", "stops_within", "no_motion_until_resume",
                "failsafe", "no_failsafe", "holding", "moves_after", "tracked")
STOP_SPEED = 0.05
INSTANT_KINDS = ("operator", "companion_kill")  # a time ``t`` instead of [t0, t1]
# kind -> its keys besides kind / expect / note; "body" / "aircraft" = its target
_KEYS = {
    "mocap_dropout": {"t0", "t1", "body"},
    "mocap_noise": {"t0", "t1", "body", "sigma_mm", "sigma_rad"},
    "mocap_latency": {"t0", "t1", "latency_s"},
    "mocap_frame_drop": {"t0", "t1", "drop"},
    "link_loss": {"t0", "t1", "aircraft", "link", "loss"},
    "link_delay": {"t0", "t1", "aircraft", "link", "delay_s"},
    "ppm_unplugged": {"t0", "t1", "aircraft"},
    "companion_kill": {"t", "aircraft", "restart_after_s"},
    "gust": {"t0", "t1", "aircraft", "steady_mps", "gust_mps", "direction_rad"},
    "obstacle": {"t0", "t1", "id", "position", "velocity", "radius"},
    "operator": {"t", "aircraft", "action"},
}


class FaultError(ValueError):
    pass


@dataclass(frozen=True)
class Fault:
    kind: str
    t0: float
    t1: float  # == t0 for an operator action; restart time for a kill; inf: never ends
    target: str = "*"  # body or aircraft id, "*" = all
    expect: tuple[str, ...] = ()
    params: Mapping[str, Any] = field(default_factory=dict)  # the kind's own keys (module text)
    where: str = field(default="", compare=False)  # "<file>: fault[i]", for error messages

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


# ---------------------------------------------------------------- parsing
def _num(d: dict, k: str, where: str, default: Any = ..., *, lo: float = -math.inf, hi: float = math.inf,
         lo_open: bool = False) -> float:
    if k not in d:
        if default is ...:
            raise FaultError(f"{where}: {k}: missing")
        return default
    v = d[k]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FaultError(f"{where}: {k}: must be a finite number, got {v!r}")
    v = float(v)
    if v < lo or (lo_open and v == lo) or v > hi:
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise FaultError(f"{where}: {k}: {v:g} must be in {rng}")
    return v


def _vec2(d: dict, k: str, where: str, default: Any = ...) -> tuple[float, float]:
    if k not in d:
        if default is ...:
            raise FaultError(f"{where}: {k}: missing")
        return default
    v = d[k]
    if not (isinstance(v, list) and len(v) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
        raise FaultError(f"{where}: {k}: must be [east, north] (two finite numbers), got {v!r}")
    return float(v[0]), float(v[1])


def _name(d: dict, k: str, where: str, default: Any = ...) -> str:
    if k not in d:
        if default is ...:
            raise FaultError(f"{where}: {k}: missing")
        return default
    v = d[k]
    if not isinstance(v, str) or not v.strip() or v != v.strip():
        raise FaultError(f"{where}: {k}: must be a non-empty name, got {v!r}")
    return v


def _expectations(f: dict, kind: str, where: str) -> tuple[str, ...]:
    expect = f.get("expect", [])
    if not isinstance(expect, list) or not all(isinstance(e, str) for e in expect):
        raise FaultError(f"{where}: expect: must be a list of strings")
    for e in expect:
        name, colon, arg = e.partition(":")
        if name not in EXPECTATIONS:
            raise FaultError(f"{where}: expect: {e!r} is not one of {', '.join(EXPECTATIONS)}")
        if name in ("stops_within", "min_clearance"):
            try:
                ok = math.isfinite(float(arg)) and (float(arg) > 0 or name == "min_clearance")
            except ValueError:
                ok = False
            if not ok:
                raise FaultError(f"{where}: expect: {e!r} needs a number ({name}:SECONDS or METRES)")
        elif name == "moves_after":
            if arg not in ("resume", "t1"):
                raise FaultError(f"{where}: expect: {e!r}: moves_after:resume or moves_after:t1")
            if arg == "t1" and kind in INSTANT_KINDS:
                raise FaultError(f"{where}: expect: {e!r}: an instant fault has no t1")
        elif colon:
            raise FaultError(f"{where}: expect: {e!r} takes no argument")
        if name == "tracked" and kind != "obstacle":
            raise FaultError(f"{where}: expect: 'tracked' is for obstacle faults")
    return tuple(expect)


def _parse_one(f: Any, where: str) -> Fault:
    if not isinstance(f, dict):
        raise FaultError(f"{where}: must be a table")
    kind = f.get("kind")
    if kind not in KINDS:
        raise FaultError(f"{where}: kind: {kind!r} is not one of {', '.join(KINDS)}")
    bad = set(f) - _KEYS[kind] - {"kind", "expect", "note"}
    if bad:
        raise FaultError(f"{where}: unknown key(s) {sorted(bad)} for kind {kind!r} "
                         f"(allowed: {', '.join(sorted(_KEYS[kind]))}, expect, note)")
    if "note" in f and not isinstance(f["note"], str):
        raise FaultError(f"{where}: note: must be text")
    expect = _expectations(f, kind, where)
    target = "*"
    if "body" in _KEYS[kind]:
        target = _name(f, "body", where, "*")
    elif "aircraft" in _KEYS[kind]:
        target = _name(f, "aircraft", where, "*")
    p: dict[str, Any] = {}
    if kind in INSTANT_KINDS:
        t0 = _num(f, "t", where)
        t1 = t0
        if kind == "operator":
            action = f.get("action")
            if action not in ACTIONS:
                raise FaultError(f"{where}: action: {action!r} is not one of {', '.join(ACTIONS)}")
            p["action"] = action
        else:
            if target == "*":
                raise FaultError(f"{where}: aircraft: name the one companion to kill")
            if t0 < 0:
                raise FaultError(f"{where}: t: {t0:g} must be >= 0 (after the prelude's start-up)")
            p["restart_after_s"] = _num(f, "restart_after_s", where, lo=0.0, lo_open=True)
            t1 = t0 + p["restart_after_s"]
        return Fault(kind, t0, t1, target, expect, p, where)
    t0 = _num(f, "t0", where)
    t1 = _num(f, "t1", where, math.inf) if kind == "obstacle" else _num(f, "t1", where)
    if not t1 > t0:
        raise FaultError(f"{where}: t1: {t1:g} must be after t0 {t0:g}")
    if kind == "mocap_noise":
        p["sigma_mm"] = _num(f, "sigma_mm", where, 2.0, lo=0.0)
        p["sigma_rad"] = _num(f, "sigma_rad", where, 0.01, lo=0.0, hi=0.5)
        if p["sigma_mm"] == 0 and p["sigma_rad"] == 0:
            raise FaultError(f"{where}: sigma_mm and sigma_rad: at least one must be > 0")
    elif kind == "mocap_latency":
        p["latency_s"] = _num(f, "latency_s", where, lo=0.0, hi=10.0, lo_open=True)
    elif kind == "mocap_frame_drop":
        p["drop"] = _num(f, "drop", where, lo=0.0, hi=1.0, lo_open=True)
    elif kind in ("link_loss", "link_delay"):
        link = f.get("link")
        if link not in ("fc", "soc"):
            raise FaultError(f"{where}: link: {link!r} (fc or soc)")
        p["link"] = link
        if kind == "link_loss":
            p["loss"] = _num(f, "loss", where, 1.0, lo=0.0, hi=1.0, lo_open=True)
        else:
            p["delay_s"] = _num(f, "delay_s", where, lo=0.0, hi=60.0, lo_open=True)
    elif kind == "gust":
        p["steady_mps"] = _num(f, "steady_mps", where, 0.0, lo=0.0, hi=20.0)
        p["gust_mps"] = _num(f, "gust_mps", where, lo=0.0, hi=20.0, lo_open=True)
        p["direction_rad"] = _num(f, "direction_rad", where, lo=-2 * math.pi, hi=2 * math.pi)
    elif kind == "obstacle":
        p["id"] = _name(f, "id", where)
        p["position"] = _vec2(f, "position", where)
        p["velocity"] = _vec2(f, "velocity", where, (0.0, 0.0))
        p["radius"] = _num(f, "radius", where, lo=0.0, hi=10.0, lo_open=True)
    return Fault(kind, t0, t1, target, expect, p, where)


def parse_faults(doc: dict, source: str = "<faults>") -> FaultFile:
    unknown_top = set(doc) - {"fault", "description", "max_time"}
    if unknown_top:
        raise FaultError(f"{source}: unknown key(s) {sorted(unknown_top)} (allowed: fault, description, max_time)")
    if "description" in doc and not isinstance(doc["description"], str):
        raise FaultError(f"{source}: description: must be text")
    max_time = _num(doc, "max_time", source, None, lo=0.0, lo_open=True)
    tables = doc.get("fault", [])
    if not isinstance(tables, list):
        raise FaultError(f"{source}: fault: must be an array of tables ([[fault]])")
    faults = tuple(_parse_one(f, f"{source}: fault[{i}]") for i, f in enumerate(tables))
    ids = [f.params["id"] for f in faults if f.kind == "obstacle"]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise FaultError(f"{source}: obstacle id(s) {dup} given more than once")
    return FaultFile(faults, doc.get("description", ""), max_time, source)


def load_faults(path: str | Path) -> FaultFile:
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise FaultError(f"{p}: does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FaultError(f"{p}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise FaultError(f"{p}: TOML syntax error: {exc}") from None
    return parse_faults(doc, str(p))


def check_targets(ff: FaultFile, aircraft: Sequence[str], bodies: Sequence[str]) -> None:
    """Names in the faults against the scenario's (FaultError naming the file, fault and key);
    an obstacle fault's body counts as a body for the other faults."""
    all_bodies = list(bodies) + [f.params["id"] for f in ff.faults if f.kind == "obstacle"]
    for f in ff.faults:
        if f.target == "*":
            pass
        elif "body" in _KEYS[f.kind]:
            if f.target not in all_bodies:
                raise FaultError(f"{f.where}: body: {f.target!r} is not a body of the scenario "
                                 f"({', '.join(all_bodies)})")
        elif f.target not in aircraft:
            raise FaultError(f"{f.where}: aircraft: {f.target!r} is not an aircraft of the scenario "
                             f"({', '.join(aircraft)})")
        if f.kind == "obstacle" and f.params["id"] in bodies:
            raise FaultError(f"{f.where}: id: {f.params['id']!r} is already a body of the scenario")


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


__all__ = ["Fault", "FaultFile", "FaultError", "FaultInjector", "KINDS", "ACTIONS", "EXPECTATIONS",
           "parse_faults", "load_faults", "check_targets", "check_expectations"]
