"""``safetaxi bench``: the core benchmark (committed, not a timed test).

* every MPC solve of the paper scenario, per method: success rate and solve
  time (median, p99, max), target p99 < 50 ms;
* the planner: passing order and slots for 10, 100 and 1000 aircraft at one
  intersection; a minimum-snap reference for a 10-waypoint route.
"""
from __future__ import annotations

import os
import platform
import time

import numpy as np

from safetaxi.core.closed_loop import METHODS, PARKED, simulate
from safetaxi.core.conflict import resolve
from safetaxi.core.minsnap import min_snap
from safetaxi.files.scenario_file import load_scenario
from safetaxi.paths import PAPER_SCENARIO



def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def _time_ms(fn, repeats: int) -> dict:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t) * 1e3)
    a = np.array(samples)
    return {"median_ms": float(np.median(a)), "max_ms": float(a.max()), "repeats": repeats}


def planner_timings(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for n in (10, 100, 1000):
        eta_in = np.sort(rng.uniform(0, n * 0.8, n))
        eta_out = eta_in + rng.uniform(3, 6, n)
        prio = rng.integers(1, 4, n)
        out[f"resolve_{n}"] = _time_ms(lambda: resolve(eta_in, eta_out, prio, 4.0, seed), 20 if n < 1000 else 5)
    pts = np.cumsum(rng.uniform(0.5, 2.0, (10, 2)), axis=0)
    times = np.arange(10) * 2.0
    out["minsnap_10_waypoints"] = _time_ms(lambda: min_snap(pts, times), 50)
    return out


def run() -> dict:
    sc = load_scenario(PAPER_SCENARIO)
    methods = {}
    for m in METHODS:
        t0 = time.perf_counter()
        r = simulate(sc, m)
        wall = time.perf_counter() - t0
        # a parked aircraft's steps are no solves (it stays braked at its goal)
        sources = [s for tr in r.traces.values() for s in tr.source if s != PARKED]
        ms = np.array(r.solve_ms)
        methods[m] = {
            "outcome": r.outcome,
            "solves": len(sources),
            "success_rate": sources.count("mpc") / len(sources),
            "median_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()),
            "wall_s": wall,
        }
    planner = planner_timings()
    lines = [f"machine: {machine()}", "", "MPC solves on the paper scenario (target: all succeed, p99 < 50 ms)"]
    lines.append(f"{'method':<12} {'outcome':<10} {'solves':>6} {'success':>8} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'wall s':>7}")
    for m, v in methods.items():
        lines.append(f"{m:<12} {v['outcome']:<10} {v['solves']:>6} {v['success_rate']:>8.1%} {v['median_ms']:>10.3f} {v['p99_ms']:>8.3f} {v['max_ms']:>8.3f} {v['wall_s']:>7.2f}")
    lines += ["", "planner (median / max of repeats)"]
    for k, v in planner.items():
        lines.append(f"{k:<22} {v['median_ms']:>9.3f} ms / {v['max_ms']:>9.3f} ms")
    return {"machine": machine(), "methods": methods, "planner": planner, "text": "\n".join(lines)}
