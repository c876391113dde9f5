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

import numpy as np

from .route import Route

# scipy (ndimage, sparse, spatial: ~0.25 s to import) is imported where a conflict is computed:
# the companion imports this module through the planner's types but never computes one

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

    @property
    def a_range(self) -> tuple[float, float]:
        return float(self.cells[:, 0].min()), float(self.cells[:, 0].max())

    @property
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


class Sampled:
    """A route sampled every ``step`` (the end included): arc lengths, points, their box, and
    their k-d tree (built when first asked for)."""

    def __init__(self, route: Route, step: float) -> None:
        self.s, self.p = samples(route, step)
        self.lo, self.hi = self.p.min(axis=0), self.p.max(axis=0)

    @cached_property
    def tree(self) -> "cKDTree":  # noqa: F821 (scipy.spatial's)
        from scipy.spatial import cKDTree

        return cKDTree(self.p)


def pair_conflicts(a: str, route_a: Route, b: str, route_b: Route, sep: float,
                   cache: dict[tuple[str, float], Sampled] | None = None) -> list[Conflict]:
    """Every conflict of two routes (empty when they never come within ``sep``). ``cache``: the
    samples of each (aircraft, step) shared by the pairs of one coordination."""
    step = sample_step(sep)

    def sampled(who: str, route: Route) -> Sampled:
        if cache is None:
            return Sampled(route, step)
        if (who, step) not in cache:
            cache[(who, step)] = Sampled(route, step)
        return cache[(who, step)]

    A, B = sampled(a, route_a), sampled(b, route_b)
    sa, pa, sb, pb = A.s, A.p, B.s, B.p
    # a quick reject on the bounding boxes before the trees
    if np.any(A.lo - sep > B.hi) or np.any(B.lo - sep > A.hi):
        return []
    pairs = A.tree.query_ball_tree(B.tree, sep)
    counts = np.fromiter((len(js) for js in pairs), dtype=np.int64, count=len(pairs))
    if not counts.sum():
        return []
    cells = np.column_stack([np.repeat(np.arange(len(pairs)), counts),
                             np.fromiter((j for js in pairs for j in js), dtype=np.int64, count=int(counts.sum()))])
    out = []
    for idx in _components(cells):
        ia, ib = cells[idx, 0], cells[idx, 1]
        d = np.linalg.norm(pa[ia] - pb[ib], axis=1)
        k = int(np.argmin(d))
        where = 0.5 * (pa[ia[k]] + pb[ib[k]])
        out.append(Conflict(a, b, float(sep), np.column_stack([sa[ia], sb[ib]]),
                            (float(where[0]), float(where[1])), _kind(sa[ia], sb[ib], sep)))
    return out


#: a component search on a dense grid (image labelling) when the cells' bounding box has at most
#: this many grid points per cell (or this many in all): far cheaper than a sparse graph for
#: the compact blobs of crossings, the sparse graph stays for long diagonal bands
_DENSE_PER_CELL, _DENSE_MIN = 16, 65536
_EIGHT = np.ones((3, 3), dtype=bool)


def _components(cells: np.ndarray) -> list[np.ndarray]:
    """Connected components of grid cells (8-neighbourhood): for each, the indices of its cells
    in ``cells`` (ascending), the components sorted by their smallest cell."""
    c = np.asarray(cells, dtype=np.int64)
    lo = c.min(axis=0)
    shape = c.max(axis=0) - lo + 1
    if shape[0] * shape[1] <= max(_DENSE_MIN, _DENSE_PER_CELL * len(c)):
        grid = np.zeros(tuple(shape), dtype=bool)
        grid[c[:, 0] - lo[0], c[:, 1] - lo[1]] = True
        from scipy import ndimage

        image, _ = ndimage.label(grid, structure=_EIGHT)
        labels = image[c[:, 0] - lo[0], c[:, 1] - lo[1]]
    else:
        labels = _sparse_labels(c)
    order = np.argsort(labels, kind="stable")
    cuts = np.flatnonzero(np.diff(labels[order])) + 1
    comps = np.split(order, cuts)
    width = int(c[:, 1].max()) + 1
    keys = c[:, 0] * width + c[:, 1]
    return sorted(comps, key=lambda g: int(keys[g].min()))


def _sparse_labels(c: np.ndarray) -> np.ndarray:
    """Component labels of cells by a sparse neighbour graph (the neighbours found by sorted
    cell keys) and scipy's connected_components: for cells spread over a large box (a shared
    segment of two long routes is tens of thousands of cells along a diagonal)."""
    width = int(c[:, 1].max()) + 3
    keys = (c[:, 0] + 1) * width + (c[:, 1] + 1)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    rows, cols = [], []
    for di, dj in ((0, 1), (1, -1), (1, 0), (1, 1)):  # half the 8-neighbourhood: the graph is undirected
        nk = keys + di * width + dj
        pos = np.searchsorted(sorted_keys, nk)
        pos = np.minimum(pos, len(sorted_keys) - 1)
        hit = sorted_keys[pos] == nk
        rows.append(np.nonzero(hit)[0])
        cols.append(order[pos[hit]])
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    r, k = np.concatenate(rows), np.concatenate(cols)
    n = len(c)
    adj = coo_matrix((np.ones(len(r), dtype=np.int8), (r, k)), shape=(n, n))
    return connected_components(adj, directed=False)[1]


def _kind(sa: np.ndarray, sb: np.ndarray, sep: float) -> str:
    """A region longer than a few separations along both routes is a shared segment; its
    direction is the sign of the correlation of the two arc lengths."""
    if np.ptp(sa) < 3.0 * sep or np.ptp(sb) < 3.0 * sep:
        return CROSSING
    c = np.corrcoef(sa, sb)[0, 1] if np.ptp(sa) > 0 and np.ptp(sb) > 0 else 0.0
    return SAME_DIRECTION if c > 0 else OPPOSITE


__all__ = ["Conflict", "CROSSING", "SAME_DIRECTION", "OPPOSITE", "Sampled", "pair_conflicts", "sample_step",
           "samples"]
