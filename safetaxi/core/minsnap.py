"""Minimum-snap piecewise polynomials (SAFE-TAXI Sec. III-C, after Richter et al.).

Each axis is a piecewise polynomial with N_p = 8 coefficients per segment
(degree 7, basis 1, tau, ..., tau^7 on a normalised segment time tau in [0, 1])
through the waypoints at their times. We solve

    min_a  sum_i  int_{t_i}^{t_{i+1}} (d^r p / dt^r)^2 dt          (r = 4: snap)
    s.t.   p(t_i) = w_i,  p(t_{i+1}) = w_{i+1}          on every segment
           derivatives 1..r-1 continuous at interior waypoints
           derivatives 1..r-1 at both ends as given (default: at rest)

as one equality-constrained QP through its KKT system; both axes share the matrix. The
system is sparse (each constraint touches one or two neighbouring segments): above
:data:`DENSE_MAX_SEGMENTS` segments a sparse LU solves it in about linear time, where a
dense solve grows with the cube of the number of waypoints (40 segments: 1.1 against 6.9
ms). Up to it numpy's dense solve (24 segments: 2.4 ms, the sparse one 0.9 ms) keeps scipy
out of a companion, whose own routes are that short: importing scipy.sparse costs it
~0.2 s of CPU.
The optimum is C^(2r-2) at interior waypoints (its Euler-Lagrange condition), which the
tests check, but only C^(r-1) is imposed.
"""
from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np

N_COEF = 8  # N_p
SNAP = 4  # r
DENSE_MAX_SEGMENTS = 32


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
_G_ROW, _G_COL = np.nonzero(_G)
_ROWS0 = [_deriv_row(d, 0.0) for d in range(N_COEF)]
_ROWS1 = [_deriv_row(d, 1.0) for d in range(N_COEF)]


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

    nv = m * N_COEF
    # the equality constraints, one row each: (segment, coefficient row) terms and the value
    row_seg, row_vec, b_eq = [], [], []
    seg = np.arange(m)
    zero = np.zeros(dim)
    for ends, vec in ((w[:-1], _ROWS0[0]), (w[1:], _ROWS1[0])):  # through the waypoints
        row_seg.append(seg[:, None])
        row_vec.append(np.broadcast_to(vec, (m, 1, N_COEF)))
        b_eq.append(ends)
    for d in range(1, SNAP):  # continuity of derivatives 1..r-1 at interior waypoints, in physical time
        row_seg.append(np.column_stack([seg[:-1], seg[1:]]))
        row_vec.append(np.stack([_ROWS1[d] / spans[:-1, None] ** d, -_ROWS0[d] / spans[1:, None] ** d], axis=1))
        b_eq.append(np.broadcast_to(zero, (m - 1, dim)))
    for d in range(1, SNAP):  # derivatives 1..r-1 at both ends
        row_seg += [np.array([[0]]), np.array([[m - 1]])]
        row_vec += [(_ROWS0[d] / spans[0] ** d)[None, None], (_ROWS1[d] / spans[-1] ** d)[None, None]]
        b_eq += [sd[d - 1][None], ed[d - 1][None]]
    nc = sum(len(r) for r in row_seg)
    # the KKT system [[H, A^T], [A, 0]] is sparse (a band of segments): assembled as such
    base = (seg * N_COEF)[:, None]  # H: block diagonal
    ii, jj = [(base + _G_ROW).ravel()], [(base + _G_COL).ravel()]
    vv = [(2.0 * _G[_G_ROW, _G_COL] / spans[:, None] ** (2 * SNAP - 1)).ravel()]
    first = 0
    for segs, vecs in zip(row_seg, row_vec):
        rows = first + np.arange(len(segs))
        cols = segs[:, :, None] * N_COEF + np.arange(N_COEF)
        vals = np.broadcast_to(vecs, cols.shape)
        r_all = np.broadcast_to(rows[:, None, None], cols.shape)
        nz = vals != 0.0
        ii += [nv + r_all[nz], cols[nz]]
        jj += [cols[nz], nv + r_all[nz]]
        vv += [vals[nz], vals[nz]]
        first += len(segs)
    size = nv + nc
    entries = (np.concatenate(vv), (np.concatenate(ii), np.concatenate(jj)))
    rhs_full = np.zeros((nv + nc, dim))
    rhs_full[nv:] = np.concatenate(b_eq)
    if m <= DENSE_MAX_SEGMENTS:
        kkt = np.zeros((size, size))
        np.add.at(kkt, entries[1], entries[0])
        sol = np.linalg.solve(kkt, rhs_full)
    else:
        from scipy.sparse import csc_matrix
        from scipy.sparse.linalg import splu

        sol = splu(csc_matrix(entries, shape=(size, size))).solve(rhs_full)
    return PiecewisePolynomial(t.copy(), sol[:nv].reshape(m, N_COEF, dim))
