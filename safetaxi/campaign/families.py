"""Named families of randomized scenarios, seeded: the cases the paper's one scenario does not
show. Each family is a function ``(seed) -> scenario document`` (the TOML structure of a
scenario file, docs/formats.md), so a generated case can be written out and rerun with
``safetaxi simulate`` exactly.

Every family but ``small_airfield`` is at Night Vapor scale like the paper scenario (L = 0.5 m, radius 0.25 m,
0.5 m/s, d_safe 0.35 m, conflict zones of 1.5 m radius) and uses the project's defaults
otherwise: no tuning per case. Arms of an intersection are straight taxiways from its centre;
an aircraft *enters* on an arm from 4-5.5 m out and *leaves* on another to 3-3.5 m out (goals
stay off the entry points), with starts staggered by up to 3 s and priorities 1-3.

* ``single``: one intersection, 2-6 aircraft, each on its own entry and its own exit arm (12
  arms, 30 degrees apart), 0-2 carts crossing entry arms at 0.1 m/s as in the paper (1-1.6 m
  in front of the aircraft's start);
* ``dense8``: six aircraft at an 8-way intersection, some leaving by an arm another arrives on
  or leaves by, two carts (fewer if no placement keeps their sweeps off the starts and goals);
* ``bidirectional``: 2-4 aircraft at a 4-way intersection where one aircraft arrives on the arm
  another leaves by (the leaver's goal beyond the arriver's start, or both goals on the shared
  arm: then no order is possible and the case must be refused);
* ``chain``: a taxiway through 2-3 intersections 6 m apart, 3-6 aircraft along it and across it;
  on each exit arm the aircraft planned to get there first parks farthest out;
* ``intrail``: 2-5 aircraft queued on one taxiway through an intersection, following each
  other to goals ahead (the farthest for the one in front), with 0-2 aircraft crossing there;
* ``late_priority``: 3-4 aircraft crossing one intersection and a priority-1 aircraft that
  starts late, arriving while they cross;
* ``walkers``: one intersection, 2-4 aircraft, 2-4 carts and walkers of random speed (0.05-0.4
  m/s) and heading crossing the area from random places;
* ``lab_floor``: a scenario on the lab floor layout (``fixtures/airports/lab_floor.geojson``):
  2-4 aircraft, each from a stand or holding position to another (starts and destinations
  apart), routed shortest or conflict-aware, the junctions on the routes as the zones;
* ``small_airfield``: the full-scale airfield of ``fixtures/scenarios/small_airfield.toml`` (its
  layout, aircraft type, controller and planner; the one family not at Night Vapor scale):
  3-6 aircraft, each from one of its ten stands or three runway holding points to another,
  starts staggered by up to 10 s, priorities 1-3, routed shortest or conflict-aware.

Every unplanned body (cart, walker) moves at constant velocity for ever; one whose sweep would
pass over an aircraft's start or goal -- where it stands, and no command of it could keep
clear -- is not generated (``_sweep_clear``).
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from safetaxi.files.toml_write import dumps_toml

SPEED, LENGTH, RADIUS, D_SAFE = 0.5, 0.5, 0.25, 0.35
ZONE_RADIUS = 1.5
GOAL_TOLERANCE = 0.3  # m: the companion's default; an aircraft that had to swerve near its goal stops about this close
CART_RADIUS, WALKER_RADIUS = 0.2, 0.15
CART_TRIES = 20  # placements tried for a family's carts


def _base(name: str, seed: int, max_time: float = 90.0) -> dict[str, Any]:
    return {
        "scenario": {"name": name, "seed": int(seed), "max_time": float(max_time), "goal_tolerance": GOAL_TOLERANCE},
        "controller": {"d_safe": D_SAFE},
        "intersection": [], "aircraft": [], "obstacle": [],
    }


def _aircraft(doc: dict, ident: str, waypoints: list, rng: np.random.Generator, *,
              priority: int | None = None, start_time: float | None = None) -> None:
    doc["aircraft"].append({
        "id": ident, "priority": int(priority if priority is not None else rng.integers(1, 4)),
        "speed": SPEED, "length": LENGTH, "radius": RADIUS,
        "waypoints": [[round(float(x), 3), round(float(y), 3)] for x, y in waypoints],
        "start_time": round(float(start_time if start_time is not None else rng.uniform(0.0, 3.0)), 2),
    })


def _arm(center: tuple[float, float], angle: float, r: float) -> tuple[float, float]:
    return center[0] + r * math.cos(angle), center[1] + r * math.sin(angle)


def _crossing_cart(doc: dict, ident: str, center: tuple[float, float], angle: float, r: float,
                   rng: np.random.Generator, speed: float = 0.1) -> bool:
    """A cart crossing the arm at ``angle`` at distance r from the centre, perpendicular to it,
    starting 0.6-1.0 m to one side (the paper's carts: in the way, then clear). A cart keeps
    going for ever: one whose sweep would pass over an aircraft's start or goal (where it stands
    and nothing it does can keep clear) is not added. Whether it was."""
    side = rng.choice([-1.0, 1.0])
    normal = (-math.sin(angle), math.cos(angle))
    px, py = _arm(center, angle, r)
    off = float(rng.uniform(0.6, 1.0))
    p0 = np.array([px - side * off * normal[0], py - side * off * normal[1]])
    v = np.array([side * speed * normal[0], side * speed * normal[1]])
    if not _sweep_clear(doc, p0, v, CART_RADIUS):
        return False
    doc["obstacle"].append({
        "id": ident, "position": [round(float(p0[0]), 3), round(float(p0[1]), 3)],
        "velocity": [round(float(v[0]), 4), round(float(v[1]), 4)], "radius": CART_RADIUS})
    return True


def _sweep_clear(doc: dict, p0: np.ndarray, v: np.ndarray, radius: float) -> bool:
    """Whether a body from ``p0`` at constant velocity ``v`` for ever keeps clear of every
    aircraft's start and goal (where it stands: nothing it does could keep clear)."""
    speed = float(np.hypot(*v))
    clear = RADIUS + radius + D_SAFE + 0.2
    for a in doc["aircraft"]:
        for q in (a["waypoints"][0], a["waypoints"][-1]):
            d = np.asarray(q, float) - p0
            along = max(float(d @ v) / speed, 0.0) if speed > 0 else 0.0  # the sweep only goes forward
            if float(np.linalg.norm(d - along * v / max(speed, 1e-12))) < clear:
                return False
    return True


