"""Routes on the taxiway graph: from a stand (or where an aircraft stands) to a runway holding
point or a stand, as waypoints and the conflict zones on the way.

Two modes:

* ``shortest``: each aircraft its shortest path (Dijkstra over the edge lengths), one-way
  pieces only in their direction;
* ``conflict_aware``: the aircraft are routed one after the other (priority 1 first, then as
  given), each on the shortest path under costs raised by the routes already chosen: a piece
  already used in the opposite direction costs ``HEAD_ON_FACTOR`` times its length more (a
  head-on use is one direction at a time: it serializes both aircraft over its whole length),
  one used in the same direction ``TRAIL_FACTOR`` times more, and entering a junction costs
  ``JUNCTION_LOAD_M`` metres more per route already through it (balancing junction load).

Whatever the mode, the coordination (:mod:`safetaxi.core.coordination`) then orders the
aircraft at every place their routes still meet. Frame ENU, metres.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import networkx as nx
import numpy as np

from safetaxi.constants import ROUTING_MODES

from .airfield import HOLDING
from .taxiway_graph import TaxiwayGraph

HEAD_ON_FACTOR = 2.0
TRAIL_FACTOR = 0.25
JUNCTION_LOAD_M = 10.0  # full-scale metres; multiplied by the layout's scale


class NoRoute(ValueError):
    """No way from the start to the destination (one-way pieces, a disconnected part)."""


@dataclass(frozen=True)
class RouteRequest:
    aircraft: str
    start: str | tuple[float, float]  # a stand or holding position's name, or where the aircraft stands (ENU, m)
    goal: str  # a holding position's or a stand's name
    priority: int = 1


@dataclass(frozen=True)
class TaxiRoute:
    aircraft: str
    nodes: tuple[int, ...]  # graph nodes passed, in order
    taxiways: tuple[str, ...]  # the names of the pieces taken, consecutive repeats merged
    points: tuple[tuple[float, float], ...]  # the waypoints, ENU, m
    junctions: tuple[int, ...]  # junction nodes passed
    holding_positions: tuple[tuple[str, float], ...]  # (name, arc length along the route, m) of each passed or reached
    length: float  # m

    def holding_points(self) -> list[tuple[float, float]]:
        """Where those holding positions are (ENU m): the route's points at their arc lengths."""
        pts = np.asarray(self.points, float)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        return [(float(np.interp(s, cum, pts[:, 0])), float(np.interp(s, cum, pts[:, 1])))
                for _name, s in self.holding_positions]


def _path_points(g: TaxiwayGraph, nodes: list[int], head: np.ndarray | None) -> np.ndarray:
    parts = [] if head is None else [head]
    for u, v in zip(nodes[:-1], nodes[1:]):
        parts.append(g.graph.edges[u, v]["points"])
    pts = np.concatenate(parts) if parts else np.array([g.pos[nodes[0]]])
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
    return pts[keep]


