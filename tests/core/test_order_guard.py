"""The order guard: an unreleased hold is never passed, the reference is re-timed smoothly
(not cut) to stop there and to go on, and the coordinator releases holds by progress."""
import math

import numpy as np
import pytest

from safetaxi.core.order_guard import Coordinator, GuardHold, OrderGuard, project_near
from safetaxi.core.planner import route_through
from safetaxi.core.reference import route_reference, timing_knots

DT = 0.1
ROUTE = route_through([(0, 0), (10, 0)], 0.5, math.pi / 6)


def guard(holds, t_start=0.0):
    ref = route_reference(ROUTE, *timing_knots(ROUTE, 0.5, 0.5, t_start, []), DT)
    return OrderGuard(ROUTE, ref, [GuardHold(k, s, t) for k, (s, t) in enumerate(holds)], 0.5, 0.5, DT)


def run(g, t0, t1, release_at=None):
    """Reference states (t, s, v) from t0 to t1 as the guard hands them out."""
    out = []
    for t in np.arange(t0, t1, DT):
        if release_at is not None and t >= release_at:
            g.release(0)
        s, v, _a = g.update(t).progress(t)
        out.append((t, s, v))
    return np.array(out)


def test_unreleased_hold_is_never_passed_and_the_stop_is_smooth():
    g = guard([(4.0, 8.5)])
    tr = run(g, 0.0, 40.0)
    assert tr[:, 1].max() <= 4.0 + 1e-6  # never past the hold
    assert tr[-1, 1] == pytest.approx(4.0, abs=0.02) and tr[-1, 2] == pytest.approx(0.0, abs=1e-6)
    acc = np.diff(tr[:, 2]) / DT
    assert acc.min() >= -0.5 * 1.1  # the guard's deceleration, not a cut
    assert np.abs(np.diff(tr[:, 1])).max() <= 1.0 * DT + 1e-6  # position continuous (v <= v_max)
    assert g.stops == 1 and g.goes == 0


def test_release_after_the_stop_goes_on_to_the_goal():
    g = guard([(4.0, 8.5)])
    tr = run(g, 0.0, 60.0, release_at=20.0)
    assert tr[-1, 1] == pytest.approx(ROUTE.length, abs=0.02)
    moving_again = tr[(tr[:, 0] > 20.0) & (tr[:, 2] > 0.05)]
    assert moving_again[0, 1] == pytest.approx(4.0, abs=0.05)  # from where it stopped
    assert np.abs(np.diff(tr[:, 2])).max() <= 1.0 * DT + 1e-6  # speed continuous (|a| <= 1)
    assert g.goes == 1


def test_release_in_time_changes_nothing():
    g = guard([(4.0, 8.5)])
    ref0 = g.reference
    run(g, 0.0, 30.0, release_at=6.0)
    assert g.reference is ref0 and g.stops == 0


def test_later_holds_keep_their_planned_times_after_a_late_release():
    g = guard([(3.0, 6.5), (7.0, 40.0)])
    run(g, 0.0, 60.0, release_at=12.0)
    s, v, _ = g.reference.progress(39.9)
    assert s <= 7.0 + 1e-6  # not at the second hold before its planned time


def test_coordinator_releases_by_progress_and_never_backwards():
    routes = {"lead": route_through([(0, 0), (10, 0)], 0.5, math.pi / 6),
              "follow": route_through([(0, -5), (0, 5)], 0.5, math.pi / 6)}
    c = Coordinator(routes, {"follow": [(0, "lead", 4.0, False)]})
    assert c.observe({"lead": (3.9, 0.0)}) == {}
    assert c.observe({"lead": (4.05, 0.0)}) == {"follow": [0]}
    assert c.observe({"lead": (0.0, 0.0)}) == {}  # a jump back does not undo progress
    assert c.progress["lead"] >= 4.0
    assert c.observe({"lead": (math.nan, 0.0)}) == {}


def test_projection_stays_near_the_last_progress_on_a_route_that_comes_back():
    loop = route_through([(0, 0), (4, 0), (4, 1), (0, 1)], 0.5, math.pi / 6)
    s = project_near(loop, np.array([0.5, 0.5]), 0.4)
    assert s < 2.0  # the first leg, not the return leg half a metre away