def _pairs(rng: np.random.Generator, n_arms: int, n: int, min_apart: int) -> list[tuple[int, int]] | None:
    """n (entry arm, exit arm) pairs on distinct arms, each exit at least ``min_apart`` arms from
    its entry (a turn a taxiing aircraft can make: at most 120 degrees)."""
    for _ in range(200):
        arms = rng.permutation(n_arms)[: 2 * n]
        pairs = [(int(arms[2 * k]), int(arms[2 * k + 1])) for k in range(n)]
        if all(min((a - b) % n_arms, (b - a) % n_arms) >= min_apart for a, b in pairs):
            return pairs
    return None


def _exits(rng: np.random.Generator, entries: list[int], n_arms: int, min_apart: int,
           fixed: dict[int, int] | None = None) -> list[int]:
    """An exit arm per aircraft, at least ``min_apart`` arms from its entry, any arm (also one
    another aircraft arrives on), but never so that two aircraft leave by each other's arrival
    arms, or round a longer circle (a rotation no order of passing can untie): aircraft k may
    leave by the arm of aircraft j only if j comes before k in a random order."""
    fixed = dict(fixed or {})
    rank = {k: r for r, k in enumerate(rng.permutation(len(entries)))}
    for k, x in fixed.items():  # the fixed ones first: their arrival arms' owners rank before them
        owner = entries.index(x)
        rank[owner], rank[k] = min(rank[owner], rank[k]), max(rank[owner], rank[k])
    out = []
    for k, e in enumerate(entries):
        if k in fixed:
            out.append(fixed[k])
            continue
        ok = [x for x in range(n_arms) if min((x - e) % n_arms, (e - x) % n_arms) >= min_apart
              and (x not in entries or rank[entries.index(x)] < rank[k])]
        out.append(int(rng.choice(ok)) if ok else (e + n_arms // 2) % n_arms)
    return out


def _goal_radii(entries: list[tuple[int, float]], exits: list[int]) -> list[float]:
    """Goal radius of each exit: clear of every start on its arm (beyond it, so the one who
    arrives there passes first) and 1.4 m from any other goal on the same arm."""
    out, used = [], {}
    for arm in exits:
        starts = [r for a, r in entries if a == arm]
        base = max(starts) + 1.0 if starts else 2.8
        k = used.get(arm, 0)
        used[arm] = k + 1
        out.append(base + 1.4 * k)
    return out


def _intersection(doc: dict, ident: str, center: tuple[float, float]) -> None:
    doc["intersection"].append({"id": ident, "center": [float(center[0]), float(center[1])], "radius": ZONE_RADIUS})


# ---------------------------------------------------------------------- families
def single(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng([1, seed])
    doc = _base(f"single-{seed}", seed)
    c = (0.0, 0.0)
    _intersection(doc, "X1", c)
    n = int(rng.integers(2, 7))
    step = 2 * math.pi / 12
    pairs = _pairs(rng, 12, n, 2) or _pairs(rng, 12, 2, 2)
    starts = []
    for k, (e, x) in enumerate(pairs):
        starts.append(float(rng.uniform(4.0, 5.5)))
        _aircraft(doc, f"a{k + 1}", [_arm(c, e * step, starts[-1]), c, _arm(c, x * step, rng.uniform(3.0, 3.5))], rng)
    carts = int(rng.integers(0, 3))
    for _ in range(CART_TRIES):
        if len(doc["obstacle"]) >= carts:
            break
        k = int(rng.integers(0, len(pairs)))
        _crossing_cart(doc, f"cart{len(doc['obstacle']) + 1}", c, pairs[k][0] * step, _cart_radius(starts[k], rng), rng)
    return doc


def _cart_radius(start_r: float, rng: np.random.Generator) -> float:
    """Where a cart crosses an entry arm: in front of the aircraft's start, far enough ahead
    that a cart sweeping across the arm does not run into an aircraft still parked at its
    start (no command of it could avoid that), and outside the conflict zone."""
    return float(np.clip(start_r - rng.uniform(1.0, 1.6), 2.4, 3.4))


def dense8(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng([2, seed])
    doc = _base(f"dense8-{seed}", seed, 120.0)
    c = (0.0, 0.0)
    _intersection(doc, "X1", c)
    step = math.pi / 4
    entries = [(int(e), float(rng.uniform(4.2, 5.5))) for e in rng.permutation(8)[:6]]
    # exits at least 90 degrees from the entry; any arm, also one another aircraft arrives
    # on or leaves by
    exits = _exits(rng, [e for e, _r in entries], 8, 2)
    for k, ((e, r_in), x, r_out) in enumerate(zip(entries, exits, _goal_radii(entries, exits))):
        _aircraft(doc, f"a{k + 1}", [_arm(c, e * step, r_in), c, _arm(c, x * step, r_out)], rng)
    for _ in range(CART_TRIES):
        if len(doc["obstacle"]) >= 2:
            break
        e, r_in = entries[int(rng.integers(0, len(entries)))]
        _crossing_cart(doc, f"cart{len(doc['obstacle']) + 1}", c, e * step, _cart_radius(r_in, rng), rng)
    return doc


def bidirectional(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng([3, seed])
    doc = _base(f"bidirectional-{seed}", seed)
    c = (0.0, 0.0)
    _intersection(doc, "X1", c)
    step = math.pi / 2
    n = int(rng.integers(2, 5))
    entries = [(int(e), float(rng.uniform(4.2, 5.2))) for e in rng.permutation(4)[:n]]
    shared = int(rng.integers(1, n))
    exits = _exits(rng, [e for e, _r in entries], 4, 1, fixed={shared: entries[0][0]})  # leaves by aircraft 1's arm
    radii = _goal_radii(entries, exits)
    if rng.random() < 0.25:  # its goal on that arm, in the arriving one's way: no order works
        radii[shared] = float(rng.uniform(2.6, 3.2))
    for k, ((e, r_in), x, r_out) in enumerate(zip(entries, exits, radii)):
        _aircraft(doc, f"a{k + 1}", [_arm(c, e * step, r_in), c, _arm(c, x * step, r_out)], rng)
    return doc


def chain(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng([4, seed])
    m = int(rng.integers(2, 4))
    doc = _base(f"chain-{seed}", seed, 120.0)
    xs = [6.0 * k for k in range(m)]
    for k, x in enumerate(xs):
        _intersection(doc, f"X{k + 1}", (x, 0.0))
    # the crossing taxiways' arms: each is used one way only, either to arrive on or to leave by
    arms = [(j, side) for j in range(m) for side in (-1.0, 1.0)]
    order = rng.permutation(len(arms))
    entry_arms = [arms[k] for k in order[: len(arms) // 2]]
    exit_arms = [arms[k] for k in order[len(arms) // 2:]]
    starts: dict[Any, int] = {}

    def start_on(arm) -> tuple[float, float]:
        k = starts.get(arm, 0)
        starts[arm] = k + 1
        r = 4.2 + 1.3 * k + float(rng.uniform(0.0, 0.3))
        if arm == "W":
            return (-r, 0.0)
        if arm == "E":
            return (xs[-1] + r, 0.0)
        return (xs[arm[0]], arm[1] * r)

    n = int(rng.integers(3, 7))
    legs = []  # (waypoints up to the exit junction, exit arm, start time)
    for k in range(n):
        kind = rng.choice(["cross", "forward", "backward"])
        x = exit_arms[int(rng.integers(0, len(exit_arms)))]
        if kind == "cross":
            e = entry_arms[int(rng.integers(0, len(entry_arms)))]
            wps = [start_on(e), (xs[e[0]], 0.0)] + ([(xs[x[0]], 0.0)] if x[0] != e[0] else [])
        else:
            wps = [start_on("W" if kind == "forward" else "E"), (xs[x[0]], 0.0)]
        legs.append((wps, x, round(float(rng.uniform(0.0, 3.0)), 2)))
    # on each exit arm the first to get there parks farthest out: nobody has to pass a parked one
    def junction_eta(leg) -> float:
        wps, _x, t0 = leg
        return t0 + sum(math.dist(a, b) for a, b in zip(wps, wps[1:])) / SPEED

    radius: dict[int, float] = {}
    for arm in set(x for _w, x, _t in legs):
        users = sorted((k for k, leg in enumerate(legs) if leg[1] == arm), key=lambda k: junction_eta(legs[k]))
        for rank, k in enumerate(users):
            radius[k] = 2.8 + 1.4 * (len(users) - 1 - rank)
    for k, (wps, x, t0) in enumerate(legs):
        _aircraft(doc, f"a{k + 1}", wps + [(xs[x[0]], x[1] * radius[k])], rng, start_time=t0)
    return doc


def intrail(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng([5, seed])
    doc = _base(f"intrail-{seed}", seed, 120.0)
    c = (2.5, 0.0)
    _intersection(doc, "X1", c)
    n = int(rng.integers(2, 6))
    gap = float(rng.uniform(1.2, 1.8))
    first_goal = float(rng.uniform(6.5, 7.5))
    turn = rng.random() < 0.4
    for k in range(n):  # a queue on the taxiway through X1, to goals ahead: the one in front goes farthest
        x0 = -k * gap
        d = first_goal + (n - 1 - k) * 1.4
        if turn:  # left at X1 onto the taxiway to the north-east
            r = d - c[0]
            wps = [(x0, 0.0), c, (c[0] + r * math.cos(math.pi / 4), r * math.sin(math.pi / 4))]
        else:
            wps = [(x0, 0.0), (d, 0.0)]
        _aircraft(doc, f"a{k + 1}", wps, rng, start_time=float(rng.uniform(0.0, 1.0)))
    m = int(rng.integers(0, 3))
    side = rng.choice([-1.0, 1.0])
    t0 = float(rng.uniform(0.0, 6.0))
    for j in range(m):  # crossing traffic through X1, queued too: the front one goes farthest
        _aircraft(doc, f"x{j + 1}", [(c[0], side * (4.5 + 1.4 * j)), c, (c[0], -side * (3.0 + 1.4 * (m - 1 - j)))],
                  rng, start_time=t0 + 0.5 * j)
    return _drop_conflicting_starts(doc)


def late_priority(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng([6, seed])
    doc = _base(f"late_priority-{seed}", seed)
    c = (0.0, 0.0)
    _intersection(doc, "X1", c)
    n = int(rng.integers(3, 5))
    step = 2 * math.pi / 12
    pairs = _pairs(rng, 12, n + 1, 2) or _pairs(rng, 12, 3, 2)
    for k, (e, x) in enumerate(pairs[:-1]):
        _aircraft(doc, f"a{k + 1}", [_arm(c, e * step, rng.uniform(4.0, 5.0)), c, _arm(c, x * step, rng.uniform(3.0, 3.5))],
                  rng, priority=int(rng.integers(2, 4)), start_time=float(rng.uniform(0.0, 1.5)))
    e, x = pairs[-1]
    _aircraft(doc, "vip", [_arm(c, e * step, rng.uniform(4.0, 5.0)), c, _arm(c, x * step, 3.2)], rng,
              priority=1, start_time=float(rng.uniform(4.0, 9.0)))
    return doc


def walkers(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng([7, seed])
    doc = _base(f"walkers-{seed}", seed)
    c = (0.0, 0.0)
    _intersection(doc, "X1", c)
    n = int(rng.integers(2, 5))
    step = 2 * math.pi / 12
    for k, (e, x) in enumerate(_pairs(rng, 12, n, 2) or _pairs(rng, 12, 2, 2)):
        _aircraft(doc, f"a{k + 1}", [_arm(c, e * step, rng.uniform(4.0, 5.5)), c, _arm(c, x * step, rng.uniform(3.0, 3.5))], rng)
    wanted = int(rng.integers(2, 5))
    for _ in range(50 * wanted):  # bodies whose sweep keeps off the starts and goals
        if len(doc["obstacle"]) >= wanted:
            break
        heading = float(rng.uniform(0.0, 2 * math.pi))
        speed = float(rng.uniform(0.05, 0.4))
        p = np.array(_arm(c, float(rng.uniform(0.0, 2 * math.pi)), float(rng.uniform(3.5, 6.0))))
        radius = CART_RADIUS if rng.random() < 0.5 else WALKER_RADIUS
        v = np.array([speed * math.cos(heading), speed * math.sin(heading)])
        if _sweep_clear(doc, p, v, radius):
            doc["obstacle"].append({"id": f"walker{len(doc['obstacle']) + 1}",
                                    "position": [round(float(p[0]), 3), round(float(p[1]), 3)],
                                    "velocity": [round(float(v[0]), 4), round(float(v[1]), 4)], "radius": radius})
    return doc


#: the stands and holding positions of the lab floor layout
LAB_FLOOR_PLACES = ("S1", "S2", "S3", "S4", "HA", "HB", "HL1", "HL2")


def lab_floor(seed: int) -> dict[str, Any]:
    from safetaxi.paths import FIXTURES

    rng = np.random.default_rng([8, seed])
    doc = _base(f"lab_floor-{seed}", seed, 120.0)
    del doc["intersection"]  # the routes' junctions
    doc["scenario"]["layout"] = str(FIXTURES / "airports" / "lab_floor.geojson")
    doc["scenario"]["routing"] = str(rng.choice(["shortest", "conflict_aware"]))
    places = [str(p) for p in rng.permutation(LAB_FLOOR_PLACES)]
    n = int(rng.integers(2, 5))
    for k in range(n):
        doc["aircraft"].append({"id": f"a{k + 1}", "priority": int(rng.integers(1, 4)), "speed": SPEED,
                                "length": LENGTH, "radius": RADIUS, "from": places[k], "to": places[n + k],
                                "start_time": round(float(rng.uniform(0.0, 3.0)), 2)})
    return doc


def small_airfield(seed: int) -> dict[str, Any]:
    from safetaxi.files.toml_schema import read_toml
    from safetaxi.paths import FIXTURES

    fixture = FIXTURES / "scenarios" / "small_airfield.toml"
    base = read_toml(fixture)
    rng = np.random.default_rng([9, seed])
    doc = {key: dict(base[key]) for key in ("scenario", "controller", "planner")}
    # routes of up to ~700 m at 3 m/s, and a plan may hold one for two minutes while another uses
    # the parallel taxiway the other way: the fixture's 240 s is its own case's
    doc["scenario"].update(name=f"small_airfield-{seed}", seed=int(seed), max_time=600.0)
    doc["scenario"]["layout"] = str((fixture.parent / base["scenario"]["layout"]).resolve())
    doc["scenario"]["routing"] = str(rng.choice(["shortest", "conflict_aware"]))
    doc["obstacle"] = []  # (no [[intersection]]: the junctions on the routes become the zones)
    kind = {k: v for k, v in base["aircraft"][0].items() if k not in ("id", "priority", "from", "to", "start_time")}
    places = [str(p) for p in rng.permutation(SMALL_AIRFIELD_PLACES)]
    n = int(rng.integers(3, 7))  # distinct starts and destinations among its 13 places
    doc["aircraft"] = [{"id": f"a{k + 1}", "priority": int(rng.integers(1, 4)), **kind, "from": places[k],
                        "to": places[n + k], "start_time": round(float(rng.uniform(0.0, 10.0)), 2)} for k in range(n)]
    return doc


#: the stands and runway holding points of the small airfield layout
SMALL_AIRFIELD_PLACES = tuple(str(k) for k in range(1, 11)) + ("A1 hold 09", "A5 hold 27", "A3 hold")


def _drop_conflicting_starts(doc: dict) -> dict:
    """Drop aircraft that would start in contact with an earlier one (a generated queue or
    crossing can put two starts too close; the scenario contract refuses those)."""
    kept: list[dict] = []
    for a in doc["aircraft"]:
        p = np.array(a["waypoints"][0], float)
        if all(np.linalg.norm(p - np.array(b["waypoints"][0], float)) > 2 * RADIUS + 0.05 for b in kept):
            kept.append(a)
    doc["aircraft"] = kept
    return doc


FAMILIES: dict[str, Callable[[int], dict[str, Any]]] = {
    "single": single, "dense8": dense8, "bidirectional": bidirectional, "chain": chain,
    "intrail": intrail, "late_priority": late_priority, "walkers": walkers, "lab_floor": lab_floor,
    "small_airfield": small_airfield,
}

SEPARATIONS = ("geometry", "delta_t_safe")  # the planner's [planner] separation modes


def document(family: str, seed: int, separation: str | None = None) -> dict[str, Any]:
    """A case's scenario document; ``separation`` (one of :data:`SEPARATIONS`) replaces the
    project default, to compare the planner's modes on the same cases."""
    doc = FAMILIES[family](seed)
    if separation is not None:
        if separation not in SEPARATIONS:
            raise ValueError(f"separation {separation!r}: choose from {', '.join(SEPARATIONS)}")
        doc.setdefault("planner", {})["separation"] = separation
    return doc


def scenario_text(family: str, seed: int, separation: str | None = None) -> str:
    """The case's scenario as a scenario file (rerun it with ``safetaxi simulate``)."""
    return dumps_toml(document(family, seed, separation), header=f"safetaxi campaign: family {family!r}, seed {seed}")


__all__ = ["FAMILIES", "SEPARATIONS", "document", "scenario_text", *FAMILIES]
