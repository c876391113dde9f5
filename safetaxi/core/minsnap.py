"""Minimum-snap piecewise polynomials (SAFE-TAXI Sec. III-C, after Richter et al.).

Each axis is a piecewise polynomial with N_p = 8 coefficients per segment
(degree 7, basis 1, tau, ..., tau^7 on a normalised segment time tau in [0, 1])
through the waypoints at their times. We solve

    min_a  sum_i  int_{t_i}^{t_{i+1}} (d^r p / dt^r)^2 dt          (r = 4: snap)
    s.t.   p(t_i) = w_i,  p(t_{i+1}) = w_{i+1}          on every segment
           derivatives 1..r-1 continuous at interior waypoints
           derivatives 1..r-1 at both ends as given (default: at rest)

in its reduced form: a segment's 8 coefficients are fixed by its 8 end conditions (position
and derivatives 1..r-1 at both ends), so every constraint holds by construction when the
unknowns are the derivatives 1..r-1 at the interior waypoints, and the snap is a quadratic
in them. Both axes share its matrix, of 3 (M - 1) unknowns instead of the KKT system's
~13 M, solved dense by numpy (24 segments: 0.08 ms against 1.8 ms for the KKT system dense;
40: 0.4 ms against 0.8 ms for its sparse LU), without scipy (a companion re-times its own
references).
The optimum is C^(2r-2) at interior waypoints (its Euler-Lagrange condition), which the
tests check, but only C^(r-1) is imposed.
"""
from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np

N_COEF = 8  # N_p
SNAP = 4  # r


def _deriv_row(order: int, tau: float, n: int = N_COEF) -> np.ndarray:
    """Row c such that c @ a = d^order/dtau^order of sum a_k tau^k at tau."""
    row = np.zeros(n)
    for k in range(order, n):
        row[k] = factorial(k) / factorial(k - order) * tau ** (k - order)
    return row


def _snap_gram(r: int = SNAP, n: int = N_COEF) -> np.ndarray:
    """int_0^1 (d^r/dtau^r p)^2 dtau = a^T G a."""
    g = np.zeros((n, n))
    for i in range(r, n):
        for j in range(r, n):
            ci = factorial(i) / factorial(i - r)
            cj = factorial(j) / factorial(j - r)
            g[i, j] = ci * cj / (i + j - 2 * r + 1)
    return g


_G = _snap_gram()
_ROWS0 = [_deriv_row(d, 0.0) for d in range(N_COEF)]
_ROWS1 = [_deriv_row(d, 1.0) for d in range(N_COEF)]
#: the coefficients of a segment from its end conditions in normalised time (position and
#: derivatives 1..r-1 at tau = 0, then at tau = 1), and the snap as a quadratic in those (its
#: entries are integers, exact in floating point: rounded from the exact product)
_FROM_ENDS = np.linalg.inv(np.array([*_ROWS0[:SNAP], *_ROWS1[:SNAP]]))
_END_SNAP = np.round(_FROM_ENDS.T @ _G @ _FROM_ENDS)
_END_ORDER = np.tile(np.arange(SNAP), 2)  # the derivative order of each end condition


@dataclass(frozen=True)
class PiecewisePolynomial:
    times: np.ndarray  # (M+1,) knot times, s
    coef: np.ndarray  # (M, N_COEF, dim) coefficients in normalised time per segment

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def evaluate(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        """d^order p / dt^order at times t (clamped to the knot span) -> (len(t), dim)."""
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), self.times[0], self.times[-1])
        seg = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        span = self.times[seg + 1] - self.times[seg]
        tau = (t - self.times[seg]) / span
        k = np.arange(N_COEF)
        fact = np.array([factorial(i) / factorial(i - order) if i >= order else 0.0 for i in k])
        powers = np.where(k >= order, tau[:, None] ** np.maximum(k - order, 0), 0.0) * fact
        vals = np.einsum("tk,tkd->td", powers, self.coef[seg])
        return vals / span[:, None] ** order

    def snap_cost(self) -> float:
        spans = np.diff(self.times)
        total = 0.0
        for i, T in enumerate(spans):
            a = self.coef[i]
            total += float(np.einsum("kd,kl,ld->", a, _G, a)) / T ** (2 * SNAP - 1)
        return total


def min_snap(
    waypoints: np.ndarray,
    times: np.ndarray,
    start_derivatives: np.ndarray | None = None,
    end_derivatives: np.ndarray | None = None,
) -> PiecewisePolynomial:
    """Minimum-snap trajectory through ``waypoints`` (M+1, dim) at strictly increasing ``times``.

    ``start_derivatives``/``end_derivatives``: (SNAP-1, dim) values of derivatives
    1..SNAP-1 in physical time at the ends; zeros (at rest) by default.
    """
    w = np.asarray(waypoints, dtype=float)
    t = np.asarray(times, dtype=float)
    if w.ndim != 2 or len(w) < 2:
        raise ValueError("min_snap needs at least two waypoints as an (M+1, dim) array")
    if t.shape != (len(w),):
        raise ValueError("min_snap needs one time per waypoint")
    spans = np.diff(t)
    if np.any(spans <= 0) or not np.all(np.isfinite(t)):
        raise ValueError("waypoint times must be finite and strictly increasing")
    m, dim = len(spans), w.shape[1]
    nb = SNAP - 1
    sd = np.zeros((nb, dim)) if start_derivatives is None else np.asarray(start_derivatives, float)
    ed = np.zeros((nb, dim)) if end_derivatives is None else np.asarray(end_derivatives, float)

    # per segment, the end conditions in normalised time are T^order x those in physical time
    scale = spans[:, None] ** _END_ORDER  # (m, 2 SNAP)
    cost = _END_SNAP * (scale[:, :, None] * scale[:, None, :]) / spans[:, None, None] ** (2 * SNAP - 1)
    # every waypoint's position and derivatives 1..r-1, SNAP values per waypoint; segment i's
    # end conditions are values SNAP i .. SNAP i + 2 SNAP - 1
    n = SNAP * (m + 1)
    ends = np.zeros((n, dim))
    ends[0::SNAP] = w
    ends[1:SNAP] = sd
    ends[n - nb:] = ed
    idx = SNAP * np.arange(m)[:, None] + np.arange(2 * SNAP)
    # the snap of all segments in the waypoint values: overlapping blocks, waypoint i's values
    # shared by segments i - 1 and i (added in that order)
    quad = np.zeros((m + 1, SNAP, m + 1, SNAP))
    at, nxt = np.arange(m), np.arange(1, m + 1)
    quad[at, :, at, :] = cost[:, :SNAP, :SNAP]
    quad[nxt, :, nxt, :] += cost[:, SNAP:, SNAP:]
    quad[at, :, nxt, :] = cost[:, :SNAP, SNAP:]
    quad[nxt, :, at, :] = cost[:, SNAP:, :SNAP]
    quad = quad.reshape(n, n)
    is_free = np.zeros(n, dtype=bool)
    is_free[SNAP:n - SNAP] = True
    is_free[SNAP:n - SNAP:SNAP] = False  # the interior derivatives; positions and ends are given
    if m > 1:
        free, given = np.flatnonzero(is_free), np.flatnonzero(~is_free)
        rows = quad[free]  # (rows, then columns: cheaper than one np.ix_ gather)
        ends[free] = np.linalg.solve(rows[:, free], -rows[:, given] @ ends[given])
    coef = np.einsum("kj,mjd->mkd", _FROM_ENDS, ends[idx] * scale[:, :, None])
    return PiecewisePolynomial(t.copy(), coef)