def _start_options(g: TaxiwayGraph, p: tuple[float, float]) -> list[tuple[int, np.ndarray, float]]:
    """Where an aircraft at ``p`` (off the nodes) can join the graph: (node, the points from p to it,
    their length), along the closest piece in each direction it allows."""
    q = np.asarray(p, dtype=float)
    best = None
    for u, v, d in g.edges():
        pts = d["points"]
        a, b = pts[:-1], pts[1:]
        dd = b - a
        ll = np.einsum("ij,ij->i", dd, dd)
        t = np.clip(np.einsum("ij,ij->i", q - a, dd) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
        foot = a + t[:, None] * dd
        dist = np.linalg.norm(foot - q, axis=1)
        k = int(np.argmin(dist))
        if best is None or dist[k] < best[0]:
            best = (float(dist[k]), u, v, k, foot[k])
    assert best is not None
    dist, u, v, k, foot = best
    width = g.graph.edges[u, v]["width"]
    if dist > width / 2.0 + 1e-3:
        raise NoRoute(f"({p[0]:.2f}, {p[1]:.2f}) is {dist:.2f} m off the nearest taxiway centreline, more than its "
                      f"half-width {width / 2.0:.2f} m")
    pts = g.graph.edges[u, v]["points"]
    out = []
    for a, b, head in ((u, v, np.vstack([q, foot, pts[k + 1:]])), (v, u, np.vstack([q, foot, pts[:k + 1][::-1]]))):
        if g.graph.has_edge(a, b):
            head = head[np.concatenate([[True], np.linalg.norm(np.diff(head, axis=0), axis=1) > 1e-6])]
            out.append((b, head, float(np.linalg.norm(np.diff(head, axis=0), axis=1).sum())))
    return out


def find_route(g: TaxiwayGraph, req: RouteRequest, weight=None) -> TaxiRoute:
    """The cheapest route of one request (``weight(u, v, data)``: an edge's cost, default its length)."""
    w = weight or (lambda u, v, d: d["length"])
    goal = g.spot_node.get(req.goal)
    if goal is None:
        raise NoRoute(f"{req.aircraft}: no stand or holding position named {req.goal!r}")
    if isinstance(req.start, str):
        start = g.spot_node.get(req.start)
        if start is None:
            raise NoRoute(f"{req.aircraft}: no stand or holding position named {req.start!r}")
        options = [(start, None, 0.0)]
    else:
        n = g.node_at(req.start)
        options = [(n, None, 0.0)] if n is not None else _start_options(g, req.start)
    best = None
    for node, head, cost0 in options:
        try:
            cost, path = nx.single_source_dijkstra(g.graph, node, goal, weight=w)
        except nx.NetworkXNoPath:
            continue
        if best is None or cost + cost0 < best[0]:
            best = (cost + cost0, path, head)
    if best is None:
        raise NoRoute(f"{req.aircraft}: no route from {req.start!r} to {req.goal!r} (one-way taxiways, or not connected)")
    _, path, head = best
    pts = _path_points(g, path, head)
    if len(pts) < 2:
        raise NoRoute(f"{req.aircraft}: {req.start!r} is {req.goal!r}: nowhere to taxi")
    return _taxi_route(g, req.aircraft, path, pts)


def _taxi_route(g: TaxiwayGraph, aircraft: str, path: list[int], pts: np.ndarray) -> TaxiRoute:
    refs: list[str] = []
    for u, v in zip(path[:-1], path[1:]):
        r = g.graph.edges[u, v]["ref"]
        if r and (not refs or refs[-1] != r):
            refs.append(r)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    holds = []
    on_path = set(path)
    for s in g.airfield.spots:
        if s.kind == HOLDING and g.spot_node.get(s.ref) in on_path:
            k = int(np.argmin(np.linalg.norm(pts - np.asarray(g.pos[g.spot_node[s.ref]]), axis=1)))
            holds.append((s.ref, float(cum[k])))
    holds.sort(key=lambda h: h[1])
    junctions = tuple(n for n in path if n in g.junction_name)
    return TaxiRoute(aircraft, tuple(path), tuple(refs), tuple((float(x), float(y)) for x, y in pts), junctions,
                     tuple(holds), float(cum[-1]))


def plan_routes(g: TaxiwayGraph, requests: Sequence[RouteRequest], mode: str = "shortest") -> dict[str, TaxiRoute]:
    """Every request's route (module text); :class:`NoRoute` naming the first that has none."""
    if mode not in ROUTING_MODES:
        raise ValueError(f"routing mode must be one of {', '.join(ROUTING_MODES)}, got {mode!r}")
    if mode == "shortest":
        return {r.aircraft: find_route(g, r) for r in requests}
    used: dict[tuple[int, int], int] = {}  # (seg, direction) -> routes using it
    load: dict[int, int] = {}  # junction -> routes through it
    junction_m = JUNCTION_LOAD_M * g.airfield.scale
    junctions = g.junction_name

    def cost(u: int, v: int, d: dict) -> float:
        seg = d["seg"]
        forward = 1 if u < v else -1
        c = d["length"] * (1.0 + HEAD_ON_FACTOR * used.get((seg, -forward), 0) + TRAIL_FACTOR * used.get((seg, forward), 0))
        if v in junctions:
            c += junction_m * load.get(v, 0)
        return c

    out: dict[str, TaxiRoute] = {}
    order = sorted(range(len(requests)), key=lambda k: (requests[k].priority, k))
    for k in order:
        r = find_route(g, requests[k], cost)
        out[r.aircraft] = r
        for u, v in zip(r.nodes[:-1], r.nodes[1:]):
            key = (g.graph.edges[u, v]["seg"], 1 if u < v else -1)
            used[key] = used.get(key, 0) + 1
        for n in set(r.junctions):
            load[n] = load.get(n, 0) + 1
    return {r.aircraft: out[r.aircraft] for r in requests}


def junctions_used(routes: Sequence[TaxiRoute]) -> list[int]:
    """The junctions on any of the routes, once each, in node order."""
    return sorted({n for r in routes for n in r.junctions})


__all__ = ["RouteRequest", "TaxiRoute", "NoRoute", "find_route", "plan_routes", "junctions_used"]
