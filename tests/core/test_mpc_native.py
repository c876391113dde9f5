"""NativeDcbfMpc (SQP loop in C) is a drop-in for DcbfMpc: same optimum, same statuses, same closed loop.

Both implementations are checked against the tight-tolerance IPOPT reference on random
problems (0-5 obstacles, most with active D-CBF constraints), on the status paths
(infeasible start with the braking retry, iteration cap, zero deadline), on the plans'
feasibility, and in a 100-step closed loop where they must follow the same trajectory.
Skipped as a whole when the native solver cannot be built (no C compiler): then
``make_solver`` hands out the Python ``DcbfMpc``, which is tested on its own.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from safetaxi.core import mpc_native
from safetaxi.core.controller import MpcController
from safetaxi.core.model import predict_constant_velocity, rollout, step
from safetaxi.core.mpc import DcbfMpc, MpcParams, Status
from safetaxi.core.mpc_native import NativeDcbfMpc, NativeUnavailable, make_solver
from safetaxi.core.mpc_reference import IpoptReference

from .test_mpc import check_plan, straight_ref

P = MpcParams()
N = P.horizon
L = 0.5
CAP = 5  # one compiled size for every test here

pytestmark = pytest.mark.skipif(not mpc_native.native_available(N, CAP), reason="native MPC cannot be built here")

IMPLS = {"python": DcbfMpc, "native": NativeDcbfMpc}


def random_problem(rng: np.random.Generator, m: int):
    """An aircraft near the reference; the first obstacle sits on or near the path ahead (active D-CBF)."""
    x0 = np.array([0.0, rng.uniform(-0.15, 0.15), rng.uniform(-0.25, 0.25), rng.uniform(0.2, 0.8)])
    obs, radii = [], []
    for j in range(m):
        if j == 0:
            pos = np.array([rng.uniform(1.0, 1.8), rng.uniform(-0.3, 0.3)])
            vel = np.array([rng.uniform(-0.1, 0.05), rng.uniform(-0.05, 0.05)])
        else:
            pos = np.array([rng.uniform(0.8, 4.0), rng.uniform(-1.5, 1.5)])
            vel = rng.uniform(-0.15, 0.15, 2)
        obs.append(predict_constant_velocity(pos, vel, N, P.dt))
        radii.append(rng.uniform(0.1, 0.25))
    return x0, np.array(obs).reshape(m, N + 1, 2), np.array(radii)


@pytest.fixture(scope="module")
def solvers():
    return {name: cls(P, L, capacity=CAP) for name, cls in IMPLS.items()}


@pytest.fixture(scope="module")
def references():
    return {m: IpoptReference(P, L, m) for m in range(CAP + 1)}


RANDOM_CASES = [(seed, m) for m in range(CAP + 1) for seed in range(4)]


def feasible_problem(references, seed: int, m: int):
    """The first draw of the seed's sequence that IPOPT solves (some draws start inside a margin)."""
    rng = np.random.default_rng(1000 * m + seed)
    for _ in range(20):
        x0, obs, radii = random_problem(rng, m)
        xref = straight_ref(rng.uniform(0.3, 0.7))
        u_prev = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.3, 0.3)])
        ref = references[m].solve(x0, xref, u_prev, obs, radii)
        if ref.ok:
            return x0, xref, u_prev, obs, radii, ref
    raise AssertionError("no feasible draw")


@pytest.mark.parametrize("seed,m", RANDOM_CASES)
def test_random_problems_reach_the_ipopt_optimum(solvers, references, seed, m):
    x0, xref, u_prev, obs, radii, ref = feasible_problem(references, seed, m)
    results = {}
    for name, solver in solvers.items():
        solver.reset()
        res = solver.solve(x0, xref, u_prev, obs, radii)
        assert res.status is Status.OPTIMAL, name
        assert abs(res.cost - ref.cost) <= 1e-6 * (1 + abs(ref.cost)), name
        assert np.max(np.abs(res.u - ref.u)) <= 1e-3, name
        xs = check_plan(x0, res.u, obs, radii)
        np.testing.assert_allclose(xs, res.x, atol=1e-9)  # the reported prediction is the model's rollout
        results[name] = res
    py, nat = results["python"], results["native"]
    # Same algorithm, same decisions: the same iterate sequence up to rounding.
    assert py.iterations == nat.iterations
    np.testing.assert_allclose(nat.u, py.u, atol=1e-8)
    np.testing.assert_allclose(nat.multipliers, py.multipliers, atol=1e-6)


def test_random_problems_do_exercise_the_dcbf(solvers, references):
    """Guard for the test above: most of its problems with obstacles have active D-CBF rows."""
    active = 0
    cases = [c for c in RANDOM_CASES if c[1] > 0]
    for seed, m in cases:
        x0, xref, u_prev, obs, radii, _ = feasible_problem(references, seed, m)
        solver = solvers["native"]
        solver.reset()
        res = solver.solve(x0, xref, u_prev, obs, radii)
        active += bool(res.ok and res.multipliers.size and res.multipliers.max() > 1e-8)
    assert active >= len(cases) // 2


