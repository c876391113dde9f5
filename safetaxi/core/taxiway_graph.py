"""The taxiway graph of an airfield: where aircraft may taxi, in which direction, and where
their routes meet.

Nodes are the points where taxiways (``aeroway=taxiway|taxilane``, and the lead-in lines of
stands mapped as a way) share a vertex, their ends, and the holding and parking positions (each
snapped onto the nearest taxiway centreline; a stand with a lead-in line: that line's last
point); edges are the centreline pieces between them, one per direction allowed (``oneway``),
so a route to or from such a stand runs along its lead-in line. A node
with three or more neighbours is a **junction**; each junction becomes a conflict zone
(:meth:`TaxiwayGraph.zones`). Runways are not taxied on: a taxiway may end on one (that is
not a dangling end), but no route runs along one.

The checks an airfield must pass before it is used (:func:`layout_problems`): two taxiways
cross only at a shared vertex (as OpenStreetMap requires of ways that meet), no taxiway
crosses itself, every taxiway end meets another taxiway, a runway, a stand or a holding
position (else it is a dangling end), every holding and parking position lies on a taxiway
(within its half-width) and has a name of its own; a lead-in line starts on a taxiway (a
shared vertex) and its stop end (the stand) meets no other line. Frame ENU, metres, radians.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator

import networkx as nx
import numpy as np
import shapely

from .airfield import ROUTE_KINDS, STAND, Airfield, Spot, Way
from .coordination import Intersection

SNAP_M = 1e-3  # vertices closer than this are one node (OpenStreetMap ways meet at a shared node)


@dataclass(frozen=True)
class LayoutProblem:
    feature: int | None  # index of the feature in the file, None: the layout as a whole
    problem: str


class LayoutError(ValueError):
    def __init__(self, problems: list[LayoutProblem]) -> None:
        super().__init__("; ".join(p.problem for p in problems))
        self.problems = problems


def _key(p: np.ndarray | tuple[float, float]) -> tuple[int, int]:
    return (int(round(p[0] / SNAP_M)), int(round(p[1] / SNAP_M)))


def _fmt(p) -> str:
    return f"({p[0]:.2f}, {p[1]:.2f})"


def _name(w: Way) -> str:
    if w.kind == STAND:
        return f"the lead-in line of stand {w.ref!r}"
    return f"{w.kind} {w.ref!r}" if w.ref else f"an unnamed {w.kind}"


@dataclass
class _Snap:
    way: int  # index into the taxi ways
    seg: int  # segment of that way
    t: float  # 0..1 along it
    point: np.ndarray
    dist: float


def _project(p: np.ndarray, pts: np.ndarray) -> tuple[int, float, np.ndarray, float]:
    """The closest point of polyline ``pts`` to ``p``: (segment, t, point, distance)."""
    a, b = pts[:-1], pts[1:]
    d = b - a
    ll = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    q = a + t[:, None] * d
    dist = np.linalg.norm(q - p, axis=1)
    k = int(np.argmin(dist))
    return k, float(t[k]), q[k], float(dist[k])


def _snap_spots(af: Airfield, taxi: list[Way], arrays: list[np.ndarray]) -> tuple[dict[int, _Snap], list[LayoutProblem]]:
    snaps: dict[int, _Snap] = {}
    problems = []
    lead_in = {w.feature: k for k, w in enumerate(taxi) if w.kind == STAND}
    for i, s in enumerate(af.spots):
        p = np.asarray(s.position, dtype=float)
        if s.feature in lead_in:  # a stand mapped as a way: the stop end of its own line
            k = lead_in[s.feature]
            snaps[i] = _Snap(k, len(arrays[k]) - 2, 1.0, arrays[k][-1], 0.0)
            continue
        best: _Snap | None = None
        for w, pts in enumerate(arrays):
            seg, t, q, dist = _project(p, pts)
            if best is None or dist < best.dist:
                best = _Snap(w, seg, t, q, dist)
        if best is None:
            problems.append(LayoutProblem(s.feature, f"{s.kind} {s.ref!r}: there is no taxiway to stand on"))
            continue
        half = taxi[best.way].width / 2.0
        if best.dist > half + SNAP_M:
            problems.append(LayoutProblem(s.feature, (
                f"{s.kind} {s.ref!r} at {_fmt(p)} is {best.dist:.2f} m from the nearest taxiway centreline "
                f"({_name(taxi[best.way])}), more than its half-width {half:.2f} m: put it on the taxiway")))
            continue
        snaps[i] = best
    return snaps, problems


def _geometry_problems(taxi: list[Way]) -> Iterator[LayoutProblem]:
    lines = [shapely.LineString(w.points) for w in taxi]
    for w, line in zip(taxi, lines):
        if not line.is_simple:
            yield LayoutProblem(w.feature, f"{_name(w)} crosses itself (a self-intersecting line)")
    tree = shapely.STRtree(lines)
    left, right = tree.query(lines, predicate="intersects")
    vertex_sets = [{_key(p) for p in w.points} for w in taxi]
    for i, j in zip(left.tolist(), right.tolist()):
        if i >= j:
            continue
        inter = lines[i].intersection(lines[j])
        for g in getattr(inter, "geoms", [inter]):
            if g.is_empty:
                continue
            if g.geom_type != "Point":
                yield LayoutProblem(taxi[j].feature, f"{_name(taxi[j])} runs along {_name(taxi[i])} (overlapping "
                                                     "centrelines): join them into one taxiway")
                break
            k = _key((g.x, g.y))
            if k not in vertex_sets[i] or k not in vertex_sets[j]:
                yield LayoutProblem(taxi[j].feature, (
                    f"{_name(taxi[j])} crosses {_name(taxi[i])} at {_fmt((g.x, g.y))} without a shared vertex "
                    "(ways that meet must share a node)"))
                break


class TaxiwayGraph:
    """The directed taxiway graph of a checked airfield (:func:`layout_problems` empty;
    :class:`LayoutError` otherwise). ``graph`` (networkx DiGraph): node attribute ``pos``
    (ENU, m); edge attributes ``points`` ((K, 2) ENU, from u to v), ``length`` (m), ``ref``,
    ``width`` (m), ``seg`` (the physical piece: both directions of one piece share it)."""

    def __init__(self, airfield: Airfield) -> None:
        self.airfield = airfield
        problems = self._build(airfield)
        if problems:
            raise LayoutError(problems)

    # ------------------------------------------------------------------ construction
    def _build(self, af: Airfield) -> list[LayoutProblem]:
        taxi = [w for w in af.ways if w.kind in ROUTE_KINDS]
        runways = [w for w in af.ways if w.kind not in ROUTE_KINDS]
        if not taxi:
            return [LayoutProblem(None, "the layout has no taxiway or taxilane (aeroway=taxiway|taxilane)")]
        problems = list(_geometry_problems(taxi))
        seen: dict[str, Spot] = {}
        for s in af.spots:
            if not s.ref:
                problems.append(LayoutProblem(s.feature, f"{s.kind} without a name: give it a ref"))
            elif s.ref in seen:
                problems.append(LayoutProblem(s.feature, f"{s.kind} {s.ref!r}: the name is already that of another "
                                                         f"{seen[s.ref].kind}"))
            seen.setdefault(s.ref, s)
        arrays = [np.asarray(w.points, dtype=float) for w in taxi]
        snaps, snap_problems = _snap_spots(af, taxi, arrays)
        problems += snap_problems
        if problems:
            return problems
        # every way's vertices, with the snapped spots inserted
        verts: list[list[tuple[float, float]]] = []
        for w, pts in enumerate(arrays):
            extra = sorted(((sn.seg, sn.t, tuple(sn.point)) for sn in snaps.values() if sn.way == w))
            out: list[tuple[float, float]] = []
            for k in range(len(pts)):
                out.append((float(pts[k][0]), float(pts[k][1])))
                for seg, _t, q in extra:
                    if seg == k and _key(q) != _key(out[-1]) and _key(q) != _key(pts[min(k + 1, len(pts) - 1)]):
                        out.append((float(q[0]), float(q[1])))
            verts.append(out)
        count: dict[tuple[int, int], int] = {}
        for out in verts:
            for k in {_key(p) for p in out}:
                count[k] = count.get(k, 0) + 1
        spot_keys = {_key(sn.point): i for i, sn in snaps.items()}
        problems += self._stop_ends(taxi, count)
        self.graph = g = nx.DiGraph()
        self._node_of: dict[tuple[int, int], int] = {}
        self.spot_node: dict[str, int] = {}
        self._seg_way: list[int] = []

        def node(p: tuple[float, float]) -> int:
            k = _key(p)
            if k not in self._node_of:
                self._node_of[k] = len(self._node_of)
                g.add_node(self._node_of[k], pos=p)
            return self._node_of[k]

        for w, out in enumerate(verts):
            cuts = [k for k, p in enumerate(out) if k in (0, len(out) - 1) or count[_key(p)] > 1 or _key(p) in spot_keys]
            for a, b in zip(cuts[:-1], cuts[1:]):
                self._add_piece(taxi[w], np.asarray(out[a:b + 1]), node)
        for k, i in spot_keys.items():
            self.spot_node[af.spots[i].ref] = self._node_of[k]
        self.pos = {n: np.asarray(d["pos"]) for n, d in g.nodes(data=True)}
        problems += self._dangling(taxi, runways, set(spot_keys))
        self.junctions = [n for n in g.nodes if len(self.neighbours(n)) >= 3]
        self.junction_name = self._junction_names()
        return problems

    def _add_piece(self, way: Way, pts: np.ndarray, node) -> None:
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > SNAP_M])
        pts = pts[keep]
        if len(pts) < 2:
            return
        u, v = node(tuple(pts[0])), node(tuple(pts[-1]))
        if u == v or self.graph.has_edge(u, v) or self.graph.has_edge(v, u):
            # a loop or a second piece between the same two nodes: split it at its middle vertex
            # (or point) so that each edge is one piece
            mid = len(pts) // 2
            if len(pts) == 2:
                pts = np.array([pts[0], 0.5 * (pts[0] + pts[1]), pts[1]])
                mid = 1
            self._add_piece(way, pts[:mid + 1], node)
            self._add_piece(way, pts[mid:], node)
            return
        seg = len(self._seg_way)
        self._seg_way.append(way.feature)
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        attrs = {"ref": way.ref, "width": way.width, "seg": seg, "length": length, "kind": way.kind}
        if way.oneway >= 0:
            self.graph.add_edge(u, v, points=pts, **attrs)
        if way.oneway <= 0:
            self.graph.add_edge(v, u, points=pts[::-1].copy(), **attrs)

    @staticmethod
    def _stop_ends(taxi: list[Way], count: dict[tuple[int, int], int]) -> Iterator[LayoutProblem]:
        """A lead-in line's stop end is the stand: no other line may meet it there (a line drawn
        the wrong way round, from the stand to the taxiway, ends on the taxiway)."""
        for w in taxi:
            if w.kind == STAND and count[_key(w.points[-1])] > 1:
                yield LayoutProblem(w.feature, (
                    f"{_name(w)} ends at {_fmt(w.points[-1])} on another line; its last position is the stand "
                    "(where the nose wheel stops): draw the way from the taxiway to the stand"))

    def _dangling(self, taxi: list[Way], runways: list[Way], spot_keys: set) -> Iterator[LayoutProblem]:
        rw = [shapely.LineString(w.points).buffer(w.width / 2.0) for w in runways]
        for w in taxi:
            for end in (w.points[0], w.points[-1]):
                n = self._node_of[_key(end)]
                if len(self.neighbours(n)) > 1 or _key(end) in spot_keys or w.points[0] == w.points[-1]:
                    continue
                if w.kind == STAND:  # a lead-in starts on a taxiway, never on a runway
                    yield LayoutProblem(w.feature, (
                        f"{_name(w)} starts at {_fmt(end)} on no taxiway: a parking_position way runs from a "
                        "taxiway (sharing a vertex with it) to where the nose wheel stops"))
                    continue
                if any(r.intersects(shapely.Point(end)) for r in rw):
                    continue
                yield LayoutProblem(w.feature, (
                    f"{_name(w)} has a dangling end at {_fmt(end)}: it meets no other taxiway, runway, stand or "
                    "holding position"))

    def _junction_names(self) -> dict[int, str]:
        names: dict[int, str] = {}
        used: dict[str, int] = {}
        for n in sorted(self.junctions):
            refs = sorted({d["ref"] or "?" for _, _, d in self._incident(n)})
            base = "/".join(refs)
            if len(base) > 40:  # a name stays short enough to show (and to be an identifier)
                base = f"junction {n}"
            used[base] = used.get(base, 0) + 1
            names[n] = base if used[base] == 1 else f"{base}#{used[base]}"
        return names

    # ------------------------------------------------------------------ queries
    def neighbours(self, n: int) -> set[int]:
        return set(self.graph.successors(n)) | set(self.graph.predecessors(n))

    def _incident(self, n: int) -> Iterator[tuple[int, int, dict]]:
        seen = set()
        for u, v, d in list(self.graph.out_edges(n, data=True)) + list(self.graph.in_edges(n, data=True)):
            if d["seg"] not in seen:
                seen.add(d["seg"])
                yield u, v, d

    def node_at(self, p: tuple[float, float]) -> int | None:
        return self._node_of.get(_key(p))

    def edges(self) -> Iterator[tuple[int, int, dict]]:
        """Each physical piece once (its first direction)."""
        seen = set()
        for u, v, d in self.graph.edges(data=True):
            if d["seg"] not in seen:
                seen.add(d["seg"])
                yield u, v, d

    def zone_radius(self, n: int, aircraft_radius: float, separation: float) -> float:
        """The conflict zone of junction ``n``: the widest taxiway's half-width plus the aircraft's
        radius (an aircraft anywhere on the width is inside), and at least as far out as two
        aircraft, one on each of the two closest arms, are still within ``separation`` of each
        other (sep / (2 sin(theta / 2)) for arms theta apart); never beyond the shortest arm."""
        headings, widths, lengths = [], [], []
        for u, v, d in self._incident(n):
            pts = d["points"] if u == n else d["points"][::-1]
            dv = pts[1] - pts[0]
            headings.append(math.atan2(dv[1], dv[0]))
            widths.append(d["width"])
            lengths.append(d["length"])
        r = max(widths) / 2.0 + aircraft_radius
        h = sorted(headings)
        gaps = [(h[(k + 1) % len(h)] - h[k]) % (2 * math.pi) or 2 * math.pi for k in range(len(h))]
        theta = max(min(gaps), 1e-3)
        r = max(r, separation / (2.0 * math.sin(min(theta, math.pi) / 2.0)))
        return min(r, 0.9 * min(lengths))

    def zones(self, nodes: list[int], aircraft_radius: float, separation: float) -> list[Intersection]:
        """The conflict zones of the given junctions (:class:`Intersection`, named after
        the taxiways that meet there, e.g. ``"A/B"``)."""
        return [Intersection(self.junction_name[n], tuple(float(c) for c in self.pos[n]),
                             self.zone_radius(n, aircraft_radius, separation))
                for n in nodes if n in self.junction_name]


def layout_problems(airfield: Airfield) -> list[LayoutProblem]:
    """Everything wrong with an airfield (empty: a graph can be built)."""
    try:
        TaxiwayGraph(airfield)
    except LayoutError as exc:
        return exc.problems
    return []


__all__ = ["TaxiwayGraph", "LayoutProblem", "LayoutError", "layout_problems", "SNAP_M"]
