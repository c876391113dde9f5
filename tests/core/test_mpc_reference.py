"""DcbfMpc reaches the optimum that a tight-tolerance IPOPT finds; the benchmark baselines agree too.

Problems: MpcParams() defaults, aircraft length 0.5 m, horizon 15; 0, 2 and 5 obstacles,
the latter two with active D-CBF constraints. Everything the checks need (rollout,
objective, D-CBF values) is recomputed here from eq. (1), independently of the solvers.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from safetaxi.core.mpc import DcbfMpc, MpcParams
from safetaxi.core.mpc_reference import (
    BaselineResult,
    FatropWarm,
    IpoptReference,
    OptiIpoptDefault,
    baseline_solvers,
)

PARAMS = MpcParams()
LENGTH = 0.5
N = PARAMS.horizon
T = np.arange(N + 1) * PARAMS.dt


def _straight(v: float) -> np.ndarray:
    return np.column_stack([v * T, 0 * T, 0 * T, v + 0 * T])


def _obstacles(spec, t0: float = 0.0) -> np.ndarray:
    """Constant-velocity predictions (m, N+1, 2) from rows (ox, oy, vx, vy) at time t0."""
    t = t0 + T
    return np.array([np.column_stack([ox + vx * t, oy + vy * t]) for ox, oy, vx, vy in spec]).reshape(len(spec), N + 1, 2)


# name -> (x0, xref, u_prev, obstacles, radii, D-CBF active at the optimum)
PROBLEMS = {
    # Off the reference, slow, heading on another 2 pi branch, non-zero previous input: phi saturates.
    "m0_offset": (np.array([0.0, 0.2, 0.3 + 2 * math.pi, 0.3]), _straight(0.5), np.array([0.1, -0.2]),
                  _obstacles([]), np.zeros(0), False),
    # A static obstacle just off the path and a slow crossing one.
    "m2_static_ahead": (np.array([0.0, 0.0, 0.0, 0.5]), _straight(0.5), np.zeros(2),
                        _obstacles([(1.5, 0.08, 0, 0), (0.9, -1.4, 0, 0.1)]), np.array([0.1, 0.15]), True),
    # Five obstacles, three moving, one behind.
    "m5_mixed": (np.array([0.0, 0.05, 0.05, 0.5]), _straight(0.5), np.array([0.05, 0.0]),
                 _obstacles([(1.5, -0.1, 0, 0), (0.9, 1.2, 0, -0.1), (2.2, 0.3, -0.1, 0), (-0.9, 0.0, 0, 0), (1.0, -1.3, 0.0, 0.08)]),
                 np.array([0.1, 0.1, 0.2, 0.1, 0.1]), True),
}


def _rollout(x0, u):
    xs = [np.asarray(x0, float)]
    for phi, beta in u:
        px, py, th, v = xs[-1]
        dt = PARAMS.dt
        xs.append(np.array([px + dt * v * math.cos(th), py + dt * v * math.sin(th), th + dt * v / LENGTH * math.tan(phi), v + dt * beta]))
    return np.array(xs)


def _wrapped(x0, xref):
    x0 = np.array(x0, float)
    x0[2] = xref[0, 2] + math.remainder(x0[2] - xref[0, 2], 2 * math.pi)
    return x0


def _cost(x0, xref, u_prev, u):
    xs = _rollout(_wrapped(x0, xref), u)
    q = np.array(PARAMS.q)
    e = xs - xref
    du = np.diff(np.vstack([u_prev, u]), axis=0)
    return float(np.sum(q * e**2) + np.sum(np.array(PARAMS.r) * du**2))  # P = Q


def _dcbf(x0, xref, u, obstacles, radii):
    xs = _rollout(_wrapped(x0, xref), u)
    d = xs[None, :, :2] - obstacles
    h = np.sum(d * d, axis=2) - ((radii + PARAMS.d_safe) ** 2)[:, None]
    return h[:, 1:] - (1 - PARAMS.gamma) * h[:, :-1]


def _check_feasible(problem, u, tol=1e-7, bound_tol=1e-9):
    x0, xref, u_prev, obstacles, radii, _ = problem
    assert np.all(np.abs(u[:, 0]) <= PARAMS.phi_max + bound_tol)
    assert np.all(np.abs(u[:, 1]) <= PARAMS.beta_max + bound_tol)
    v = _rollout(_wrapped(x0, xref), u)[1:, 3]
    assert np.all(v >= PARAMS.v_min - tol) and np.all(v <= PARAMS.v_max + tol)
    if len(radii):
        c = _dcbf(x0, xref, u, obstacles, radii)
        assert c.min() >= -tol, f"D-CBF violated by {-c.min():.3g}"
        return c
    return np.zeros((0, N))


@pytest.fixture(scope="module")
def references():
    out = {}
    for name, prob in PROBLEMS.items():
        m = len(prob[4])
        out[name] = IpoptReference(PARAMS, LENGTH, m).solve(*prob[:5])
    return out


@pytest.fixture(scope="module")
def dcbf_solver():
    return DcbfMpc(PARAMS, LENGTH, capacity=5)


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_reference_is_optimal_and_feasible(name, references):
    prob = PROBLEMS[name]
    ref = references[name]
    assert isinstance(ref, BaselineResult)
    assert ref.ok, ref.status
    assert ref.u.shape == (N, 2)
    assert ref.cost == pytest.approx(_cost(prob[0], prob[1], prob[2], ref.u), rel=1e-12, abs=1e-12)
    c = _check_feasible(prob, ref.u)
    if prob[5]:
        assert c.min() <= 1e-6, "the problem is meant to have active D-CBF constraints"


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_dcbf_mpc_reaches_the_reference_optimum(name, references, dcbf_solver):
    prob = PROBLEMS[name]
    ref = references[name]
    dcbf_solver.reset()
    res = dcbf_solver.solve(*prob[:5])
    assert res.ok, res.status
    err_u = float(np.max(np.abs(res.u - ref.u)))
    err_c = abs(res.cost - ref.cost)
    assert err_u <= 1e-4, f"||u - u_ref||_inf = {err_u:.3g}"
    assert err_c <= 1e-6 * (1 + abs(ref.cost)), f"|cost - cost_ref| = {err_c:.3g} (cost_ref {ref.cost:.10g})"
    assert res.cost == pytest.approx(_cost(prob[0], prob[1], prob[2], res.u), rel=1e-9, abs=1e-12)
    _check_feasible(prob, res.u)


@pytest.mark.parametrize("name", list(PROBLEMS))
@pytest.mark.parametrize("cls", [OptiIpoptDefault, FatropWarm])
def test_baselines_agree_with_reference(cls, name, references):
    prob = PROBLEMS[name]
    ref = references[name]
    res = cls(PARAMS, LENGTH, len(prob[4])).solve(*prob[:5])
    assert res.ok, res.status
    assert float(np.max(np.abs(res.u - ref.u))) <= 1e-3
    assert abs(res.cost - ref.cost) <= 1e-3 * (1 + abs(ref.cost))
    # IPOPT's default bound_relax_factor (1e-8) and fatrop's tol 1e-6: small violations allowed.
    _check_feasible(prob, res.u, tol=1e-5, bound_tol=1e-6)


def test_solvers_reuse_their_build_and_honour_new_parameters(references):
    """One IpoptReference, three different problems in a row, then the first again: same answers."""
    a, b = PROBLEMS["m2_static_ahead"], PROBLEMS["m5_mixed"]
    solver = IpoptReference(PARAMS, LENGTH, 2)
    first = solver.solve(*a[:5])
    other = solver.solve(a[0] + np.array([0.1, 0.05, 0.1, -0.1]), a[1], a[2], a[3] + 0.05, a[4])
    again = solver.solve(*a[:5])
    assert first.ok and other.ok and again.ok
    assert np.max(np.abs(first.u - references["m2_static_ahead"].u)) <= 1e-8
    assert np.max(np.abs(other.u - first.u)) > 1e-3
    assert np.max(np.abs(again.u - first.u)) <= 1e-8
    with pytest.raises(ValueError):
        solver.solve(*b[:5])  # built for 2 obstacles


def test_ipopt_reference_warm_start_reaches_the_same_optimum(references):
    prob = PROBLEMS["m5_mixed"]
    ref = references["m5_mixed"]
    warm = IpoptReference(PARAMS, LENGTH, 5).solve(*prob[:5], u_guess=ref.u + 0.01)
    assert warm.ok
    assert np.max(np.abs(warm.u - ref.u)) <= 1e-6


def test_fatrop_warm_start_in_closed_loop_matches_reference():
    """Five closed-loop steps: each warm-started fatrop solve agrees with a cold IPOPT solve."""
    spec = [(1.5, 0.08, 0, 0), (0.9, -1.4, 0, 0.1)]
    radii = np.array([0.1, 0.15])
    fat = FatropWarm(PARAMS, LENGTH, 2)
    ref_solver = IpoptReference(PARAMS, LENGTH, 2)
    x, u_prev = np.array([0.0, 0.0, 0.0, 0.5]), np.zeros(2)
    for k in range(5):
        t0 = k * PARAMS.dt
        xref = np.column_stack([0.5 * (t0 + T), 0 * T, 0 * T, 0.5 + 0 * T])
        obs = _obstacles(spec, t0)
        res = fat.solve(x, xref, u_prev, obs, radii)
        ref = ref_solver.solve(x, xref, u_prev, obs, radii)
        assert res.ok and ref.ok and not res.retried
        assert np.max(np.abs(res.u - ref.u)) <= 1e-3
        assert abs(res.cost - ref.cost) <= 1e-3 * (1 + abs(ref.cost))
        x, u_prev = _rollout(x, res.u[:1])[1], res.u[0]


def test_baseline_solvers_helper():
    solvers = baseline_solvers(PARAMS, LENGTH, 2)
    assert set(solvers) == {"ipopt_default", "fatrop_warm"}
    assert isinstance(solvers["ipopt_default"], OptiIpoptDefault)
    assert isinstance(solvers["fatrop_warm"], FatropWarm)


# Found by a randomized comparison (150 problems, seed 7 in the report): a feasible
# problem on which DcbfMpc, cold-started, returns INFEASIBLE at its first iteration (the
# QP linearized at u = 0 has no solution) while IPOPT solves it (the aircraft brakes to
# a stop in front of an approaching obstacle). Kept as a record; mpc.py is not ours to change.
_HARD = (
    np.array([0.0, -0.17390575120728483, -0.07309116329505017, 0.11500435638409201]),
    _straight(0.3076891823946314),
    np.array([0.14569439707866694, -0.8259530029456348]),
    _obstacles([
        (1.9859706064211096, 2.3870710883777679e-04, 6.4747049079706853e-02, 9.3581274284065430e-02),
        (1.6344119723986341, -3.0224014065485816e-01, 7.9397915320305101e-02, -1.5362485712742180e-01),
        (8.9358708804153641e-01, -5.1862921451567567e-02, -1.5422359307533706e-01, -1.5760373990003901e-01),
        (1.7349940095483993, 2.4195749146887080e-01, -5.1723659906089819e-02, -4.4058232396465252e-02),
    ]),
    np.array([0.09152020021549455, 0.1543255606905542, 0.16607370028517576, 0.23672130253194984]),
    True,
)


def test_hard_problem_reference_solves():
    ref = IpoptReference(PARAMS, LENGTH, 4).solve(*_HARD[:5])
    assert ref.ok
    _check_feasible(_HARD, ref.u)


def test_hard_problem_dcbf_mpc_cold_start(dcbf_solver):
    # The QP linearised at u = 0 is infeasible here; the braking-guess retry finds the optimum.
    dcbf_solver.reset()
    res = dcbf_solver.solve(*_HARD[:5])
    assert res.ok, res.status
    ref = IpoptReference(PARAMS, LENGTH, 4).solve(*_HARD[:5])
    assert abs(res.cost - ref.cost) <= 1e-6 * (1 + abs(ref.cost))
