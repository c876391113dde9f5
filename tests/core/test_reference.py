"""Conflict-aware references: slots as boundary conditions, rest at the ends, no reversing."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from safetaxi.core.planner import plan_intersections, route_of, safetaxi_references
from safetaxi.core.reference import time_on
from safetaxi.core.route import Route, eta
from safetaxi.files.scenario_file import load_scenario

from .test_scenario import PAPER


def test_references_meet_the_resolved_slots():
    sc = load_scenario(PAPER)
    plans = plan_intersections(sc)
    refs = safetaxi_references(sc, plans)
    plan = plans[0]
    center = np.array(plan.intersection.center)
    for k, ident in enumerate(plan.aircraft):
        ref = refs[ident]
        x = ref.states
        dist = np.linalg.norm(x[:, :2] - center, axis=1)
        t_entry = ref.t0 + ref.dt * int(np.argmax(dist <= plan.intersection.radius + 1e-9))
        assert abs(t_entry - plan.resolution.t_in[k]) <= 2 * ref.dt  # enters at its resolved slot
        assert abs(x[0, 3]) < 1e-9 and abs(x[-1, 3]) < 1e-9  # at rest at both ends
        spec = next(s for s in sc.aircraft if s.id == ident)
        route = route_of(spec, sc.controller.phi_max)
        s = np.array([route.project(p) for p in x[:, :2]])
        assert np.all(np.diff(s) >= -1e-6)  # never backwards along the route
        assert x[:, 3].max() <= sc.controller.v_max
        np.testing.assert_allclose(x[-1, :2], spec.waypoints[-1], atol=1e-6)


def test_rounded_route_keeps_ends_and_turn_radius():
    r = Route(np.array([[-4.0, 0.0], [0.0, 0.0], [2.0, 2.0]]))
    rr = r.rounded(1.3)
    np.testing.assert_allclose(rr.points[[0, -1]], r.points[[0, -1]])
    assert rr.length < r.length  # the corner is cut by an arc
    assert np.min(np.linalg.norm(rr.points - [0.0, 0.0], axis=1)) > 0.05  # no longer through the sharp corner


def test_eta_is_continuous_and_monotone():
    s = np.linspace(0, 5, 501)
    t = eta(s, 0.5, 0.5)
    assert np.all(np.diff(t) > 0)
    assert abs(eta(0.25, 0.5, 0.5) - 1.0) < 1e-12  # end of the ramp: v / a


def test_long_knot_intervals_are_cut_evenly_and_timed_by_the_law():
    """Where delays stretch the timing, every knot interval is at most KNOT_MAX_DT long, the
    intervals the law alone left too long are cut into equal parts, and every knot is timed by
    the law itself (its times are pointwise: a knot added later is timed as one there first)."""
    from safetaxi.core.reference import KNOT_MAX_DT, ZoneTiming, _law, timing_knots

    route = Route(np.array([[0.0, 0.0], [12.0, 0.0], [12.0, 9.0]]))
    zones = [ZoneTiming(4.0, 5.0, 6.5, 1.0), ZoneTiming(13.0, 14.0, 3.2, 5.0), ZoneTiming(18.0, 18.5, 0.4, 14.0)]
    s, t = timing_knots(route, 0.5, 0.5, 2.0, zones, 0.3)
    assert np.all(np.diff(s) > 0) and s[0] == 0.0 and s[-1] == route.length
    assert np.diff(t).max() <= KNOT_MAX_DT + 1e-9
    assert np.diff(t).max() > 0.5 * KNOT_MAX_DT  # the case does stretch intervals
    np.testing.assert_array_equal(t, _law(s, route.length, 0.5, 0.5, 2.0, zones, 0.3))
    for z in zones:  # the zones' own knots are kept
        assert np.min(np.abs(s - z.s_in)) == 0.0
    # the knots the cutting added (neither the law's every 0.5 m nor a zone's) split the interval
    # of the others they lie in into equal steps along s
    own = {x for z in zones for x in (z.s_in, z.s_out, z.ramp_from)}
    base = np.array([x for x in s if abs(x / 0.5 - round(x / 0.5)) < 1e-9 or x in own or x == route.length])
    added = np.setdiff1d(s, base)
    assert len(added) >= 3
    for k in np.unique(np.searchsorted(base, added)):
        cut = np.concatenate([[base[k - 1]], added[(added > base[k - 1]) & (added < base[k])], [base[k]]])
        np.testing.assert_allclose(np.diff(cut), np.diff(cut)[0], rtol=0, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from([0.0, 0.5, 1.0, 1.25, 2.0, 3.5, 7.0]), min_size=1, max_size=9),
       st.lists(st.floats(-50.0, 50.0), min_size=9, max_size=9), st.floats(-1.0, 8.0))
def test_time_on_is_numpys_interpolation_to_the_bit(s_k, t_k, s):
    """Repeated knots (a stop: s stays while t grows), the ends, a knot itself, and beyond."""
    xs = np.sort(np.array(s_k))
    ys = np.array(t_k[:len(xs)])
    for x in (s, *xs.tolist()):
        assert time_on(xs.tolist(), ys.tolist(), x) == float(np.interp(x, xs, ys))


def test_a_reference_through_knots_that_make_minimum_snap_ring_stays_monotone_and_bounded():
    """Knots an order guard's re-timing made (in-trail, a hold 1.5 cm ahead of an aircraft at
    0.46 m/s, then slow): the minimum-snap curve through them runs backwards and leaps (a
    reference speed of 6.8 m/s for a 0.5 m/s aircraft, found in a campaign). The reference
    never goes back, meets every knot no earlier than its time, keeps its speed within the
    bound, and starts at the aircraft's speed."""
    from safetaxi.core.reference import RING_SPEED, route_reference

    s_k = np.array([0.0, 0.015, 0.215, 0.514, 0.714, 0.864, 1.014, 1.114, 1.214, 1.314, 1.414, 1.514, 1.713,
                    1.813, 1.913, 2.013, 2.213, 2.5, 3.0, 3.5])
    t_k = np.array([0.0, 0.069, 1.0, 1.616, 2.026, 3.27, 4.513, 5.94, 7.366, 8.832, 10.09, 11.348, 12.7, 12.912,
                    13.124, 13.336, 13.934, 14.5, 15.5, 17.0])
    v0 = 0.458
    route = Route(np.array([[0.0, 0.0], [4.0, 0.0]]))
    ref = route_reference(route, s_k, t_k, 0.1, v0=v0)
    s, v = ref.s, ref.states[:, 3]
    assert np.all(np.diff(s) >= 0.0)
    t = ref.t0 + 0.1 * np.arange(len(s))
    nxt = np.clip(np.searchsorted(t_k, t - 1e-9), 0, len(s_k) - 1)
    assert np.all(s <= s_k[nxt] + 1e-9)  # never ahead of a knot before its time
    fastest = max(v0, float(np.max(np.diff(s_k) / np.diff(t_k))))
    assert v.max() <= 3.0 * fastest and v.max() < 1.0, v.max()  # (min-snap: 6.8 m/s)
    assert abs(v[0] - min(v0, 3.0 * s_k[1] / t_k[1])) < 1e-9
    assert np.allclose(np.interp(t_k, t, s), s_k, atol=0.02)  # through the knots (to a sample's step)
    # knots minimum snap takes well are left to it
    smooth = route_reference(route, np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.0, 2.5, 4.5, 7.0]), 0.1)
    assert smooth.states[:, 3].max() <= RING_SPEED * 0.5
