"""Are two versions' plans the same? ``write OUT [SEEDS]`` stores every plan the checkout on
``sys.path`` makes (run it with PYTHONPATH set to the checkout); ``compare A B`` lists what
differs between two stored sets (in the cases both hold).

The plans: the fixture scenarios (fixtures/scenarios/*.toml), the campaign families (SEEDS seeds
each, default 35, the first 5 also with the delta_t_safe separation) and ``safetaxi bench
layout``'s traffic, each planned once and then re-planned twice after one aircraft's delay (3 s
late at t = 3 s and 6 s, for two or three of its aircraft in turn). For each plan: the
conflicts (cells), leaders, forced leaders, holds, delays, passing orders, the agents (start
time, speed, route), the timing knots and every flight plan (reference states, holds with their
planned times). ``compare`` reports any difference of structure (counts, ids, orders, refusals)
and the largest absolute difference of the numbers in each part.
"""
from __future__ import annotations

import glob
import pickle
import sys
from collections import defaultdict

import numpy as np


def _record(traffic) -> dict:
    p = traffic.plan
    return {
        "leaders": list(p.leaders), "forced": list(p.forced),
        "conflicts": [(c.a, c.b, c.sep, c.kind, c.where, c.cells.copy()) for c in p.conflicts],
        "holds": {a: [(h.aircraft, h.s, h.leader, h.gate, h.conflict, h.where, h.trail) for h in hs]
                  for a, hs in p.holds.items()},
        "delays": {a: [(z.s_in, z.s_out, z.delay, z.ramp_from) for z in zs] for a, zs in p.delays.items()},
        "passing": dict(p.passing_order), "offsets": dict(traffic.offsets),
        "agents": {a: (ag.start_time, ag.v0, ag.route.points.copy()) for a, ag in p.agents.items()},
        "knots": {a: tuple(np.array(x) for x in p.knots(a)) for a in p.agents},
        "fps": {a: (fp.s0, fp.reference.t0, fp.reference.states.copy(), fp.reference.s.copy(),
                    [(h.index, h.s, h.t_plan, h.leader, h.gate, h.where, h.trail) for h in fp.holds])
                for a, fp in traffic.flight_plans.items()},
    }


def _exercise(members, intersections, params, dt: float, late_ids, delay: float = 3.0) -> list:
    from safetaxi.core.coordination import Unresolvable
    from safetaxi.core.traffic import Traffic

    def traffic():
        return Traffic(members, intersections, params, dt=dt, replan_tolerance_s=1.5, replan_interval_s=2.0)

    try:
        out: list = [_record(traffic())]
    except Unresolvable as exc:
        return [("refused", str(exc))]
    for late in late_ids:
        tr = traffic()
        for t in (delay, 2 * delay):
            positions, speeds = {}, {}
            for a in tr.plan.agents:
                s_k, t_k = tr.plan.knots(a)
                s = float(np.interp(t - (delay if a == late else 0.0), t_k, s_k))
                positions[a] = tr.members[a].route.point_at(tr.offsets[a] + s)
                speeds[a] = 0.0 if a == late else float(tr.members[a].speed)
            up = tr.observe(t, positions, speeds, set())
            out.append(("replan", late, t, up.replanned, _record(tr)))
    return out


def _scenario(sc) -> list:
    from safetaxi.core.planner import coordination_params, intersections_of, members_of

    members = members_of(sc)
    ids = [m.id for m in members]
    return _exercise(members, intersections_of(sc), coordination_params(sc), sc.dt,
                     [ids[0], ids[len(ids) // 2]] if len(ids) > 1 else ids)


def _bench() -> list:
    from safetaxi.bench import layout as bl
    from safetaxi.core.coordination import CoordinationParams
    from safetaxi.core.taxi_routing import junctions_used, plan_routes
    from safetaxi.core.taxiway_graph import TaxiwayGraph
    from safetaxi.core.traffic import Member

    graph, reqs = TaxiwayGraph(bl.grid_layout()), bl.requests()
    params = CoordinationParams(d_safe=bl.D_SAFE)
    routes = plan_routes(graph, reqs, bl.MODE)
    zones = graph.zones(junctions_used(list(routes.values())), bl.RADIUS, params.separation_m(bl.RADIUS, bl.RADIUS))
    members = [Member(a.id, a.route, a.priority, a.speed, a.accel, a.radius) for a in bl._agents(routes, reqs)]
    return _exercise(members, zones, params, 0.1, ["a2", "a17", "a40"])


def write(path: str, seeds: int = 35) -> None:
    from safetaxi.campaign.families import FAMILIES
    from safetaxi.campaign.run import scenario_of
    from safetaxi.files.scenario_file import load_scenario

    out = {f: _scenario(load_scenario(f)) for f in sorted(glob.glob("fixtures/scenarios/*.toml"))}
    for family in FAMILIES:
        for seed in range(seeds):
            for separation in (None, "delta_t_safe") if seed < 5 else (None,):
                out[f"{family}-{seed}-{separation}"] = _scenario(scenario_of(family, seed, separation))
    out["bench layout"] = _bench()
    with open(path, "wb") as fh:
        pickle.dump(out, fh)
    records = sum(len(v) for v in out.values())
    print(f"{len(out)} cases, {records} plans and re-plans -> {path}")


def compare(path_a: str, path_b: str) -> int:
    with open(path_a, "rb") as fa, open(path_b, "rb") as fb:
        a, b = pickle.load(fa), pickle.load(fb)
    worst: dict[str, float] = defaultdict(float)
    structure: list = []

    def walk(x, y, where: tuple, part: str) -> None:
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x, float), np.asarray(y, float)
            if x.shape != y.shape:
                structure.append((where, x.shape, y.shape))
            elif x.size:
                worst[part] = max(worst[part], float(np.max(np.abs(x - y))))
        elif isinstance(x, dict) and isinstance(y, dict):
            if list(x) != list(y):
                structure.append((where, "keys"))
                return
            for k in x:
                walk(x[k], y[k], where + (k,), k if isinstance(k, str) and part == "" and k in _PARTS else part)
        elif isinstance(x, (list, tuple)) and isinstance(y, (list, tuple)):
            if len(x) != len(y):
                structure.append((where, len(x), len(y)))
                return
            for k, (u, v) in enumerate(zip(x, y)):
                walk(u, v, where + (k,), part)
        elif isinstance(x, float) and isinstance(y, float):
            worst[part or "other"] = max(worst[part or "other"], abs(x - y))
        elif x != y:
            structure.append((where, x, y))

    both = [k for k in a if k in b]  # a case only one set has (a new family, a new fixture) is listed
    for k in both:
        walk(a[k], b[k], (k,), "")
    for name, only in (("A", [k for k in a if k not in b]), ("B", [k for k in b if k not in a])):
        if only:
            print(f"only in {name}: {len(only)} cases ({', '.join(map(str, only[:5]))}{', ...' if len(only) > 5 else ''})")
    print(f"{len(both)} cases in both, {sum(len(a[k]) for k in both)} plans and re-plans; "
          f"differences of structure: {len(structure)}")
    for s in structure[:20]:
        print("  ", s)
    print("largest absolute difference:", ", ".join(f"{k} {v:.1e}" for k, v in sorted(worst.items())))
    return 1 if structure else 0


_PARTS = ("leaders", "forced", "conflicts", "holds", "delays", "passing", "offsets", "agents", "knots", "fps")

if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "write":
        write(sys.argv[2], *(int(x) for x in sys.argv[3:4]))
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        sys.exit(compare(sys.argv[2], sys.argv[3]))
    else:
        sys.exit(__doc__)
