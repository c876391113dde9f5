"""Route geometry: zone crossings against a dense sampling, rounded corners."""
import numpy as np

from safetaxi.core.route import Route


def _inside_runs(route: Route, center: np.ndarray, radius: float, step: float = 1e-3):
    s = np.arange(0.0, route.length, step)
    inside = np.linalg.norm(route.points_on(s) - center, axis=1) < radius
    return s, inside


def test_zone_crossing_is_the_first_entry_and_exit_of_the_disc():
    """(s_in, s_out) is where a dense walk along the route first enters the disc and then first
    leaves it again, for routes with rounded corners crossing, grazing, starting inside and
    ending inside a zone; None when the walk never enters."""
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(60):
        pts = np.cumsum(rng.uniform(-3.0, 3.0, (5, 2)), axis=0)
        route = Route(pts).rounded(0.8)
        center = pts[rng.integers(0, 5)] + rng.uniform(-1.0, 1.0, 2)
        radius = float(rng.uniform(0.3, 2.0))
        got = route.zone_crossing(center, radius)
        s, inside = _inside_runs(route, center, radius)
        if not inside.any():
            assert got is None or got[1] - got[0] < 2e-3  # at most a touch between samples
            continue
        assert got is not None
        first_in = s[np.argmax(inside)]
        after = ~inside & (s > first_in)
        first_out = s[np.argmax(after)] if after.any() else route.length
        assert abs(got[0] - first_in) <= 2e-3 and abs(got[1] - first_out) <= 2e-3
        checked += 1
    assert checked > 20


def test_rounded_corners_are_arcs_without_repeated_points():
    route = Route(np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 4.0], [1.0, 4.0], [1.0, 4.5]]))
    r = route.rounded(1.2)
    gaps = np.linalg.norm(np.diff(r.points, axis=0), axis=1)
    assert gaps.min() > 1e-6 and gaps.max() <= 5.0 + 1e-9
    # the first corner's arc: points at radius 1.2 about (3.8, 1.2), from the tangent point (3.8, 0)
    arc = r.points[(r.points[:, 0] >= 3.8 - 1e-9) & (r.points[:, 1] <= 1.2 + 1e-9) & (r.points[:, 0] <= 5.0)]
    np.testing.assert_allclose(np.linalg.norm(arc - [3.8, 1.2], axis=1), 1.2, atol=1e-9)
    assert len(arc) >= 3


def test_eta_of_one_arc_length_is_the_arrays_value():
    """One arc length (plain float arithmetic) gives bit for bit the value of an array of them,
    from rest and from a speed, before and after the aircraft reaches its operating speed."""
    from safetaxi.core.route import eta

    rng = np.random.default_rng(11)
    s = np.r_[rng.uniform(-0.5, 40.0, 400), 0.0, 0.25, 3.0]
    for speed, accel, t0, v0 in ((0.5, 0.5, 0.0, 0.0), (0.5, 0.5, 3.0, 0.3), (8.0, 1.2, 12.5, 9.0), (2.0, 0.4, -1.0, -0.2)):
        many = eta(s, speed, accel, t0, v0)
        one = np.array([eta(float(x), speed, accel, t0, v0) for x in s])
        np.testing.assert_array_equal(one, many)
        assert isinstance(eta(1.0, speed, accel, t0, v0), np.float64)