def _inside_margin():
    # An obstacle 0.5 m ahead closing at 0.4 m/s while the aircraft rolls at 1 m/s.
    obs = predict_constant_velocity(np.array([0.5, 0.0]), np.array([-0.4, 0.0]), N, P.dt)[None]
    return np.array([0.0, 0.0, 0.0, 1.0]), obs, np.array([0.2])


@pytest.mark.parametrize("impl", list(IMPLS))
def test_infeasible_start_reports_infeasible_after_the_braking_retry(impl):
    x0, obs, radii = _inside_margin()
    res = IMPLS[impl](P, L, capacity=CAP).solve(x0, straight_ref(1.0), np.zeros(2), obs, radii)
    assert res.status is Status.INFEASIBLE
    assert res.iterations >= 2  # the first QP failed, then the retry from braking ran
    assert res.u.shape == (N, 2) and res.x.shape == (N + 1, 4)


def test_statuses_and_results_agree_on_the_infeasible_start():
    x0, obs, radii = _inside_margin()
    py = DcbfMpc(P, L, capacity=CAP).solve(x0, straight_ref(1.0), np.zeros(2), obs, radii)
    nat = NativeDcbfMpc(P, L, capacity=CAP).solve(x0, straight_ref(1.0), np.zeros(2), obs, radii)
    assert (py.status, py.iterations) == (nat.status, nat.iterations)
    np.testing.assert_allclose(nat.u, py.u, atol=1e-8)


@pytest.mark.parametrize("impl", list(IMPLS))
def test_infeasible_start_in_the_controller_brakes(impl):
    ctrl = MpcController(P, L, capacity=CAP)
    ctrl.solver = IMPLS[impl](P, L, capacity=CAP)
    x0, obs, radii = _inside_margin()
    cmd = ctrl.control(x0, straight_ref(1.0), obs, radii)
    assert cmd.result.status is Status.INFEASIBLE and cmd.source == "brake"
    np.testing.assert_allclose(cmd.u, [0.0, -P.beta_max])
    cmd = ctrl.control(np.array([0, 0, 0, 0.5]), straight_ref(), np.zeros((0, N + 1, 2)), np.zeros(0))
    assert cmd.source == "mpc" and cmd.result.ok


@pytest.mark.parametrize("impl", list(IMPLS))
def test_iteration_cap(impl):
    solver = IMPLS[impl](P, L, capacity=CAP)
    x = np.array([0.0, 0.0, 0.0, 0.5])
    first = solver.solve(x, straight_ref(), np.zeros(2), np.zeros((0, N + 1, 2)), np.zeros(0))
    assert first.ok
    x1 = rollout(x, first.u[:1], P.dt, L)[1] + np.array([0.0, 0.15, 0.2, 0.0])  # pushed off the reference
    res = solver.solve(x1, straight_ref(0.5, 0.05), first.u[0], np.zeros((0, N + 1, 2)), np.zeros(0), max_iter=1)
    assert res.status is Status.MAX_ITER and res.iterations == 1
    # a failed solve drops the warm start; the next one converges from scratch
    again = solver.solve(x1, straight_ref(0.5, 0.05), first.u[0], np.zeros((0, N + 1, 2)), np.zeros(0))
    assert again.ok


@pytest.mark.parametrize("impl", list(IMPLS))
def test_zero_deadline(impl):
    solver = IMPLS[impl](P, L, capacity=CAP)
    res = solver.solve(np.array([0.0, 0.0, 0.0, 0.3]), straight_ref(), np.zeros(2), np.zeros((0, N + 1, 2)), np.zeros(0),
                       deadline_s=0.0)
    assert res.status is Status.DEADLINE and res.iterations == 1
    # a generous deadline changes nothing
    res = solver.solve(np.array([0.0, 0.0, 0.0, 0.3]), straight_ref(), np.zeros(2), np.zeros((0, N + 1, 2)), np.zeros(0),
                       deadline_s=10.0)
    assert res.ok


def test_deadline_is_checked_inside_the_compiled_loop(references):
    """A budget that runs out mid-solve stops the C loop at the next iteration's start."""
    x0, xref, u_prev, obs, radii, _ = feasible_problem(references, 1, 4)  # a cold solve of ~12 iterations
    solver = NativeDcbfMpc(P, L, capacity=CAP)
    full = solver.solve(x0, xref, u_prev, obs, radii)
    assert full.ok and full.iterations >= 8
    solver.reset()
    res = solver.solve(x0, xref, u_prev, obs, radii, deadline_s=50e-6)
    assert res.status is Status.DEADLINE and 1 <= res.iterations < full.iterations


