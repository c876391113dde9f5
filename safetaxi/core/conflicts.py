"""Where two routes conflict: the regions of their coordination space (s_a, s_b) in which the
two aircraft would be closer than their separation.

Two aircraft on fixed routes a and b are at arc lengths (s_a, s_b). They conflict wherever
||p_a(s_a) - p_b(s_b)|| < sep, with the separation

    sep = max(r_a, r_b) + d_safe + margin,

i.e. the D-CBF radius one of them keeps from the other (``r_j + d_safe``, the larger of the
two) plus a tracking margin, so that two aircraft outside each other's conflict region never
even constrain each other's D-CBF. Both routes are sampled every ``step`` metres; the pairs of
samples closer than ``sep`` are the *cells*; their connected components (8-neighbourhood on
the sample grid) are the conflicts. Each :class:`Conflict` is one such component: a crossing
(two routes through one point: a compact blob), a shared segment used in the same direction
(a band along the diagonal: in-trail), or one used in opposite directions (a band along the
anti-diagonal: head-on), or a route passing close to another's start or goal.

What is done with them (who goes first, where the other one waits) is
:mod:`safetaxi.core.coordination`; here is only the geometry.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np

from .route import Route

# scipy (spatial, sparse: ~0.25 s to import) is imported where conflicts are computed: the
# companion imports this module through the planner's types but never computes one

#: kinds of conflict, by the shape of the region
CROSSING, SAME_DIRECTION, OPPOSITE = "crossing", "same_direction", "opposite"


@dataclass(frozen=True)
class Conflict:
    """One connected region of the coordination space of aircraft ``a`` and ``b``."""

    a: str
    b: str
    sep: float  # m, the separation used
    cells: np.ndarray  # (K, 2): arc lengths (s_a, s_b) of sample pairs closer than sep, m
    where: tuple[float, float]  # ENU point of the closest pair (for reports), m
    kind: str

    @cached_property  # asked for at every step of the resolution; the cells never change
    def a_range(self) -> tuple[float, float]:
        return float(self.cells[:, 0].min()), float(self.cells[:, 0].max())

    @cached_property
    def b_range(self) -> tuple[float, float]:
        return float(self.cells[:, 1].min()), float(self.cells[:, 1].max())

    def range_of(self, who: str) -> tuple[float, float]:
        return self.a_range if who == self.a else self.b_range

    def other(self, who: str) -> str:
        return self.b if who == self.a else self.a

    def axis(self, who: str) -> int:
        return 0 if who == self.a else 1


def sample_step(sep: float) -> float:
    """The sampling step for a separation: fine enough that no conflict is missed between
    samples (at most a quarter of the separation), no finer than 2 cm; 10 cm at the lab's
    separations (up to 2 m), a twentieth of the separation beyond (full-size aircraft, tens of
    metres apart: the cells of a conflict grow with (length / step) x (separation / step))."""
    return max(0.02, min(max(0.1, sep / 20.0), sep / 4.0))


def samples(route: Route, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Arc lengths every ``step`` (the end included) and the points there."""
    n = max(2, int(math.ceil(route.length / step)) + 1)
    s = np.linspace(0.0, route.length, n)
    return s, route.points_at(s)


def pair_conflicts(a: str, route_a: Route, b: str, route_b: Route, sep: float) -> list[Conflict]:
    """Every conflict of two routes (empty when they never come within ``sep``)."""
    return route_conflicts([(a, route_a), (b, route_b)], np.full((2, 2), float(sep)))


def route_conflicts(routes: Sequence[tuple[str, Route]], sep: np.ndarray) -> list[Conflict]:
    """Every conflict of every pair of routes (id, route), pair (i, j) at separation
    ``sep[i, j]`` (symmetric): the pairs in the order given (i < j), each pair's conflicts by
    their smallest cell. The pairs of one separation are found together: all their routes'
    samples in one k-d tree, one query for every pair closer than the separation."""
    n = len(routes)
    iu, ju = np.triu_indices(n, 1)
    found: dict[tuple[int, int], list[Conflict]] = {}
    for value in np.unique(sep[iu, ju]):
        sel = sep[iu, ju] == value
        found.update(_conflicts_at(routes, iu[sel], ju[sel], float(value)))
    return [c for key in sorted(found) for c in found[key]]


