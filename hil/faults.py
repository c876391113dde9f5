"""Fault injection from a file (in the spirit of ArduPilot's SIM_ parameters).

A fault file is TOML, one ``[[fault]]`` table per fault; times are scenario
seconds (0 = the clearances' epoch)::

    [[fault]]
    kind = "mocap_dropout"     # the body (or "*" = all) occluded (QTM NaN) over [t0, t1]
    body = "nv1"
    t0 = 5.0
    t1 = 5.6
    expect = ["stops_within:1.0", "no_collision"]

    [[fault]]
    kind = "link_loss"         # MAVLink packets dropped over [t0, t1], both directions
    aircraft = "nv2"           # or "*"
    link = "soc"               # "fc" or "soc"
    loss = 1.0                 # probability per packet (1.0 = cut); seeded, reproducible
    t0 = 4.0
    t1 = 9.0
    expect = ["stops_within:4.0", "no_collision"]

    [[fault]]
    kind = "ppm_unplugged"     # the converter receives nothing over [t0, t1] (watchdog)
    aircraft = "nv3"
    t0 = 3.0
    t1 = 6.0

    [[fault]]
    kind = "operator"          # a scripted SOC command at t: hold | resume | abort | deny | approve
    aircraft = "nv1"
    action = "hold"
    t = 4.0
    expect = ["stops_within:1.0", "moves_after:resume"]

Expectations (``expect``; checked on the plant truth and the SOC's view):

* ``no_collision``: the run's outcome is not ``collision``;
* ``completed``: the run completed;
* ``stops_within:S``: the affected aircraft's true speed is below 0.05 m/s
  within S seconds after the fault's start (t0 / t) -- only required if it
  was moving then;
* ``no_motion_until_resume``: after stopping it does not move (v < 0.05) until
  a later ``resume`` action for it (or the end of the run);
* ``failsafe``: the aircraft reported the ``failsafe`` taxi state after t0;
* ``holding``: the aircraft reported ``holding`` after t;
* ``moves_after:resume``: it moved again (v > 0.05) after a later resume.

Every fault is reported with each expectation's verdict.
"""
from __future__ import annotations

import random
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

KINDS = ("mocap_dropout", "link_loss", "ppm_unplugged", "operator")
STOP_SPEED = 0.05


class FaultError(ValueError):
    pass


@dataclass(frozen=True)
class Fault:
    kind: str
    t0: float
    t1: float
    target: str = "*"  # body or aircraft id, "*" = all
    link: str = ""
    loss: float = 1.0
    action: str = ""
    expect: tuple[str, ...] = ()

    def active(self, t: float) -> bool:
        return self.t0 <= t < self.t1

    def applies(self, who: str) -> bool:
        return self.target in ("*", who)

    def describe(self) -> str:
        if self.kind == "operator":
            return f"operator {self.action} {self.target} at {self.t0:g} s"
        what = {"mocap_dropout": f"mocap dropout of {self.target}",
                "link_loss": f"{self.link.upper()} link loss {self.loss:.0%} for {self.target}",
                "ppm_unplugged": f"PPM unplugged on {self.target}"}[self.kind]
        return f"{what} over [{self.t0:g}, {self.t1:g}] s"


def _num(d: dict, k: str, where: str, default: Any = ...) -> float:
    if k not in d:
        if default is ...:
            raise FaultError(f"{where}: {k}: missing")
        return default
    v = d[k]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise FaultError(f"{where}: {k}: must be a number, got {v!r}")
    return float(v)


def parse_faults(doc: dict, source: str = "<faults>") -> list[Fault]:
    unknown_top = set(doc) - {"fault", "description"}
    if unknown_top:
        raise FaultError(f"{source}: unknown key(s) {sorted(unknown_top)}")
    out = []
    for i, f in enumerate(doc.get("fault", [])):
        where = f"{source}: fault[{i}]"
        if not isinstance(f, dict):
            raise FaultError(f"{where}: must be a table")
        kind = f.get("kind")
        if kind not in KINDS:
            raise FaultError(f"{where}: kind: {kind!r} is not one of {', '.join(KINDS)}")
        allowed = {"kind", "t0", "t1", "t", "body", "aircraft", "link", "loss", "action", "expect", "note"}
        bad = set(f) - allowed
        if bad:
            raise FaultError(f"{where}: unknown key(s) {sorted(bad)}")
        expect = f.get("expect", [])
        if not isinstance(expect, list) or not all(isinstance(e, str) for e in expect):
            raise FaultError(f"{where}: expect: must be a list of strings")
        if kind == "operator":
            t = _num(f, "t", where)
            action = f.get("action")
            if action not in ("hold", "resume", "abort", "deny", "approve"):
                raise FaultError(f"{where}: action: {action!r} (hold, resume, abort, deny, approve)")
            out.append(Fault(kind, t, t, str(f.get("aircraft", "*")), action=action, expect=tuple(expect)))
            continue
        t0, t1 = _num(f, "t0", where), _num(f, "t1", where)
        if not t1 > t0:
            raise FaultError(f"{where}: t1 {t1} must be after t0 {t0}")
        if kind == "mocap_dropout":
            out.append(Fault(kind, t0, t1, str(f.get("body", "*")), expect=tuple(expect)))
        elif kind == "link_loss":
            link = f.get("link")
            if link not in ("fc", "soc"):
                raise FaultError(f"{where}: link: {link!r} (fc or soc)")
            loss = _num(f, "loss", where, 1.0)
            if not 0.0 < loss <= 1.0:
                raise FaultError(f"{where}: loss: {loss} must be in (0, 1]")
            out.append(Fault(kind, t0, t1, str(f.get("aircraft", "*")), link=link, loss=loss, expect=tuple(expect)))
        else:
            out.append(Fault(kind, t0, t1, str(f.get("aircraft", "*")), expect=tuple(expect)))
    return out


