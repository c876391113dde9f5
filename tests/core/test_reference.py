"""Conflict-aware references: slots as boundary conditions, rest at the ends, no reversing."""
import numpy as np

from safetaxi.core.planner import plan_intersections, route_of, safetaxi_references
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
