"""``safetaxi bench hil``: how fast the full HIL stack runs (issues 5 and 15), committed.

Targets: the 4-aircraft paper scenario in lockstep HIL (4 companion processes, all
emulators, FMU plants) at least 6x faster than real time on this 2-core machine with
its start-up included (issue 15; 3x without it was issue 5's), the start-up of a run
at most 1 s warm (the compiled controller and the bytecode cached); a 60 s real-time
run with 0 missed control deadlines.

What runs, each time through :func:`hil.harness.run_scenario` (the code
``safetaxi hil run`` runs):

1. lockstep, ``runs`` times: ``fixtures/scenarios/paper_intersection.toml``,
   SAFE-TAXI, the scripted SOC. Start-up = the harness's set-up (plan, emulators,
   FMU plants) + the companions' start until every one has answered its first
   TICK and streams mocap. Speed = simulated time (prelude included) / wall time
   of start-up and tick loop together (the loop alone beside it); median and worst
   over the runs. Every run must complete, with the same trace hash (lockstep is
   deterministic);
2. lockstep once more with the real SOC process in the loop (``--soc real
   --auto-approve``): the whole system's speed;
3. real time (speed factor 1): ``fixtures/scenarios/paper_intersection_long.toml``
   (the paper scenario with 16 m longer exit arms: about 62 s of simulated,
   so wall-clock, time). Missed control deadlines, two ways: a companion's
   control step longer than its 100 ms period (its own timing, from its
   flight log), and a control tick the harness completed more than one
   100 ms period after its wall-clock due time.

Numbers depend on what else the machine runs; run it on an idle machine. On a
shared host they also depend on the neighbours (the same code measured x3.4-3.7
and, an hour later, x2.7-3.1 here): a fixed probe (3000 estimator updates,
``host_probe_us``) is timed before and after the runs, to compare runs by.
"""
from __future__ import annotations

import statistics
import time
from typing import Any

from safetaxi.files.results import RunResult
from safetaxi.paths import FIXTURES, PAPER_SCENARIO

LONG = FIXTURES / "scenarios" / "paper_intersection_long.toml"
TARGET_SPEED = 6.0  # start-up included
TARGET_STARTUP_S = 1.0
TARGET_REALTIME_S = 60.0


def _summary(r: RunResult) -> dict[str, Any]:
    h = r.hil
    startup = round((h.wall_setup_s or 0.0) + (h.wall_startup_s or 0.0), 2)
    ls = h.links.lockstep
    return {"outcome": r.outcome, "comp_time_s": r.comp_time_s, "sim_time_s": h.sim_time_s,
            "total_sim_s": h.total_sim_s, "wall_s": h.wall_time_s, "startup_s": startup,
            "speed": round(h.total_sim_s / (h.wall_time_s + startup), 2), "loop_speed": h.real_time_factor,
            "ticks_sent": ls.ticks_sent, "ticks_skipped": ls.ticks_skipped,
            "deadline_misses": h.deadline_misses, "control_steps": h.control_steps,
            "step_ms_max": h.step_ms.max, "trace_sha256": h.trace_sha256,
            "realtime": h.realtime.to_json() if h.realtime is not None else None}


def host_probe_us(n: int = 3000) -> float:
    """Microseconds per :meth:`companion.estimator.BodyTrack.update` (the companion's hottest path)."""
    import math

    import numpy as np

    from companion.estimator import BodyTrack

    tr, rot, t = BodyTrack("probe"), np.eye(3), 0.0
    t0 = time.perf_counter()
    for k in range(n):
        t += 0.01
        tr.update(t, (1000.0 * math.sin(k / 100.0), 5.0 * k, 0.0), rot)
    return round((time.perf_counter() - t0) / n * 1e6, 1)