def _conflicts_at(routes: Sequence[tuple[str, Route]], first: np.ndarray, second: np.ndarray,
                  sep: float) -> dict[tuple[int, int], list[Conflict]]:
    """The conflicts of the route pairs (first[k], second[k]) at one separation, by pair."""
    n = len(routes)
    step = sample_step(sep)
    wanted = np.zeros((n, n), dtype=bool)
    wanted[first, second] = True
    members = np.unique(np.concatenate([first, second]))
    s_parts, p_parts, owner_parts = [], [], []
    for k in members.tolist():
        s, p = samples(routes[k][1], step)
        s_parts.append(s)
        p_parts.append(p)
        owner_parts.append(np.full(len(s), k))
    s_all, p_all, owner = np.concatenate(s_parts), np.concatenate(p_parts), np.concatenate(owner_parts)
    start = np.zeros(n, dtype=np.int64)
    start[members] = np.cumsum([0] + [len(x) for x in s_parts[:-1]])
    from scipy.spatial import cKDTree

    close = cKDTree(p_all).query_pairs(sep, output_type="ndarray")
    if not len(close):
        return {}
    # each pair of samples as (the route first in order, the other), kept if that pair of routes is wanted
    swap = owner[close[:, 0]] > owner[close[:, 1]]
    ga = np.where(swap, close[:, 1], close[:, 0])
    gb = np.where(swap, close[:, 0], close[:, 1])
    oa, ob = owner[ga], owner[gb]
    keep = (oa != ob) & wanted[oa, ob]
    if not keep.any():
        return {}
    la, lb = ga - start[oa], gb - start[ob]
    # by pair, then as one pair's (s_a, s_b) grid is read: one key (unique per pair of samples),
    # sorted, and the samples read back from it
    width_a, width_b = int(la.max()) + 1, int(lb.max()) + 1
    key = np.sort((((oa * n + ob) * width_a + la) * width_b + lb)[keep])
    pair, rest = np.divmod(key, width_a * width_b)
    la, lb = np.divmod(rest, width_b)
    ga, gb = start[pair // n] + la, start[pair % n] + lb
    # one grid of cells for all pairs, the pairs' rows far enough apart never to be neighbours
    rank = np.cumsum(np.r_[0, pair[1:] != pair[:-1]])  # (pair is sorted) its index among the pairs
    labels = _labels(rank * (width_a + 2) + la, lb)
    # the components numbered in the order of their first (smallest) cell, each one's cells in order
    _, first, comp = np.unique(labels, return_index=True, return_inverse=True)
    renumber = np.empty(len(first), dtype=np.int64)
    renumber[np.argsort(first)] = np.arange(len(first))
    comp = renumber[comp]
    order = np.argsort(comp, kind="stable")
    ga, gb, pair, comp = ga[order], gb[order], pair[order], comp[order]
    starts = np.flatnonzero(np.r_[True, comp[1:] != comp[:-1]])
    ends = np.r_[starts[1:], len(comp)]
    x, y = np.ascontiguousarray(p_all[:, 0]), np.ascontiguousarray(p_all[:, 1])
    dx, dy = x[ga] - x[gb], y[ga] - y[gb]
    dist = np.sqrt(dx * dx + dy * dy)  # np.linalg.norm's sum, without its strided reduce
    # each component's closest pair: the first of its cells at its least distance
    at_least = np.flatnonzero(dist == np.minimum.reduceat(dist, starts)[comp])
    closest = at_least[np.searchsorted(at_least, starts)]
    where = (0.5 * (p_all[ga[closest]] + p_all[gb[closest]])).tolist()
    cells = np.column_stack([s_all[ga], s_all[gb]])
    # a region short along either route is a crossing (_kind), told for all at once
    sa, sb = cells[:, 0], cells[:, 1]
    short = ((np.maximum.reduceat(sa, starts) - np.minimum.reduceat(sa, starts) < 3.0 * sep)
             | (np.maximum.reduceat(sb, starts) - np.minimum.reduceat(sb, starts) < 3.0 * sep)).tolist()
    out: dict[tuple[int, int], list[Conflict]] = {}
    for k, (i0, i1) in enumerate(zip(starts.tolist(), ends.tolist())):
        i, j = divmod(int(pair[i0]), n)
        part = cells[i0:i1]
        kind = CROSSING if short[k] else _kind(part[:, 0], part[:, 1], sep)
        out.setdefault((i, j), []).append(Conflict(routes[i][0], routes[j][0], sep, part, tuple(where[k]), kind))
    return out


def _labels(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Component labels of grid cells (8-neighbourhood), the cells sorted by (row, col). The
    cells of a row come in runs of consecutive columns (a route's sample is close to a stretch
    of the other's), so the graph is one of runs, far smaller than one of cells: two runs in
    neighbouring rows are joined when their columns overlap or touch; scipy labels it."""
    new_run = np.ones(len(rows), dtype=bool)
    new_run[1:] = (rows[1:] != rows[:-1]) | (cols[1:] != cols[:-1] + 1)
    run_of = np.cumsum(new_run) - 1
    first = np.flatnonzero(new_run)
    last = np.append(first[1:] - 1, len(rows) - 1)
    r, c0, c1 = rows[first], cols[first], cols[last]
    width = int(cols.max()) + 3  # columns + 1 and its neighbours stay inside a row's key range
    start_key, end_key = r * width + c0 + 1, r * width + c1 + 1
    # the runs of the row above each run whose columns reach [c0 - 1, c1 + 1]: a contiguous
    # range of the runs (sorted, disjoint within a row)
    lo = np.searchsorted(end_key, (r - 1) * width + c0, side="left")
    hi = np.searchsorted(start_key, (r - 1) * width + c1 + 2, side="right")
    count = np.maximum(hi - lo, 0)
    u = np.repeat(np.arange(len(r)), count)
    v = np.repeat(lo, count) + (np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count))
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = len(r)
    adj = coo_matrix((np.ones(len(u), dtype=np.int8), (u, v)), shape=(m, m))
    return connected_components(adj, directed=False)[1][run_of]


def _kind(sa: np.ndarray, sb: np.ndarray, sep: float) -> str:
    """A region longer than a few separations along both routes is a shared segment; its
    direction is the sign of the correlation of the two arc lengths (of their covariance)."""
    if np.ptp(sa) < 3.0 * sep or np.ptp(sb) < 3.0 * sep:
        return CROSSING
    return SAME_DIRECTION if float(np.dot(sa - sa.mean(), sb - sb.mean())) > 0 else OPPOSITE


__all__ = ["Conflict", "CROSSING", "SAME_DIRECTION", "OPPOSITE", "pair_conflicts", "route_conflicts", "sample_step",
           "samples"]