def test_never_raises_on_nan_input():
    solver = NativeDcbfMpc(P, L, capacity=CAP)
    res = solver.solve(np.array([0.0, np.nan, 0.0, 0.5]), straight_ref(), np.zeros(2), np.zeros((0, N + 1, 2)), np.zeros(0))
    assert res.status is Status.ERROR
    ok = solver.solve(np.array([0.0, 0.0, 0.0, 0.5]), straight_ref(), np.zeros(2), np.zeros((0, N + 1, 2)), np.zeros(0))
    assert ok.ok


def test_more_obstacles_than_capacity_keeps_the_nearest():
    solver = NativeDcbfMpc(P, L, capacity=CAP)
    far = [predict_constant_velocity(np.array([20.0 + k, 5.0]), np.zeros(2), N, P.dt) for k in range(CAP)]
    near = predict_constant_velocity(np.array([1.6, 0.0]), np.zeros(2), N, P.dt)
    res = solver.solve(np.array([0, 0, 0, 0.5]), straight_ref(), np.zeros(2), np.array(far + [near]), np.full(CAP + 1, 0.2))
    assert res.ok and solver.truncated == 1
    check_plan([0, 0, 0, 0.5], res.u, near[None], [0.2])
    assert res.multipliers.shape == (CAP, N - 1)


def _slalom(m: int):
    j = np.arange(m)
    side = np.where(j % 2 == 0, 1.0, -1.0)
    pos = np.column_stack([2.0 + 8.0 * (j + 0.5) / max(m, 1), side * (0.35 + 0.3 * ((j * 0.37) % 1.0))])
    vel = np.column_stack([np.zeros(m), np.where(j % 2 == 1, side * 0.05, 0.0)])
    return pos, vel, np.full(m, 0.2)


def _closed_loop(solver, steps: int, m: int = 5, speed: float = 0.5):
    ctrl = MpcController(P, L, capacity=CAP)
    ctrl.solver = solver
    pos, vel, radii = _slalom(m)
    x = np.array([0.0, 0.0, 0.0, speed])
    xs, results = [x], []
    for k in range(steps):
        t = k * P.dt
        tk = t + P.dt * np.arange(N + 1)
        xref = np.column_stack([speed * tk, np.zeros(N + 1), np.zeros(N + 1), np.full(N + 1, speed)])
        obs = np.array([predict_constant_velocity(pos[j] + t * vel[j], vel[j], N, P.dt) for j in range(m)])
        cmd = ctrl.control(x, xref, obs, radii)
        results.append(cmd.result)
        x = step(x, cmd.u, P.dt, L)
        xs.append(x)
    return np.array(xs), results


def test_closed_loop_follows_the_python_trajectory():
    xs_py, res_py = _closed_loop(DcbfMpc(P, L, capacity=CAP), 100)
    xs_nat, res_nat = _closed_loop(NativeDcbfMpc(P, L, capacity=CAP), 100)
    np.testing.assert_allclose(xs_nat, xs_py, atol=1e-6, rtol=0)
    assert [r.status for r in res_nat] == [r.status for r in res_py]
    assert [r.iterations for r in res_nat] == [r.iterations for r in res_py]
    assert sum(r.multipliers.max() > 1e-8 for r in res_nat if r.ok) >= 10  # the D-CBF did steer


def test_make_solver_falls_back_to_python(monkeypatch):
    assert isinstance(make_solver(P, L, CAP), NativeDcbfMpc)
    monkeypatch.setenv("SAFETAXI_NO_NATIVE", "1")
    with pytest.raises(NativeUnavailable):
        NativeDcbfMpc(P, L, CAP)
    fallback = make_solver(P, L, CAP)
    assert isinstance(fallback, DcbfMpc)
    assert not mpc_native.native_available(N, CAP)


def test_no_compiler_is_reported_not_crashed(monkeypatch):
    monkeypatch.setattr(mpc_native, "_compiler", lambda: None)
    with pytest.raises(NativeUnavailable):
        mpc_native._Library(N, CAP)


def test_rejects_bad_arguments():
    with pytest.raises(ValueError):
        NativeDcbfMpc(P, 0.0)
    with pytest.raises(ValueError):
        NativeDcbfMpc(P, L, capacity=-1)


def test_heading_branch_is_the_references():
    solver = NativeDcbfMpc(P, L, capacity=CAP)
    none = np.zeros((0, N + 1, 2)), np.zeros(0)
    a = solver.solve(np.array([0.0, 0.1, 0.2, 0.5]), straight_ref(), np.zeros(2), *none)
    solver.reset()
    b = solver.solve(np.array([0.0, 0.1, 0.2 + 2 * math.pi, 0.5]), straight_ref(), np.zeros(2), *none)
    assert a.ok and b.ok
    np.testing.assert_allclose(a.u, b.u, atol=1e-9)
