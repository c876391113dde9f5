"""D-CBF MPC: plans respect the bounds and the D-CBF constraints; safe behaviour when the solver is not."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safetaxi.core.controller import MpcController
from safetaxi.core.model import DCBF_FIRST_STEP, barrier, dcbf, predict_constant_velocity, rollout
from safetaxi.core.mpc import DcbfMpc, MpcParams, Status

P = MpcParams()
N = P.horizon
L = 0.5


def straight_ref(v=0.5, x0=0.0):
    k = np.arange(N + 1)
    return np.column_stack([x0 + v * P.dt * k, np.zeros(N + 1), np.zeros(N + 1), np.full(N + 1, v)])


def check_plan(x0, plan, obstacles, radii):
    assert np.all(np.abs(plan[:, 0]) <= P.phi_max + 1e-9)
    assert np.all(np.abs(plan[:, 1]) <= P.beta_max + 1e-9)
    xs = rollout(np.asarray(x0, float), plan, P.dt, L)
    assert np.all(xs[1:, 3] >= P.v_min - 1e-6) and np.all(xs[1:, 3] <= P.v_max + 1e-6)
    if len(radii):
        h = barrier(xs[None, :, :2], obstacles, 0.0) - ((np.asarray(radii) + P.d_safe) ** 2)[:, None]
        assert np.all(dcbf(h, P.gamma) >= -1e-6)
    return xs


@st.composite
def problems(draw):
    m = draw(st.integers(0, 5))
    x0 = np.array([0.0, draw(st.floats(-0.2, 0.2)), draw(st.floats(-0.3, 0.3)), draw(st.floats(0.0, 0.8))])
    obs, radii = [], []
    for _ in range(m):
        pos = np.array([draw(st.floats(1.2, 4.0)), draw(st.floats(-1.5, 1.5))])
        vel = np.array([draw(st.floats(-0.15, 0.15)), draw(st.floats(-0.15, 0.15))])
        obs.append(predict_constant_velocity(pos, vel, N, P.dt))
        radii.append(draw(st.floats(0.1, 0.25)))
    return x0, np.array(obs).reshape(-1, N + 1, 2), np.array(radii)


@settings(max_examples=60, deadline=None)
@given(problems())
def test_plans_respect_bounds_and_dcbf(problem):
    x0, obs, radii = problem
    solver = DcbfMpc(P, L, capacity=8)
    res = solver.solve(x0, straight_ref(), np.zeros(2), obs, radii)
    if res.ok:
        xs = check_plan(x0, res.u, obs, radii)
        np.testing.assert_allclose(xs, res.x, atol=1e-9)  # the reported prediction is the model's rollout
    else:
        assert res.status in (Status.INFEASIBLE, Status.MAX_ITER)


def test_dcbf_constraint_is_active_when_an_obstacle_blocks():
    obs = predict_constant_velocity(np.array([1.6, 0.0]), np.zeros(2), N, P.dt)[None]
    res = DcbfMpc(P, L).solve(np.array([0, 0, 0, 0.5]), straight_ref(), np.zeros(2), obs, np.array([0.2]))
    assert res.ok
    xs = check_plan([0, 0, 0, 0.5], res.u, obs, [0.2])
    h = barrier(xs[None, :, :2], obs, 0.55)
    assert dcbf(h, P.gamma).min() < 1e-4  # touching the constraint: it is what holds the aircraft back
    assert res.multipliers.max() > 0


def _inside_margin():
    # An obstacle 0.5 m ahead closing at 0.4 m/s while the aircraft rolls at 1 m/s: no input
    # keeps h(x_{l+1}) >= 0.9 h(x_l) from l = 1 on.
    obs = predict_constant_velocity(np.array([0.5, 0.0]), np.array([-0.4, 0.0]), N, P.dt)[None]
    return np.array([0.0, 0.0, 0.0, 1.0]), obs, np.array([0.2])


def test_infeasible_start_brakes_and_reports():
    x0, obs, radii = _inside_margin()
    ctrl = MpcController(P, L)
    cmd = ctrl.control(x0, straight_ref(1.0), obs, radii)
    assert cmd.result.status is Status.INFEASIBLE
    assert cmd.source == "brake"
    np.testing.assert_allclose(cmd.u, [0.0, -P.beta_max])  # full braking; on a straight reference, rudder centred
    assert ctrl.events["infeasible"] == 1 and ctrl.events["fallback_brake"] == 1
    # recovers on the next step once the problem is solvable again
    cmd = ctrl.control(np.array([0, 0, 0, 0.5]), straight_ref(), np.zeros((0, N + 1, 2)), np.zeros(0))
    assert cmd.source == "mpc" and cmd.result.ok


def test_braking_in_a_corner_stays_on_the_route():
    """An aircraft that must brake while its route turns (45 degrees to the left, an arc of
    radius 1 m) turns with it as it stops, instead of going straight on and stopping off the
    route, pointing the wrong way: from there a car-like vehicle cannot get back onto the route
    without straying by a turn's width."""
    radius, v0 = 1.0, 0.8
    arc = np.linspace(0.0, np.pi / 4, 80)
    path = np.column_stack([radius * np.sin(arc), radius * (1 - np.cos(arc)), arc, np.full(80, v0)])
    ctrl = MpcController(P, L)

    def stop(steer: bool) -> np.ndarray:
        x = np.array([0.0, 0.0, 0.0, v0])
        for _ in range(20):
            u = ctrl.brake(x, path)
            assert u[1] == pytest.approx(-min(P.beta_max, x[3] / P.dt)) and abs(u[0]) <= P.phi_max + 1e-12
            x = rollout(x, (u if steer else u * [0.0, 1.0])[None], P.dt, L)[1]
        assert x[3] == pytest.approx(0.0)
        k = np.argmin(np.hypot(*(path[:, :2] - x[:2]).T))
        return np.array([np.hypot(*(path[k, :2] - x[:2])), abs(path[k, 2] - x[2])])

    (off, heading_err), (off_straight, heading_err_straight) = stop(True), stop(False)
    assert heading_err < 0.05 < heading_err_straight and off < 0.5 * off_straight  # on the arc, turned with it
    # at rest it does not steer: nothing moves
    np.testing.assert_allclose(ctrl.brake(np.array([0.3, 0.05, 0.3, 0.0]), path), [0.0, 0.0])


