"""A scenario on an airport layout: each aircraft's ``from`` / ``to`` -> its waypoints, and the
junctions on the routes -> the scenario's conflict zones.

``[scenario] layout`` names a GeoJSON layout (``safetaxi.files.airport_geojson``; a relative
path is relative to the scenario file), ``[scenario] routing`` the mode
(:mod:`safetaxi.core.taxi_routing`). An ``[[aircraft]]`` then gives ``from`` (a stand or holding
position's name, or ``[east, north]`` on a taxiway) and ``to`` (a name) instead of
``waypoints``; the route found becomes its waypoints, and the layout's holding positions on it
its ``holding_positions`` (where the planner may make it wait). Without ``[[intersection]]``
tables the junctions the routes pass become the intersections, each sized by
:meth:`~safetaxi.core.taxiway_graph.TaxiwayGraph.zone_radius` for the largest aircraft.
The document is expanded here, before the scenario schema reads it, so that every check of a
scenario file applies to the routes found as to routes written by hand.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Mapping

from safetaxi.core.airfield import Airfield
from safetaxi.constants import ROUTING_MODES
from safetaxi.core.coordination import CoordinationParams

from .toml_schema import FormatError, identifier


def _number(v: Any, default: float) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else default


def _place(source: str, key: str, v: Any) -> str | tuple[float, float]:
    if isinstance(v, str):
        return identifier(source, key, v)
    if (isinstance(v, list) and len(v) == 2
            and all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)):
        return (float(v[0]), float(v[1]))
    raise FormatError(source, key, f"must be a stand or holding position's name, or [east, north] (m), got {v!r:.60}")


def expand_layout(data: Mapping[str, Any], source: str, base: Path
                  ) -> tuple[Mapping[str, Any], Airfield | None, tuple]:
    """The scenario document with the routes found (unchanged without a layout), the airfield
    and the :class:`~safetaxi.core.taxi_routing.TaxiRoute` of each routed aircraft."""
    table = data.get("scenario")
    layout = table.get("layout") if isinstance(table, dict) else None
    aircraft = data.get("aircraft")
    aircraft = aircraft if isinstance(aircraft, list) else []
    if layout is None:
        for i, a in enumerate(aircraft):
            for k in ("from", "to"):
                if isinstance(a, dict) and k in a:
                    raise FormatError(source, f"aircraft[{i}].{k}", "needs [scenario] layout (an airport layout "
                                                                    "file to find the route on)")
        return data, None, ()
    from safetaxi.core.taxi_routing import NoRoute, RouteRequest, plan_routes, junctions_used
    from safetaxi.core.taxiway_graph import TaxiwayGraph

    from .airport_geojson import load_layout

    if not isinstance(layout, str) or not layout.strip():
        raise FormatError(source, "scenario.layout", f"must be the path of a GeoJSON layout file, got {layout!r:.60}")
    mode = table.get("routing", "shortest")
    if mode not in ROUTING_MODES:
        raise FormatError(source, "scenario.routing", f"must be one of {', '.join(ROUTING_MODES)}, got {mode!r:.40}")
    path = Path(layout) if Path(layout).is_absolute() else base / layout
    airfield = load_layout(path).airfield
    graph = TaxiwayGraph(airfield)
    doc = copy.deepcopy(dict(data))
    requests, routed = [], []
    goals: dict[str, str] = {}
    for i, a in enumerate(doc.get("aircraft") if isinstance(doc.get("aircraft"), list) else []):
        if not isinstance(a, dict) or ("from" not in a and "to" not in a):
            continue
        key = f"aircraft[{i}]"
        for k in ("waypoints", "holding_positions"):
            if k in a:
                raise FormatError(source, f"{key}.{k}", f"give either {k} or from / to, not both (the route found "
                                                        "has its own)")
        for k in ("from", "to"):
            if k not in a:
                raise FormatError(source, f"{key}.{k}", "missing: an aircraft on a layout needs from and to")
        start, goal = _place(source, key + ".from", a.pop("from")), _place(source, key + ".to", a.pop("to"))
        if not isinstance(goal, str):
            raise FormatError(source, key + ".to", "must be a stand or holding position's name")
        ident = a.get("id") if isinstance(a.get("id"), str) else key
        if goal in goals:  # an arrived aircraft stays where it stopped: one place, one aircraft
            raise FormatError(source, key + ".to", f"{goal!r} is already {goals[goal]}'s destination: two aircraft "
                                                   "cannot stop at one place")
        goals[goal] = ident
        prio = a.get("priority") if isinstance(a.get("priority"), int) else 1
        requests.append(RouteRequest(ident, start, goal, prio))
        routed.append((i, a))
    try:
        routes = plan_routes(graph, requests, mode)
    except NoRoute as exc:
        k = next((n for n, r in enumerate(requests) if str(exc).startswith(f"{r.aircraft}:")), 0)
        raise FormatError(source, f"aircraft[{routed[k][0]}].to" if routed else "aircraft", str(exc)) from None
    for req, (i, a) in zip(requests, routed):
        r = routes[req.aircraft]
        span = 2.0 * _number(a.get("radius"), 0.0)
        for u, v in zip(r.nodes[:-1], r.nodes[1:]):
            e = graph.graph.edges[u, v]
            if e["width"] < span:
                raise FormatError(source, f"aircraft[{i}].radius", (
                    f"{req.aircraft} ({span:g} m across) does not fit on taxiway {e['ref']!r} of its route "
                    f"({e['width']:g} m wide in ENU)"))
        a["waypoints"] = [list(p) for p in r.points]
        if r.holding_positions:
            a["holding_positions"] = [list(p) for p in r.holding_points()]
    if "intersection" not in doc and routes:
        radius = max(_number(a.get("radius"), 0.0) for _, a in routed)
        ctl = doc.get("controller") if isinstance(doc.get("controller"), dict) else {}
        pln = doc.get("planner") if isinstance(doc.get("planner"), dict) else {}
        d_safe = _number(ctl.get("d_safe"), CoordinationParams.d_safe)
        sep = radius + d_safe + _number(pln.get("margin_m"), CoordinationParams.margin_m)
        zones = graph.zones(junctions_used(list(routes.values())), radius, sep)
        doc["intersection"] = [{"id": z.id, "center": list(z.center), "radius": z.radius} for z in zones]
    return doc, airfield, tuple(routes[r.aircraft] for r in requests)


__all__ = ["expand_layout"]
