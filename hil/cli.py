"""``safetaxi hil run``: the function the typer CLI wires in, and the JUnit writer.

    from hil.cli import hil_run
    rc = hil_run("fixtures/scenarios/paper_intersection.toml", faults=None, speed="lockstep",
                 record=None, junit="out/hil.xml", as_json=True)

Exit status: 0 when every pass criterion holds; 1 when one fails (collision,
deadlock, timeout, a fault not handled as expected, a companion that did not
exit cleanly); 2 for bad input (scenario or fault file, speed).

Pass criteria (``criteria(result)``): outcome ``completed`` -- unless every
fault of the run declares ``expect`` without ``completed`` and allows the
observed outcome, i.e. a run with faults passes on ``no_collision`` when
its faults say so; no collision ever; every fault's expectations met; every
companion (and the real SOC, ``--soc real``) exited with status 0 after SIGTERM.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Optional
from xml.sax.saxutils import escape, quoteattr


def criteria(result: dict[str, Any]) -> list[dict[str, Any]]:
    """Named pass criteria with verdicts."""
    out = []
    faults = result.get("faults", [])
    tolerate = bool(faults) and all(
        f["checks"] and not any(c["expect"] == "completed" for c in f["checks"]) for f in faults)
    outcome = result.get("outcome")
    if tolerate:
        out.append({"name": "outcome", "ok": outcome in ("completed", "timeout", "deadlock"),
                    "detail": f"{outcome} (faults injected: completion not required)"})
    else:
        out.append({"name": "outcome", "ok": outcome == "completed", "detail": str(outcome)})
    out.append({"name": "no_collision", "ok": outcome != "collision" and not result.get("collisions"),
                "detail": f"min clearance {result.get('min_clearance_m')} m"})
    for f in faults:
        bad = [c for c in f["checks"] if not c["ok"]]
        out.append({"name": f"fault: {f['fault']}", "ok": not bad,
                    "detail": "; ".join(f"{c['expect']}: {'ok' if c['ok'] else 'FAILED'} {c['detail']}"
                                        for c in f["checks"]) or "no expectation declared"})
    if "soc" in result:
        code = result["soc"].get("exit_code")
        out.append({"name": "soc_exits_cleanly", "ok": code == 0, "detail": f"exit status {code}"})
    codes = result.get("hil", {}).get("companion_exit_codes", {})
    out.append({"name": "companions_exit_cleanly", "ok": all(c == 0 for c in codes.values()),
                "detail": json.dumps(codes)})
    return out


def write_junit(path: str | Path, result: Optional[dict[str, Any]], checks: list[dict[str, Any]],
                *, name: str, wall_s: float, error: Optional[str] = None) -> None:
    """One <testsuite> with one <testcase> per pass criterion (or one error)."""
    cases = []
    if error is not None:
        cases.append(f'    <testcase classname="hil.{escape(name)}" name="run" time="{wall_s:.3f}">\n'
                     f'      <error message={quoteattr(error.splitlines()[0] if error else "error")}>'
                     f'{escape(error)}</error>\n    </testcase>')
    for c in checks:
        body = "" if c["ok"] else f'\n      <failure message={quoteattr(c["detail"][:200])}>{escape(c["detail"])}</failure>\n    '
        cases.append(f'    <testcase classname="hil.{escape(name)}" name={quoteattr(c["name"])} time="0">{body}</testcase>')
    failures = sum(1 for c in checks if not c["ok"])
    props = ""
    if result is not None:
        h = result.get("hil", {})
        items = {"outcome": result.get("outcome"), "comp_time_s": result.get("comp_time_s"),
                 "real_time_factor": h.get("real_time_factor"), "deadline_misses": h.get("deadline_misses")}
        props = "    <properties>\n" + "".join(
            f'      <property name={quoteattr(k)} value={quoteattr(str(v))}/>\n' for k, v in items.items()) + "    </properties>\n"
    xml = ('<?xml version="1.0" encoding="UTF-8"?>\n'
           f'<testsuites>\n  <testsuite name={quoteattr("hil." + name)} tests="{len(cases)}" '
           f'failures="{failures}" errors="{1 if error else 0}" time="{wall_s:.3f}">\n'
           + props + "\n".join(cases) + "\n  </testsuite>\n</testsuites>\n")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(xml)


def _parse_speed(speed: Any) -> Any:
    if speed in (None, "", "lockstep"):
        return "lockstep"
    try:
        v = float(speed)
    except (TypeError, ValueError):
        raise ValueError(f"--speed {speed!r}: use 'lockstep' or a real-time factor such as 1.0") from None
    if not v > 0:
        raise ValueError(f"--speed {speed!r}: the real-time factor must be > 0")
    return v


def _announce(soc: Any) -> None:
    who = (f"log in as {soc.HIL_OPERATOR!r}, password {soc.password!r}" if soc.hil_role == "operator"
           else "log in with your accounts file's operator")
    print(f"SOC console: {soc.web_url}  ({who})", file=sys.stderr, flush=True)


def hil_run(scenario: str, faults: Optional[str] = None, speed: Any = "lockstep", record: Optional[str] = None,
            junit: Optional[str] = None, as_json: bool = False, method: str = "safetaxi", soc: str = "scripted",
            auto_approve: bool = False, web_port: int = 0, soc_accounts: Optional[str] = None,
            mocap_hz: float = 100.0) -> int:
    from safetaxi.files.toml_schema import FormatError

    from .harness import run_scenario

    name = Path(scenario).stem
    t0 = time.monotonic()
    try:
        sp = _parse_speed(speed)
        result = run_scenario(scenario, method=method, speed=sp, faults=faults, record=record, soc=soc,
                              auto_approve=auto_approve or soc == "scripted", web_port=web_port,
                              soc_accounts=soc_accounts, on_console=_announce, mocap_hz=mocap_hz)
    except (FormatError, ValueError, FileNotFoundError) as exc:
        print(f"safetaxi hil run: {exc}", file=sys.stderr)
        if junit:
            write_junit(junit, None, [], name=name, wall_s=time.monotonic() - t0, error=str(exc))
        return 2
    except KeyboardInterrupt:
        print("safetaxi hil run: interrupted (everything it started was stopped)", file=sys.stderr)
        return 130
    except Exception as exc:  # a harness or companion failure: report, non-zero
        import traceback

        text = "".join(traceback.format_exception(exc))
        print(f"safetaxi hil run: {type(exc).__name__}: {exc}", file=sys.stderr)
        if junit:
            write_junit(junit, None, [], name=name, wall_s=time.monotonic() - t0, error=text)
        return 1
    checks = criteria(result)
    result["pass"] = all(c["ok"] for c in checks)
    result["criteria"] = checks
    if junit:
        write_junit(junit, result, checks, name=name, wall_s=time.monotonic() - t0)
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        from safetaxi.cli.simulate import table

        h = result["hil"]
        print(table([result]))
        print(f"  {h['sim_time_s']} s simulated in {h['wall_time_s']} s (x{h['real_time_factor']}), "
              f"deadline misses {h['deadline_misses']}, actuator latency {h['actuator_latency_ms']['median']} ms median")
        for f in result.get("faults", []):
            print(f"  fault {f['fault']}: {'handled' if f['ok'] else 'NOT handled as expected'}")
            for c in f["checks"]:
                print(f"    {c['expect']}: {'ok' if c['ok'] else 'FAILED'} {c['detail']}")
        if "soc" in result:
            r = result["soc"]
            print(f"  SOC: planned order {result['hil']['planned_order']}, decisions "
                  f"{', '.join(f'{a} by {o}' for o, a, _c in r['decisions']) or 'none'}, audit rows {r['audit_rows']}")
        for c in checks:
            if not c["ok"]:
                print(f"  FAILED {c['name']}: {c['detail']}")
    return 0 if result["pass"] else 1
