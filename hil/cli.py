"""``safetaxi hil run``: the function the typer CLI wires in.

    from hil.cli import hil_run
    rc = hil_run("fixtures/scenarios/paper_intersection.toml", faults=None, speed="lockstep",
                 record=None, junit="out/hil.xml", as_json=True)

Exit status: 0 when every pass criterion holds; 1 when one fails (collision,
deadlock, timeout, a fault not handled as expected, a companion that did not
exit cleanly); 2 for bad input (scenario or fault file, speed).

Pass criteria: :meth:`safetaxi.files.results.RunResult.criteria` (completed, or what
the faults allow; no collision; every fault's expectations met; every process exited
cleanly); the JUnit report has one test case per criterion.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Optional

from safetaxi.files.results import Criterion, RunResult, table, write_junit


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
            mocap_hz: float = 100.0, foxglove_port: Optional[int] = None, record_flight_logs: bool = True) -> int:
    from safetaxi.files.toml_schema import FormatError

    from .harness import run_scenario

    name = Path(scenario).stem
    t0 = time.monotonic()
    try:
        sp = _parse_speed(speed)
        result = run_scenario(scenario, method=method, speed=sp, faults=faults, record=record, soc=soc,
                              auto_approve=auto_approve or soc == "scripted", web_port=web_port,
                              soc_accounts=soc_accounts, on_console=_announce, mocap_hz=mocap_hz,
                              foxglove_port=foxglove_port, record_flight_logs=record_flight_logs)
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
    checks = result.criteria()
    if junit:
        write_junit(junit, result, checks, name=name, wall_s=time.monotonic() - t0)
    if as_json:
        print(json.dumps(result.to_json(checks), indent=2))
    else:
        _print_report(result, checks)
    return 0 if all(c.ok for c in checks) else 1


def _print_report(result: RunResult, checks: list[Criterion]) -> None:
    h = result.hil
    print(table([result]))
    if h is None:  # refused before anything started
        if result.refusal is not None:
            print(f"  refused: {result.refusal.reason}")
        return
    print(f"  {h.sim_time_s} s simulated in {h.wall_time_s} s (x{h.real_time_factor}), "
          f"deadline misses {h.deadline_misses}, actuator latency {h.actuator_latency_ms.median} ms median")
    for f in result.faults:
        print(f"  fault {f.fault}: {'handled' if f.ok else 'NOT handled as expected'}")
        for c in f.checks:
            print(f"    {c.expect}: {'ok' if c.ok else 'FAILED'} {c.detail}")
    if result.soc is not None:
        r = result.soc
        print(f"  SOC: planned order {result.planned_order}, decisions "
              f"{', '.join(f'{a} by {o}' for o, a, _c in r.decisions) or 'none'}, audit rows {r.audit_rows}")
    for c in checks:
        if not c.ok:
            print(f"  FAILED {c.name}: {c.detail}")