def run(runs: int = 3, realtime: bool = True) -> dict[str, Any]:
    from hil.harness import run_scenario

    t0 = time.monotonic()
    probe = [host_probe_us()]
    lock = [_summary(run_scenario(PAPER_SCENARIO)) for _ in range(runs)]
    soc = _summary(run_scenario(PAPER_SCENARIO, soc="real", auto_approve=True))
    rt = _summary(run_scenario(LONG, speed=1.0)) if realtime else None
    probe.append(host_probe_us())
    speeds = [x["speed"] for x in lock]
    startups = [x["startup_s"] for x in lock]
    report: dict[str, Any] = {
        "lockstep": {"runs": lock, "speed_median": statistics.median(speeds), "speed_min": min(speeds),
                     "startup_median_s": statistics.median(startups), "startup_max_s": max(startups),
                     "deterministic": len({x["trace_sha256"] for x in lock}) == 1,
                     "all_completed": all(x["outcome"] == "completed" for x in lock)},
        "lockstep_real_soc": soc,
        "realtime": rt,
        "host_probe_us": probe,
        "wall_s": round(time.monotonic() - t0, 1),
    }
    lk = report["lockstep"]
    lines = [f"host probe: {probe[0]} us per estimator update before the runs, {probe[1]} us after",
             f"HIL, {PAPER_SCENARIO.name}, lockstep (4 companion processes, QTM / PPM / FC emulators, FMU plants)"]
    for i, x in enumerate(lock, 1):
        lines.append(f"  run {i}: {x['outcome']} comp-time {x['comp_time_s']} s; {x['total_sim_s']} s simulated in "
                     f"{x['startup_s']} s start-up + {x['wall_s']} s -> x{x['speed']} real time (the loop alone "
                     f"x{x['loop_speed']}); TICKs sent {x['ticks_sent']}, idle ones skipped {x['ticks_skipped']}; "
                     f"deadline misses {x['deadline_misses']} of {x['control_steps']} steps")
    ok_speed = lk["speed_median"] >= TARGET_SPEED
    ok_startup = lk["startup_median_s"] <= TARGET_STARTUP_S
    lines.append(f"  speed (start-up included) median x{lk['speed_median']}  worst x{lk['speed_min']}   target >= "
                 f"x{TARGET_SPEED:.0f}: {'PASS' if ok_speed else 'FAIL'}; deterministic (same trace hash): "
                 f"{lk['deterministic']}")
    lines.append(f"  start-up median {lk['startup_median_s']} s  worst {lk['startup_max_s']} s   target <= "
                 f"{TARGET_STARTUP_S:.0f} s: {'PASS' if ok_startup else 'FAIL'}")
    lines.append(f"  with the real SOC process (--soc real --auto-approve): {soc['outcome']} comp-time "
                 f"{soc['comp_time_s']} s; x{soc['speed']} real time")
    if rt is not None:
        r = rt["realtime"] or {}
        misses = rt["deadline_misses"] + r.get("control_ticks_late", 0)
        long_enough = (rt["total_sim_s"] or 0) >= TARGET_REALTIME_S
        lines.append(f"HIL, {LONG.name}, real time (speed 1)")
        lines.append(f"  {rt['outcome']} comp-time {rt['comp_time_s']} s; {rt['total_sim_s']} s simulated in "
                     f"{rt['wall_s']} s of wall time")
        lines.append(f"  companion control steps over 100 ms: {rt['deadline_misses']} of {rt['control_steps']} "
                     f"(longest {rt['step_ms_max']} ms); control ticks > 100 ms behind the wall clock: "
                     f"{r.get('control_ticks_late')} (max lag {r.get('max_lag_ms')} ms, "
                     f"{r.get('ticks_behind')} of {r.get('ticks')} ticks behind at all)")
        lines.append(f"  missed control deadlines {misses}, run >= {TARGET_REALTIME_S:.0f} s: {long_enough}   "
                     f"target 0 misses in a 60 s real-time run: {'PASS' if misses == 0 and long_enough else 'FAIL'}")
    report["text"] = "\n".join(lines)
    return report


__all__ = ["run", "TARGET_SPEED", "TARGET_STARTUP_S", "TARGET_REALTIME_S"]