def test_iteration_cap_falls_back_to_shifted_plan_when_safe():
    ctrl = MpcController(P, L)
    x = np.array([0.0, 0.0, 0.0, 0.5])
    first = ctrl.control(x, straight_ref(), np.zeros((0, N + 1, 2)), np.zeros(0))
    assert first.source == "mpc"
    plan = first.result.u
    x1 = rollout(x, plan[:1], P.dt, L)[1] + np.array([0.0, 0.15, 0.2, 0.0])  # pushed off the reference
    cmd = ctrl.control(x1, straight_ref(0.5, 0.05), np.zeros((0, N + 1, 2)), np.zeros(0), max_iter=1)
    assert cmd.result.status is Status.MAX_ITER
    assert cmd.source == "shifted"
    np.testing.assert_allclose(cmd.u, plan[1])  # the previous plan, one step on
    assert ctrl.events["max_iter"] == 1 and ctrl.events["fallback_shifted"] == 1


def test_deadline_zero_brakes_without_a_plan_and_reports():
    ctrl = MpcController(P, L)
    x = np.array([0.0, 0.0, 0.0, 0.3])
    cmd = ctrl.control(x, straight_ref(), np.zeros((0, N + 1, 2)), np.zeros(0), deadline_s=0.0)
    assert cmd.result.status is Status.DEADLINE
    assert cmd.source == "brake"
    np.testing.assert_allclose(cmd.u, [0.0, -P.beta_max])
    assert ctrl.events["deadline"] == 1


def test_shifted_plan_rejected_when_it_violates_the_dcbf_now():
    ctrl = MpcController(P, L)
    x = np.array([0.0, 0.0, 0.0, 0.5])
    assert ctrl.control(x, straight_ref(), np.zeros((0, N + 1, 2)), np.zeros(0)).source == "mpc"
    x0, obs, radii = _inside_margin()
    cmd = ctrl.control(x0, straight_ref(1.0), obs, radii, max_iter=1)
    assert cmd.source == "brake"  # the old plan would run into the new obstacle
    assert ctrl.events["fallback_brake"] == 1


def test_more_obstacles_than_capacity_keeps_the_nearest():
    solver = DcbfMpc(P, L, capacity=2)
    far = [predict_constant_velocity(np.array([20.0 + k, 5.0]), np.zeros(2), N, P.dt) for k in range(3)]
    near = predict_constant_velocity(np.array([1.6, 0.0]), np.zeros(2), N, P.dt)
    res = solver.solve(np.array([0, 0, 0, 0.5]), straight_ref(), np.zeros(2), np.array(far + [near]), np.full(4, 0.2))
    assert res.ok and solver.truncated == 1
    check_plan([0, 0, 0, 0.5], res.u, near[None], [0.2])


def test_constraint_index_range_is_the_papers():
    assert DCBF_FIRST_STEP == 1
    h = np.arange(N + 1, dtype=float)
    assert dcbf(h, P.gamma).shape == (N - 1,)


def test_rejects_bad_length():
    with pytest.raises(ValueError):
        DcbfMpc(P, 0.0)
