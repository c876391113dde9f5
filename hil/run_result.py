"""The parts of a HIL run's result (:class:`safetaxi.files.results.RunResult`) that come
from the companions' flight logs, the links' counters and the fault checks.

Numbers are rounded as the result shows them; a value that could not be measured (no
sample, or not finite) is None.
"""
from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from safetaxi.files.flightlog import read_messages
from safetaxi.files.results import (AircraftLinks, FaultReport, LatencyStats, ObstacleStats, PpmLinkStats,
                                    RealtimeStats, RunResult, SolveStats, StepStats)

from .actuator_port import ActuatorPort
from .faults import Fault, FaultInjector, check_expectations
from .outcome import OutcomeMonitor

DEPLOYMENT_STEP_BUDGET_MS = 100.0  # the control period: a step longer than this misses its deadline


def rounded(v: Any, nd: int = 2) -> Optional[float]:
    """``v`` rounded to ``nd`` digits; None for None or a value that is not finite."""
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else round(float(v), nd)


@dataclass
class FlightLogStats:
    """What one companion's flight logs (a restart's files included) say about its control."""

    solve_ms: list[float] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    sources: Counter = field(default_factory=Counter)  # command source -> steps ("mpc", "brake", ...)
    first_tracked: dict[str, float] = field(default_factory=dict)  # body -> scenario time first avoided


def read_flight_logs(log_dir: Optional[Path], epoch_unix: float) -> FlightLogStats:
    """The ``/controller`` records of every flight log in ``log_dir`` (None: never started)."""
    out = FlightLogStats()
    if log_dir is None:
        return out
    for f in sorted(log_dir.glob("*.mcap")):
        try:
            for _s, ch, m in read_messages(str(f)):
                if ch.topic != "/controller":
                    continue
                d = json.loads(m.data)
                for name in d.get("obstacles", ()):
                    t = round(m.log_time / 1e9 - epoch_unix, 3)
                    out.first_tracked[name] = min(out.first_tracked.get(name, math.inf), t)
                if d.get("solve_ms") is not None:
                    out.solve_ms.append(float(d["solve_ms"]))
                if d.get("step_ms") is not None:
                    out.step_ms.append(float(d["step_ms"]))
                out.sources[d.get("source", "?")] += 1
        except Exception as exc:  # a damaged log must not hide the run's result
            out.sources[f"log_error:{type(exc).__name__}"] += 1
    return out


def solve_stats(logs: Mapping[str, FlightLogStats]) -> SolveStats:
    solve = [x for log in logs.values() for x in log.solve_ms if math.isfinite(x)]
    ms = np.array(solve) if solve else np.array([np.nan])
    return SolveStats(rounded(float(np.median(ms)), 3), rounded(float(np.percentile(ms, 99)), 3),
                      rounded(float(np.max(ms)), 3))


def fallback_counts(logs: Mapping[str, FlightLogStats]) -> dict[str, int]:
    """Control steps by every source but the MPC's own command, over all aircraft."""
    fallbacks: Counter = Counter()
    for log in logs.values():
        for k, v in log.sources.items():
            if k != "mpc":
                fallbacks[k] += v
    return dict(sorted(fallbacks.items()))


def control_steps(logs: Mapping[str, FlightLogStats]) -> tuple[list[float], StepStats]:
    """Every finite control step time (ms), and their statistics."""
    steps = [x for log in logs.values() for x in log.step_ms if math.isfinite(x)]
    return steps, StepStats(rounded(float(np.median(steps)), 3) if steps else None,
                            rounded(float(np.max(steps)), 3) if steps else None)


def deadline_misses(steps: Sequence[float]) -> int:
    return sum(1 for s in steps if s > DEPLOYMENT_STEP_BUDGET_MS)


def latency_stats(ports: Sequence[ActuatorPort]) -> LatencyStats:
    lat = [x for p in ports for x in p.latencies]
    return LatencyStats(rounded(float(np.median(lat)) * 1000, 1) if lat else None,
                        rounded(float(np.max(lat)) * 1000, 1) if lat else None, len(lat))


def realtime_stats(ticks: int, lag_s: Sequence[float], control_ticks_late: int) -> RealtimeStats:
    return RealtimeStats(ticks, len(lag_s), rounded(max(lag_s, default=0.0) * 1000, 1), control_ticks_late)


def aircraft_links(fc: dict[str, Any], soc: dict[str, Any], telemetry: Mapping[str, int], ppm: ActuatorPort,
                   total_sim_s: float) -> AircraftLinks:
    """One aircraft's links: the FC and SOC sides' counters (their states and texts are the
    aircraft's, not the link's), the SOC side's telemetry rates, its converter's counters."""
    fw = ppm.firmware
    return AircraftLinks(
        fc=fc, soc={k: v for k, v in soc.items() if k not in ("states", "statustexts")},
        soc_telemetry_hz={k: rounded(v / max(total_sim_s, 1e-9), 1) for k, v in sorted(telemetry.items())},
        ppm=PpmLinkStats(ppm.bytes_received, ppm.bytes_dropped, fw.valid_packets, fw.bad_checksums,
                         fw.watchdog_trips))


def obstacle_stats(monitor: OutcomeMonitor, logs: Mapping[str, FlightLogStats]) -> dict[str, ObstacleStats]:
    """Per obstacle body: its smallest clearance, and when each controller first avoided it."""
    return {oid: ObstacleStats(rounded(monitor.obs_min_clear[oid], 4),
                               {aid: log.first_tracked[oid] for aid, log in logs.items() if oid in log.first_tracked})
            for oid in monitor.obstacles}


def fault_reports(faults: Sequence[Fault], injector: FaultInjector, result: RunResult, monitor: OutcomeMonitor,
                  states: Mapping[str, list[tuple[float, str]]]) -> list[FaultReport]:
    """Each fault's expectations checked against the run (``states``: aircraft -> the taxi
    states the SOC side saw, in scenario time)."""
    speeds = {aid: monitor.v_trace(aid) for aid in monitor.tracks}
    resumes = {aid: [t for t, k, _i in injector.operator_actions(aid) if k == "resume"] for aid in monitor.tracks}
    out = []
    for i, f in enumerate(faults):
        checks = check_expectations(f, result, speeds, dict(states), resumes)
        out.append(FaultReport(f.describe(), f.kind, injector.injected.get(i, 0), checks, all(c.ok for c in checks)))
    return out


__all__ = ["FlightLogStats", "read_flight_logs", "rounded", "solve_stats", "fallback_counts", "control_steps",
           "deadline_misses", "latency_stats", "realtime_stats", "aircraft_links", "obstacle_stats",
           "fault_reports", "DEPLOYMENT_STEP_BUDGET_MS"]