def load_faults(path: str | Path) -> list[Fault]:
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise FaultError(f"{p}: does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise FaultError(f"{p}: TOML syntax error: {exc}") from None
    return parse_faults(doc, str(p))


@dataclass
class FaultInjector:
    """What the harness asks each tick (``t`` = scenario time)."""

    faults: list[Fault] = field(default_factory=list)
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        self.injected: dict[int, int] = {}  # fault index -> packets dropped / frames hidden

    def _hit(self, i: int) -> None:
        self.injected[i] = self.injected.get(i, 0) + 1

    def mocap_hidden(self, body: str, t: float) -> bool:
        for i, f in enumerate(self.faults):
            if f.kind == "mocap_dropout" and f.applies(body) and f.active(t):
                self._hit(i)
                return True
        return False

    def link_drop(self, aircraft: str, link: str, t: float) -> bool:
        for i, f in enumerate(self.faults):
            if f.kind == "link_loss" and f.link == link and f.applies(aircraft) and f.active(t):
                if f.loss >= 1.0 or self._rng.random() < f.loss:
                    self._hit(i)
                    return True
        return False

    def ppm_unplugged(self, aircraft: str, t: float) -> bool:
        for i, f in enumerate(self.faults):
            if f.kind == "ppm_unplugged" and f.applies(aircraft) and f.active(t):
                self._hit(i)
                return True
        return False

    def operator_actions(self, aircraft: str) -> list[tuple[float, str]]:
        return [(f.t0, f.action) for f in self.faults if f.kind == "operator" and f.applies(aircraft)]


def _speeds_after(trace: list[tuple[float, float]], t0: float) -> list[tuple[float, float]]:
    return [(t, v) for t, v in trace if t >= t0 - 1e-9]


def check_expectations(fault: Fault, result: dict, speeds: dict[str, list[tuple[float, float]]],
                       states: dict[str, list[tuple[float, str]]],
                       resumes: dict[str, list[float]]) -> list[dict[str, Any]]:
    """Verdicts of one fault's expectations. ``speeds``: aircraft -> [(t, true v)];
    ``states``: aircraft -> [(t, taxi state)] as the SOC saw them; ``resumes``:
    aircraft -> times of resume actions."""
    who = [a for a in speeds if fault.applies(a)]
    out = []
    for e in fault.expect:
        name, _, arg = e.partition(":")
        ok, detail = True, ""
        if name == "no_collision":
            ok = result.get("outcome") != "collision"
            detail = result.get("outcome", "")
        elif name == "completed":
            ok = result.get("outcome") == "completed"
            detail = result.get("outcome", "")
        elif name == "stops_within":
            lim = float(arg)
            for a in who:
                tr = _speeds_after(speeds[a], fault.t0)
                if not tr or tr[0][1] < STOP_SPEED:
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
                        detail += f"{a}: did not move after the resume at {until:g} s; "
                    else:
                        detail += f"{a}: moved again at {moved[0]:.2f} s; "
        elif name in ("failsafe", "holding"):
            for a in who:
                seen = [t for t, s in states.get(a, []) if s == name and t >= fault.t0 - 1e-6]
                if not seen:
                    ok = False
                    detail += f"{a}: never reported {name}; "
                else:
                    detail += f"{a}: {name} at {seen[0]:.2f} s; "
        else:
            ok, detail = False, f"unknown expectation {e!r}"
        out.append({"expect": e, "ok": ok, "detail": detail.strip().rstrip(";")})
    return out


__all__ = ["Fault", "FaultError", "FaultInjector", "KINDS", "parse_faults", "load_faults", "check_expectations"]
