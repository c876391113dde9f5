"""Conflict regions of many routes at once, against a brute-force labelling of each pair's
sample grid."""
import math

import numpy as np
import pytest
from scipy import ndimage

from safetaxi.core.conflicts import pair_conflicts, route_conflicts, sample_step, samples
from safetaxi.core.planner import route_through
from safetaxi.core.route import Route

PHI = math.pi / 6


def brute_force(route_a: Route, route_b: Route, sep: float) -> list[np.ndarray]:
    """Each component's (s_a, s_b) cells, row by row: every pair of samples compared, the grid labelled densely."""
    step = sample_step(sep)
    (sa, pa), (sb, pb) = samples(route_a, step), samples(route_b, step)
    close = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2) <= sep
    labels, n = ndimage.label(close, structure=np.ones((3, 3), dtype=bool))
    comps = []
    for k in range(1, n + 1):
        i, j = np.nonzero(labels == k)
        comps.append(np.column_stack([sa[i], sb[j]]))
    return sorted(comps, key=lambda c: (c[0, 0], c[0, 1]))


ROUTES = [
    [(-4, 0), (4, 0)],
    [(0, -4), (0, 4)],
    [(-6, 0.2), (2, 0.2)],
    [(3, 0.3), (-3, 0.3)],
    [(-6, 6), (0, -3), (6, 6)],  # a V through the others: two crossings with the first route
    [(8, -8), (9, -9)],  # far from every other
]


def test_many_routes_at_once_are_each_pair_on_its_own():
    routes = [(f"r{k}", route_through(p, 0.5, PHI)) for k, p in enumerate(ROUTES)]
    radius = np.array([0.25, 0.25, 0.4, 0.25, 0.4, 0.25])
    sep = np.maximum.outer(radius, radius) + 0.6  # two separations among the pairs
    found = route_conflicts(routes, sep)
    expected = []
    for i, (a, ra) in enumerate(routes):
        for j in range(i + 1, len(routes)):
            b, rb = routes[j]
            for cells in brute_force(ra, rb, float(sep[i, j])):
                expected.append((a, b, float(sep[i, j]), cells))
    assert len(found) == len(expected) > 6
    for c, (a, b, s, cells) in zip(found, expected):
        assert (c.a, c.b, c.sep) == (a, b, s)
        np.testing.assert_array_equal(c.cells, cells)
    assert any(c.a == "r0" and c.b == "r4" for c in found)
    assert sum(1 for c in found if (c.a, c.b) == ("r0", "r4")) == 2
    assert not any("r5" in (c.a, c.b) for c in found)


def test_pair_conflicts_is_the_pair_alone():
    a, b = route_through(ROUTES[0], 0.5, PHI), route_through(ROUTES[4], 0.5, PHI)
    (one, two) = pair_conflicts("a", a, "b", b, 0.85)
    for c, cells in zip((one, two), brute_force(a, b, 0.85)):
        np.testing.assert_array_equal(c.cells, cells)
        assert c.a_range == (cells[:, 0].min(), cells[:, 0].max())
    assert one.a_range[1] < two.a_range[0]


@pytest.mark.parametrize("s", [[-1.0, 0.0, 0.3, 2.0, 2.5, 7.9, 100.0]])
def test_points_on_is_point_at_for_many(s):
    route = route_through([(0, 0), (3, 0), (3, 4), (-1, 5)], 0.5, PHI)
    many = route.points_on(np.array(s))
    for k, x in enumerate(s):
        np.testing.assert_array_equal(many[k], route.point_at(x))


def test_zone_crossing_far_from_the_route_is_none():
    route = Route(np.array([(0.0, 0.0), (4.0, 0.0)]))
    assert route.zone_crossing(np.array([2.0, 3.0]), 1.0) is None
    assert route.zone_crossing(np.array([2.0, 0.9]), 1.0) is not None
