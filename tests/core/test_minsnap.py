"""Minimum-snap polynomials: interpolation, continuity, optimality."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safetaxi.core.minsnap import N_COEF, SNAP, PiecewisePolynomial, min_snap


@st.composite
def timed_points(draw):
    m = draw(st.integers(1, 6))
    pts = np.array(draw(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=m + 1, max_size=m + 1)))
    spans = np.array(draw(st.lists(st.floats(0.3, 4.0), min_size=m, max_size=m)))
    return pts, np.concatenate([[0.0], np.cumsum(spans)])


def _linear_functionals(times):
    """Matrix whose rows are the constraints of the problem, built by evaluating basis polynomials."""
    m, dim = len(times) - 1, 1
    rows = []
    for k in range(m * N_COEF):
        coef = np.zeros((m, N_COEF, dim))
        coef.reshape(-1)[k] = 1.0
        p = PiecewisePolynomial(times, coef)
        vals = []
        for i in range(m):
            seg = PiecewisePolynomial(times[i:i + 2], coef[i:i + 1])
            vals += [seg.evaluate([times[i]])[0, 0], seg.evaluate([times[i + 1]])[0, 0]]
        for i in range(1, m):  # derivative jumps 1..r-1 at interior knots
            left = PiecewisePolynomial(times[i - 1:i + 1], coef[i - 1:i])
            right = PiecewisePolynomial(times[i:i + 2], coef[i:i + 1])
            vals += [left.evaluate([times[i]], d)[0, 0] - right.evaluate([times[i]], d)[0, 0] for d in range(1, SNAP)]
        for d in range(1, SNAP):  # end derivatives
            vals += [p.evaluate([times[0]], d)[0, 0], p.evaluate([times[-1]], d)[0, 0]]
        rows.append(vals)
    return np.array(rows).T


@settings(max_examples=40, deadline=None)
@given(timed_points())
def test_passes_waypoints_at_their_times_and_is_smooth(case):
    pts, times = case
    p = min_snap(pts, times)
    np.testing.assert_allclose(p.evaluate(times), pts, atol=1e-6)
    for d in range(1, SNAP):  # at rest at both ends: speed, acceleration and jerk 0
        scale = max(1.0, float(np.abs(p.evaluate(np.linspace(times[0], times[-1], 200), d)).max()))
        np.testing.assert_allclose(p.evaluate(times[[0, -1]], d), 0.0, atol=1e-6 * scale)
    eps = 1e-9
    for tk in times[1:-1]:
        for d in range(1, 2 * SNAP - 1):  # imposed up to r-1; the optimum is C^(2r-2)
            lo = p.evaluate([tk - eps], d)[0]
            hi = p.evaluate([tk + eps], d)[0]
            mag = max(1.0, float(np.abs(p.evaluate(np.linspace(times[0], times[-1], 200), d)).max()))
            tol = 1e-6 if d < SNAP else 1e-4  # imposed / optimality (numerically: KKT solve)
            assert np.allclose(lo, hi, rtol=0, atol=tol * mag), (d, lo, hi)


@settings(max_examples=25, deadline=None)
@given(timed_points(), st.integers(0, 2**31 - 1))
def test_no_feasible_perturbation_has_lower_snap(case, seed):
    pts, times = case
    p = min_snap(pts[:, :1], times)
    a = _linear_functionals(times)
    # Perturbations in the null space of the constraints keep every waypoint, time and continuity.
    _, s, vt = np.linalg.svd(a)
    null = vt[np.sum(s > 1e-9 * s[0]):]
    if null.shape[0] == 0:
        return
    rng = np.random.default_rng(seed)
    base = p.snap_cost()
    for _ in range(5):
        delta = null.T @ rng.normal(size=null.shape[0])
        for scale in (1e-3, 1e-1, 1.0):
            q = PiecewisePolynomial(times, p.coef + scale * delta.reshape(p.coef.shape))
            np.testing.assert_allclose(a @ q.coef.reshape(-1), a @ p.coef.reshape(-1), atol=1e-6)
            assert q.snap_cost() >= base * (1 - 1e-9) - 1e-9


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        min_snap(np.zeros((1, 2)), np.zeros(1))
    with pytest.raises(ValueError):
        min_snap(np.zeros((3, 2)), np.array([0.0, 1.0, 1.0]))


def test_reduced_solve_matches_the_kkt_system():
    """The reduced solve (module text) gives the optimum of the full equality-constrained QP,
    solved here through its KKT system (the constraints built by evaluating basis polynomials),
    on short and long routes."""
    from safetaxi.core.minsnap import _G

    rng = np.random.default_rng(3)
    for m in (1, 5, 40):
        w = np.cumsum(rng.uniform(0.2, 1.0, m + 1))
        t = np.cumsum(np.r_[0.0, rng.uniform(0.5, 2.0, m)])
        a = _linear_functionals(t)
        b = np.concatenate([np.column_stack([w[:-1], w[1:]]).ravel(), np.zeros(a.shape[0] - 2 * m)])
        h = np.zeros((m * N_COEF, m * N_COEF))
        for i, span in enumerate(np.diff(t)):
            h[i * N_COEF:(i + 1) * N_COEF, i * N_COEF:(i + 1) * N_COEF] = 2.0 * _G / span ** (2 * SNAP - 1)
        kkt = np.block([[h, a.T], [a, np.zeros((len(a), len(a)))]])
        full = np.linalg.solve(kkt, np.concatenate([np.zeros(m * N_COEF), b]))[:m * N_COEF]
        p = min_snap(w[:, None], t)
        expected = PiecewisePolynomial(t, full.reshape(m, N_COEF, 1))
        tt = np.linspace(t[0], t[-1], 400)
        np.testing.assert_allclose(p.evaluate(tt), expected.evaluate(tt), atol=1e-9 * np.abs(w).max())
        assert p.snap_cost() <= expected.snap_cost() * (1 + 1e-9)
