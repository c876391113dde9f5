"""``safetaxi bench layout``: routing and resolving on an airport layout, committed.

Targets (issue 14): route and resolve 50 aircraft on a 30-junction layout <= 100 ms; re-plan
after one aircraft's delay <= 20 ms.

The layout (generated, in ENU at the lab floor's scale, Night Vapor aircraft: radius 0.25 m,
speed 0.5 m/s, d_safe 0.35 m): a 6 x 5 grid of taxiways 5 m apart, every crossing a
junction, and at each of the 30 crossings a one-way-free spur to the south-east with three
holding positions and a stand at its end, 1 m apart. 50 aircraft start on the outer two
places of 25 spurs and are cleared to the inner two places of the spur five further on, so
that every place is used once; the one from the stand follows the other out and in.

* **route + resolve**: :func:`~safetaxi.core.taxi_routing.plan_routes` (``MODE``) and
  :func:`~safetaxi.core.coordination.coordinate` over the routes (the robust planner: every
  conflict ordered, holds, deadlock freedom, timing), the junctions as its intersections;
  the same with conflict-aware routes (``AWARE``, no target: its choice of leaders deadlocks
  and is repaired by the search);
* **re-plan after a delay**: the traffic (:class:`~safetaxi.core.traffic.Traffic`) of that
  plan, observed 3 s in with every aircraft where its plan has it but one (``a2``, a late
  approval: still at its stand, 3 s behind): the observation whose lateness triggers the
  re-plan (the late one and the aircraft its new timing pushes back re-timed from where they
  are, every hold kept: :func:`~safetaxi.core.coordination.retime`), timed whole; ``retimed``
  counts the aircraft whose flight plan it changed. Then the same with each aircraft the late
  one in turn (``replan_each_ms``).
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from safetaxi.core.airfield import HOLDING, STAND, Airfield, Spot, Way
from safetaxi.core.coordination import Agent, CoordinationParams, coordinate
from safetaxi.core.planner import route_through
from safetaxi.core.taxi_routing import RouteRequest, junctions_used, plan_routes
from safetaxi.core.taxiway_graph import TaxiwayGraph
from safetaxi.core.traffic import Member, Traffic
from safetaxi.heap import freeze_startup_heap

from .core import machine

RADIUS, SPEED, LENGTH, D_SAFE, ACCEL, PHI_MAX = 0.25, 0.5, 0.5, 0.35, 0.5, np.pi / 6
TARGET_RESOLVE_MS, TARGET_REPLAN_MS = 100.0, 20.0
#: the routes of the target; conflict-aware ones are timed too (``aware_ms``): on this grid their
#: per-conflict choice of leaders has a cycle, which the coordination's search repairs
MODE, AWARE = "shortest", "conflict_aware"


def grid_layout(cols: int = 6, rows: int = 5, spacing: float = 5.0, width: float = 0.8) -> Airfield:
    ways: list[Way] = []
    for r in range(rows):
        ways.append(Way("taxiway", f"R{r + 1}", tuple((c * spacing, -r * spacing) for c in range(cols)), width, 0,
                        len(ways)))
    for c in range(cols):
        ways.append(Way("taxiway", f"C{c + 1}", tuple((c * spacing, -r * spacing) for r in range(rows)), width, 0,
                        len(ways)))
    spots: list[Spot] = []
    d = np.array([1.0, -1.0]) / np.sqrt(2.0)
    for k in range(cols * rows):
        node = np.array([(k % cols) * spacing, -(k // cols) * spacing])
        end = node + 4.3 * d
        ways.append(Way("taxilane", f"P{k + 1}", (tuple(node), tuple(end)), width, 0, len(ways)))
        for j, s in enumerate((1.3, 2.3, 3.3, 4.3)):
            p = node + s * d
            spots.append(Spot(STAND if j == 3 else HOLDING, f"P{k + 1}.{j + 1}", (float(p[0]), float(p[1])), -1))
    return Airfield("bench_grid", tuple(ways), tuple(spots))


def requests(n: int = 50, spurs: int = 30) -> list[RouteRequest]:
    out = []
    for i in range(n):
        k, outer = i // 2, 3 + i % 2  # spur k's places 3 and 4 (the stand)
        goal_spur = (k + 5) % spurs
        # the one from the stand goes to the inner place: it follows the other out and in
        out.append(RouteRequest(f"a{i + 1}", f"P{k + 1}.{outer}", f"P{goal_spur + 1}.{2 - i % 2}", 1 + k % 3))
    return out


def _agents(routes, reqs) -> list[Agent]:
    return [Agent(r.aircraft, route_through(routes[r.aircraft].points, LENGTH, PHI_MAX), r.priority, SPEED, ACCEL,
                  RADIUS) for r in reqs]


def _stats(samples: list[float]) -> dict[str, float]:
    a = np.array(samples)
    return {"median_ms": float(np.median(a)), "max_ms": float(a.max()), "repeats": len(samples)}


def _replan_after_delay(members: list[Member], zones, params: CoordinationParams, late_one: str,
                        t: float = 3.0, delay: float = 3.0) -> tuple[float, bool, int]:
    """The traffic observed ``t`` in, every aircraft where its plan has it but ``late_one``
    (``delay`` behind, at rest): how long that observation (and the re-plan it triggers) took,
    ms; whether it re-planned; how many aircraft it re-timed."""
    traffic = Traffic(members, zones, params, dt=0.1, replan_tolerance_s=1.5, replan_interval_s=2.0)
    positions, speeds = {}, {}
    for a in traffic.plan.agents:
        s_k, t_k = traffic.plan.knots(a)
        s = float(np.interp(t - (delay if a == late_one else 0.0), t_k, s_k))
        positions[a] = traffic.members[a].route.point_at(s)
        speeds[a] = 0.0 if a == late_one else SPEED
    t0 = time.perf_counter()
    up = traffic.observe(t, positions, speeds, set())
    ms = (time.perf_counter() - t0) * 1e3
    return ms, up.replanned, sum(fp.version == traffic.version for fp in traffic.flight_plans.values())


def _route_and_resolve(graph: TaxiwayGraph, reqs: list[RouteRequest], params: CoordinationParams, mode: str):
    """Routes, junction zones, agents and plan; the ms of routing and of resolving."""
    t0 = time.perf_counter()
    routes = plan_routes(graph, reqs, mode)
    zones = graph.zones(junctions_used(list(routes.values())), RADIUS, params.separation_m(RADIUS, RADIUS))
    agents = _agents(routes, reqs)
    t1 = time.perf_counter()
    plan = coordinate(agents, zones, params)
    t2 = time.perf_counter()
    return zones, agents, plan, (t1 - t0) * 1e3, (t2 - t1) * 1e3


def run(repeats: int = 3) -> dict[str, Any]:
    graph = TaxiwayGraph(grid_layout())
    reqs = requests()
    frozen = freeze_startup_heap()  # as the SOC does once it is started
    params = CoordinationParams(d_safe=D_SAFE)
    route_ms, resolve_ms, total_ms, replan_ms, aware_ms = [], [], [], [], []
    for _ in range(repeats + 1):  # the first: warm-up
        zones, agents, plan, r_ms, c_ms = _route_and_resolve(graph, reqs, params, MODE)
        route_ms.append(r_ms)
        resolve_ms.append(c_ms)
        total_ms.append(r_ms + c_ms)
    for _ in range(repeats + 1):
        *_plan, r_ms, c_ms = _route_and_resolve(graph, reqs, params, AWARE)
        aware_ms.append(r_ms + c_ms)
    members = [Member(a.id, a.route, a.priority, a.speed, a.accel, a.radius) for a in agents]
    late_one = reqs[1].aircraft
    replanned, retimed = 0, []
    for _ in range(repeats + 1):
        ms, done, n = _replan_after_delay(members, zones, params, late_one)
        replan_ms.append(ms)
        replanned += done
        retimed.append(n)
    each = [_replan_after_delay(members, zones, params, r.aircraft) for r in reqs]
    drop = slice(1, None)
    out = {
        "frozen_objects": frozen,
        "layout": {"junctions": len(graph.junctions), "aircraft": len(reqs), "conflicts": len(plan.conflicts),
                   "holds": sum(len(h) for h in plan.holds.values())},
        "route_ms": _stats(route_ms[drop]), "resolve_ms": _stats(resolve_ms[drop]),
        "route_and_resolve_ms": _stats(total_ms[drop]), "aware_ms": _stats(aware_ms[drop]),
        "replan_ms": _stats(replan_ms[drop]),
        "replans_done": f"{replanned}/{repeats + 1}", "retimed": max(retimed),
        "replan_each_ms": _stats([ms for ms, _d, _n in each]),
        "retimed_each": {"median": float(np.median([n for _ms, _d, n in each])),
                         "max": max(n for _ms, _d, n in each)},
        "replans_done_each": f"{sum(d for _ms, d, _n in each)}/{len(each)}",
    }
    out["ok"] = (out["route_and_resolve_ms"]["median_ms"] <= TARGET_RESOLVE_MS
                 and out["replan_ms"]["median_ms"] <= TARGET_REPLAN_MS and replanned == repeats + 1)
    lay = out["layout"]
    lines = [f"machine: {machine()}",
             f"layout: {lay['junctions']} junctions, {lay['aircraft']} aircraft, {lay['conflicts']} conflicts, "
             f"{lay['holds']} holds (median / max of {repeats} repeats; start-up heap frozen: {frozen} objects)"]
    for key, label, target in (("route_ms", f"route ({MODE})", None), ("resolve_ms", "resolve (coordinate)", None),
                               ("route_and_resolve_ms", "route + resolve", TARGET_RESOLVE_MS),
                               ("aware_ms", f"route + resolve ({AWARE})", None),
                               ("replan_ms", "re-plan after one delay", TARGET_REPLAN_MS)):
        v = out[key]
        tgt = f"  (target <= {target:g} ms: {'ok' if v['median_ms'] <= target else 'MISSED'})" if target else ""
        lines.append(f"{label:<34} {v['median_ms']:9.2f} ms / {v['max_ms']:9.2f} ms{tgt}")
    lines.append(f"re-plans that found a plan: {out['replans_done']}, "
                 f"aircraft re-timed: {out['retimed']} of {len(reqs)}")
    e = out["replan_each_ms"]
    lines.append(f"{'re-plan, each one late':<34} {e['median_ms']:9.2f} ms / {e['max_ms']:9.2f} ms  (each aircraft in "
                 f"turn; re-timed {out['retimed_each']['median']:g} median / {out['retimed_each']['max']} max; "
                 f"found a plan {out['replans_done_each']})")
    out["text"] = "\n".join(lines)
    return out
