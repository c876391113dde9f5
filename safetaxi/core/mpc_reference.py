"""Reference and baseline solvers for the D-CBF MPC problem of ``mpc.py`` (SAFE-TAXI Sec. III-D).

All three solve exactly the problem stated in the docstring of ``safetaxi.core.mpc``:

    min  sum_{l=0}^{N-1} ||x_l - xbar_l||_Q^2 + ||u_l - u_{l-1}||_R^2  +  ||x_N - xbar_N||_P^2
    s.t. x_0 = x(k),  x_{l+1} = x_l + dt [v cos th, v sin th, v/L tan phi, beta]
         |phi_l| <= phi_max, |beta_l| <= beta_max, v_min <= v_{l+1} <= v_max       (l = 0..N-1)
         h(x_{l+1}, o_{j,l+1}) - (1 - gamma) h(x_l, o_{j,l}) >= 0                  (l = 1..N-1, all j; model.DCBF_FIRST_STEP)
         h(x, o) = ||p - o||^2 - (r_j + d_safe)^2

with u_{-1} = u_prev, P = Q unless ``MpcParams.p`` is set, and theta_0 first moved by a
multiple of 2 pi to the branch nearest xref[0, 2] (as ``DcbfMpc`` does). The reported
``cost`` is this objective evaluated on a rollout of the returned inputs, the constant
x_0 term included, i.e. the same number ``DcbfMpc`` reports.

Each solver is built once per (MpcParams, length, number of obstacles m); x0, xref,
u_prev, the obstacle predictions (m, N+1, 2) and the radii (m,) are NLP parameters
(or, for fixed initial values, variable bounds), so repeated solves never rebuild.
Interface of every solver:

    solve(x0, xref, u_prev, obstacles, radii) -> BaselineResult(u (N, 2), ok, solve_ms, cost, ...)

``solve_ms`` is wall-clock time of the whole ``solve`` call (argument packing, the
solver, unpacking), measured with ``time.perf_counter``.

Solvers
-------
``IpoptReference`` -- the optimality reference.
    ``casadi.nlpsol`` with IPOPT (MUMPS), SX expressions expanded, exact Hessian of the
    Lagrangian. Multiple shooting: variables [u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N],
    x_0 a parameter, dynamics as equality rows, D-CBF rows h(x_{l+1}) - (1-gamma) h(x_l),
    input and speed limits as variable bounds. Options: tol = 1e-10,
    constr_viol_tol = dual_inf_tol = compl_inf_tol = 1e-10, acceptable termination off
    (acceptable_iter = 0), bound_relax_factor = 0 (bounds honoured exactly),
    max_iter = 3000, print_level 0. Initial guess: the given ``u_guess`` (N, 2), else
    u = 0, and the states of its rollout (dynamically feasible, possibly D-CBF
    infeasible). ``ok`` only when IPOPT returns ``Solve_Succeeded``.

``OptiIpoptDefault`` -- what the paper most likely ran.
    ``casadi.Opti``: X (4, N+1) and U (2, N) variables (multiple shooting, X[:, 0] == x0
    as a constraint), every datum an ``opti.parameter``, the D-CBF in the states,
    ``opti.solver("ipopt", {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"})``
    (IPOPT defaults otherwise: tol 1e-8, acceptable termination on, limited printing
    only), initial guess zeros for X and U at every solve (Opti's default; no warm
    start). ``ok`` is IPOPT's success flag (Solve_Succeeded or
    Solved_To_Acceptable_Level); ``status`` holds the return status.

``FatropWarm`` -- the fastest CasADi configuration of REFERENCE.md.
    ``casadi.nlpsol(..., "fatrop")`` (fatrop is in the casadi wheel), exact Hessian,
    ``structure_detection = "manual"``. Stage-wise transcription with the augmented
    state s_k = [x_k; u_{k-1}] (6) and control u_k (2): variables
    [s_0, u_0, s_1, u_1, ..., s_{N-1}, u_{N-1}, s_N], so the input-increment cost
    ||u_k - u_{k-1}||_R^2 is a stage-k term and the Hessian is block diagonal per stage
    (with plain x_k the increments would couple u_{k-1} and u_k across stages, which
    fatrop's per-stage Hessian blocks cannot hold). Rows in stage order: for
    k = 0..N-1, first the gap-closing rows s_{k+1} - F(s_k, u_k) = 0 (F = [f(x_k, u_k); u_k]),
    then the m D-CBF rows written in stage-k variables only,
    h(f(x_k, u_k), o_{k+1}) - (1-gamma) h(x_k, o_k) >= 0. s_0 = [x0; u_prev] is fixed
    by equal bounds; input and speed limits are variable bounds (nx = 6 for all
    stages, nu = [2]*N + [0], ng = [m]*N + [0]). fatrop options: tol = 1e-6 (1e-8
    stalls near the optimum, REFERENCE.md), print_level 0, mu_init = 1e-2, max_iter
    200. Warm start: the previous solution shifted by one step (s_k <- s_{k+1},
    u_k <- u_{k+1}, last input repeated, last state rolled out), s_0 replaced by the
    new [x0; u_prev]. Primal only: CasADi 3.8.2's fatrop interface reads only the
    primal initial guess (it creates and destroys the fatrop solver inside every call,
    lam_x0/lam_g0 are not forwarded), so no dual warm start is possible. When a
    warm-started solve fails it is retried once from the cold guess inside the same
    ``solve`` (time included, ``retried`` set); a failure after that is reported as
    ``ok = False`` and the next solve starts cold.

``baseline_solvers(params, length, m)`` returns the two benchmark baselines
{"ipopt_default": OptiIpoptDefault, "fatrop_warm": FatropWarm}.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .model import DCBF_FIRST_STEP, dcbf
from .mpc import MpcParams

__all__ = [
    "BaselineResult",
    "IpoptReference",
    "OptiIpoptDefault",
    "FatropWarm",
    "baseline_solvers",
    "rollout",
    "objective",
    "dcbf_values",
]


@dataclass
class BaselineResult:
    u: np.ndarray  # (N, 2)
    ok: bool
    solve_ms: float
    cost: float
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # (N+1, 4) rollout of u
    status: str = ""
    iterations: int = -1
    retried: bool = False


# ---------------------------------------------------------------------------------------------
# numpy helpers (also used by the tests' cross-checks)


def wrap_heading(x0: np.ndarray, xref: np.ndarray) -> np.ndarray:
    """x0 with theta moved by a multiple of 2 pi to the branch nearest xref[0, 2]."""
    x0 = np.asarray(x0, dtype=float).copy()
    x0[2] = xref[0, 2] + math.remainder(x0[2] - xref[0, 2], 2 * math.pi)
    return x0


def rollout(params: MpcParams, length: float, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """States x_0..x_N of eq. (1) for inputs u (N, 2)."""
    u = np.asarray(u, dtype=float).reshape(-1, 2)
    xs = np.empty((u.shape[0] + 1, 4))
    xs[0] = x0
    dt = params.dt
    for k, (phi, beta) in enumerate(u):
        px, py, th, v = xs[k]
        xs[k + 1] = (px + dt * v * math.cos(th), py + dt * v * math.sin(th), th + dt * v / length * math.tan(phi), v + dt * beta)
    return xs


def _weights(params: MpcParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = np.asarray(params.q, dtype=float)
    p = q if params.p is None else np.asarray(params.p, dtype=float)
    return q, p, np.asarray(params.r, dtype=float)


def objective(params: MpcParams, xs: np.ndarray, u: np.ndarray, xref: np.ndarray, u_prev: np.ndarray) -> float:
    """The MPC objective of states xs (N+1, 4) and inputs u (N, 2), x_0 term included."""
    q, p, r = _weights(params)
    e = xs - xref
    du = np.diff(np.vstack([np.asarray(u_prev, dtype=float).reshape(1, 2), u]), axis=0)
    return float(np.sum(e[:-1] ** 2 * q) + np.sum(e[-1] ** 2 * p) + np.sum(du**2 * r))


def dcbf_values(params: MpcParams, xs: np.ndarray, obstacles: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """D-CBF constraint values (m, N - DCBF_FIRST_STEP): h(x_{l+1}, o_{l+1}) - (1 - gamma) h(x_l, o_l); safe when >= 0."""
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, xs.shape[0], 2)
    rad2 = (np.asarray(radii, dtype=float).reshape(-1) + params.d_safe) ** 2
    d = xs[None, :, :2] - obstacles
    h = np.sum(d * d, axis=2) - rad2[:, None]
    return dcbf(h, params.gamma)


def _prepare(params: MpcParams, m: int, x0, xref, u_prev, obstacles, radii):
    n = params.horizon
    xref = np.asarray(xref, dtype=float).reshape(n + 1, 4)
    x0 = wrap_heading(np.asarray(x0, dtype=float).reshape(4), xref)
    u_prev = np.asarray(u_prev, dtype=float).reshape(2)
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, n + 1, 2)
    radii = np.asarray(radii, dtype=float).reshape(-1)
    if obstacles.shape[0] != m or radii.shape[0] != m:
        raise ValueError(f"solver built for {m} obstacles, got {obstacles.shape[0]} predictions and {radii.shape[0]} radii")
    return x0, xref, u_prev, obstacles, radii


def _result(params, length, x0, xref, u_prev, u, ok, t0, status, iterations, retried=False) -> BaselineResult:
    u = np.asarray(u, dtype=float).reshape(params.horizon, 2)
    xs = rollout(params, length, x0, u)
    return BaselineResult(
        u=u,
        ok=bool(ok),
        solve_ms=(time.perf_counter() - t0) * 1e3,
        cost=objective(params, xs, u, xref, u_prev),
        x=xs,
        status=str(status),
        iterations=int(iterations),
        retried=retried,
    )


# ---------------------------------------------------------------------------------------------
# symbolic pieces


def _f(x, u, dt: float, length: float):
    th, v = x[2], x[3]
    return x + dt * ca.vertcat(v * ca.cos(th), v * ca.sin(th), v / length * ca.tan(u[0]), u[1])


def _h(x, o, rad2):
    d = x[:2] - o
    return ca.dot(d, d) - rad2


class IpoptReference:
    """Tight-tolerance IPOPT on the multiple-shooting problem: the optimality reference."""

    def __init__(self, params: MpcParams, length: float, m: int) -> None:
        self.params, self.length, self.m = params, float(length), int(m)
        n, dt, g = params.horizon, params.dt, params.gamma
        q, pw, r = (ca.DM(w) for w in _weights(params))
        # Parameters: x0, xref, u_prev, obstacles (j, l, xy), radii.
        self._np = 4 + 4 * (n + 1) + 2 + 2 * (n + 1) * m + m
        par = ca.SX.sym("p", self._np)
        x0 = par[0:4]
        xref = ca.reshape(par[4: 4 + 4 * (n + 1)], 4, n + 1)
        k = 4 + 4 * (n + 1)
        u_prev = par[k: k + 2]
        k += 2
        obs = ca.reshape(par[k: k + 2 * (n + 1) * m], 2, (n + 1) * m)  # column l + (n+1) j
        k += 2 * (n + 1) * m
        rad2 = (par[k: k + m] + params.d_safe) ** 2

        us = [ca.SX.sym(f"u{l}", 2) for l in range(n)]
        xs = [x0] + [ca.SX.sym(f"x{l}", 4) for l in range(1, n + 1)]
        w, lbw, ubw, g_rows, lbg, ubg = [], [], [], [], [], []
        cost = 0
        u_last = u_prev
        for l in range(n):
            e = xs[l] - xref[:, l]
            cost += ca.dot(q * e, e) + ca.dot(r * (us[l] - u_last), us[l] - u_last)
            u_last = us[l]
            w += [us[l], xs[l + 1]]
            lbw += [-params.phi_max, -params.beta_max, -np.inf, -np.inf, -np.inf, params.v_min]
            ubw += [params.phi_max, params.beta_max, np.inf, np.inf, np.inf, params.v_max]
            g_rows.append(xs[l + 1] - _f(xs[l], us[l], dt, self.length))
            lbg += [0.0] * 4
            ubg += [0.0] * 4
            for j in range(m if l >= DCBF_FIRST_STEP else 0):
                o_l = obs[:, j * (n + 1) + l]
                o_n = obs[:, j * (n + 1) + l + 1]
                g_rows.append(_h(xs[l + 1], o_n, rad2[j]) - (1 - g) * _h(xs[l], o_l, rad2[j]))
                lbg.append(0.0)
                ubg.append(np.inf)
        e = xs[n] - xref[:, n]
        cost += ca.dot(pw * e, e)
        opts = {
            "expand": True,
            "print_time": False,
            "ipopt": {
                "tol": 1e-10,
                "constr_viol_tol": 1e-10,
                "dual_inf_tol": 1e-10,
                "compl_inf_tol": 1e-10,
                "acceptable_iter": 0,
                "bound_relax_factor": 0.0,
                "max_iter": 3000,
                "print_level": 0,
                "sb": "yes",
                "hessian_approximation": "exact",
            },
        }
        self._solver = ca.nlpsol("ipopt_reference", "ipopt", {"x": ca.vertcat(*w), "p": par, "f": cost, "g": ca.vertcat(*g_rows)}, opts)
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)

    def solve(self, x0, xref, u_prev, obstacles, radii, u_guess: np.ndarray | None = None) -> BaselineResult:
        t0 = time.perf_counter()
        p, n = self.params, self.params.horizon
        x0, xref, u_prev, obstacles, radii = _prepare(p, self.m, x0, xref, u_prev, obstacles, radii)
        # obstacles (m, N+1, 2) -> columns l + (n+1) j of a 2 x (N+1)m matrix, column-major.
        par = np.concatenate([x0, xref.ravel(), u_prev, obstacles.reshape(-1), radii])
        ug = np.zeros((n, 2)) if u_guess is None else np.clip(np.asarray(u_guess, float).reshape(n, 2),
                                                                [-p.phi_max, -p.beta_max], [p.phi_max, p.beta_max])
        xg = rollout(p, self.length, x0, ug)
        xg[1:, 3] = np.clip(xg[1:, 3], p.v_min, p.v_max)
        w0 = np.hstack([ug, xg[1:]]).ravel()
        sol = self._solver(x0=w0, p=par, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
        stats = self._solver.stats()
        status = stats.get("return_status", "")
        u = np.asarray(sol["x"]).reshape(n, 6)[:, :2]
        return _result(p, self.length, x0, xref, u_prev, u, status == "Solve_Succeeded", t0, status, stats.get("iter_count", -1))


class OptiIpoptDefault:
    """casadi.Opti + IPOPT with default options, zero initial guess each solve (the paper's likely set-up)."""

    def __init__(self, params: MpcParams, length: float, m: int) -> None:
        self.params, self.length, self.m = params, float(length), int(m)
        n, dt, g = params.horizon, params.dt, params.gamma
        q, pw, r = (ca.DM(w) for w in _weights(params))
        opti = ca.Opti()
        X = opti.variable(4, n + 1)
        U = opti.variable(2, n)
        self._x0 = opti.parameter(4)
        self._xref = opti.parameter(4, n + 1)
        self._uprev = opti.parameter(2)
        self._obs = [opti.parameter(2, n + 1) for _ in range(m)]
        self._rad = opti.parameter(m) if m else None
        cost = 0
        for l in range(n):
            e = X[:, l] - self._xref[:, l]
            du = U[:, l] - (self._uprev if l == 0 else U[:, l - 1])
            cost += ca.dot(q * e, e) + ca.dot(r * du, du)
        e = X[:, n] - self._xref[:, n]
        cost += ca.dot(pw * e, e)
        opti.minimize(cost)
        opti.subject_to(X[:, 0] == self._x0)
        for l in range(n):
            opti.subject_to(X[:, l + 1] == _f(X[:, l], U[:, l], dt, self.length))
        opti.subject_to(opti.bounded(-params.phi_max, U[0, :], params.phi_max))
        opti.subject_to(opti.bounded(-params.beta_max, U[1, :], params.beta_max))
        opti.subject_to(opti.bounded(params.v_min, X[3, 1:], params.v_max))
        for j in range(m):
            rad2 = (self._rad[j] + params.d_safe) ** 2
            for l in range(DCBF_FIRST_STEP, n):
                opti.subject_to(
                    _h(X[:, l + 1], self._obs[j][:, l + 1], rad2) - (1 - g) * _h(X[:, l], self._obs[j][:, l], rad2) >= 0
                )
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self._opti, self._X, self._U = opti, X, U

    def solve(self, x0, xref, u_prev, obstacles, radii) -> BaselineResult:
        t0 = time.perf_counter()
        p, opti = self.params, self._opti
        x0, xref, u_prev, obstacles, radii = _prepare(p, self.m, x0, xref, u_prev, obstacles, radii)
        opti.set_value(self._x0, x0)
        opti.set_value(self._xref, xref.T)
        opti.set_value(self._uprev, u_prev)
        for j in range(self.m):
            opti.set_value(self._obs[j], obstacles[j].T)
        if self.m:
            opti.set_value(self._rad, radii)
        opti.set_initial(self._X, 0)
        opti.set_initial(self._U, 0)
        try:
            sol = opti.solve()
            u = np.asarray(sol.value(self._U)).reshape(2, -1).T
        except RuntimeError:
            u = np.asarray(opti.debug.value(self._U)).reshape(2, -1).T
        stats = opti.stats()
        return _result(p, self.length, x0, xref, u_prev, u, stats.get("success", False), t0,
                       stats.get("return_status", ""), stats.get("iter_count", -1))


class FatropWarm:
    """fatrop on a stage-wise transcription (s_k = [x_k; u_{k-1}]), primal warm start by shifting."""

    NS = 6  # augmented state [px, py, theta, v, phi_{k-1}, beta_{k-1}]

    def __init__(self, params: MpcParams, length: float, m: int, tol: float = 1e-6, mu_init: float = 1e-2) -> None:
        self.params, self.length, self.m = params, float(length), int(m)
        n, dt, g, ns = params.horizon, params.dt, params.gamma, self.NS
        q, pw, r = (ca.DM(w) for w in _weights(params))
        self._np = 4 * (n + 1) + 2 * (n + 1) * m + m
        par = ca.SX.sym("p", self._np)
        xref = ca.reshape(par[: 4 * (n + 1)], 4, n + 1)
        k = 4 * (n + 1)
        obs = ca.reshape(par[k: k + 2 * (n + 1) * m], 2, (n + 1) * m)
        k += 2 * (n + 1) * m
        rad2 = (par[k: k + m] + params.d_safe) ** 2

        s = [ca.SX.sym(f"s{l}", ns) for l in range(n + 1)]
        u = [ca.SX.sym(f"u{l}", 2) for l in range(n)]
        w, rows, lbg, ubg = [], [], [], []
        lbw, ubw = [], []
        cost = 0
        for l in range(n):
            x_l, x_next = s[l][:4], _f(s[l][:4], u[l], dt, self.length)
            e = x_l - xref[:, l]
            du = u[l] - s[l][4:]
            cost += ca.dot(q * e, e) + ca.dot(r * du, du)
            w += [s[l], u[l]]
            vlo, vhi = (params.v_min, params.v_max) if l > 0 else (-np.inf, np.inf)  # s_0 bounds set per solve
            lbw += [-np.inf] * 3 + [vlo] + [-np.inf] * 2 + [-params.phi_max, -params.beta_max]
            ubw += [np.inf] * 3 + [vhi] + [np.inf] * 2 + [params.phi_max, params.beta_max]
            rows.append(s[l + 1] - ca.vertcat(x_next, u[l]))  # gap closing: s_{k+1} - F(s_k, u_k)
            lbg += [0.0] * ns
            ubg += [0.0] * ns
            for j in range(m if l >= DCBF_FIRST_STEP else 0):
                o_l = obs[:, j * (n + 1) + l]
                o_n = obs[:, j * (n + 1) + l + 1]
                rows.append(_h(x_next, o_n, rad2[j]) - (1 - g) * _h(x_l, o_l, rad2[j]))
                lbg.append(0.0)
                ubg.append(np.inf)
        w.append(s[n])
        lbw += [-np.inf] * 3 + [params.v_min] + [-np.inf] * 2
        ubw += [np.inf] * 3 + [params.v_max] + [np.inf] * 2
        e = s[n][:4] - xref[:, n]
        cost += ca.dot(pw * e, e)
        opts = {
            "expand": True,
            "print_time": False,
            "structure_detection": "manual",
            "N": n,
            "nx": [ns] * (n + 1),
            "nu": [2] * n + [0],
            "ng": [m if l >= DCBF_FIRST_STEP else 0 for l in range(n)] + [0],
            "fatrop": {"tol": tol, "print_level": 0, "mu_init": mu_init, "max_iter": 200},
        }
        self._solver = ca.nlpsol("fatrop_warm", "fatrop", {"x": ca.vertcat(*w), "p": par, "f": cost, "g": ca.vertcat(*rows)}, opts)
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._nw = self._lbw.size
        self._warm: np.ndarray | None = None  # previous solution, (N+1) x 8 with u_N slot unused

    def reset(self) -> None:
        self._warm = None

    def _cold_guess(self, x0, u_prev) -> np.ndarray:
        p, n = self.params, self.params.horizon
        z = np.zeros((n + 1, 8))
        xs = rollout(p, self.length, x0, np.zeros((n, 2)))
        xs[1:, 3] = np.clip(xs[1:, 3], p.v_min, p.v_max)
        z[:, :4] = xs
        z[0, 4:6] = u_prev
        return z

    def _shifted_guess(self, x0, u_prev) -> np.ndarray:
        n = self.params.horizon
        z = np.empty_like(self._warm)
        z[:n] = self._warm[1:]
        z[n - 1, 6:8] = self._warm[n - 1, 6:8]  # repeat the last input
        z[n, :4] = rollout(self.params, self.length, z[n - 1, :4], z[n - 1, 6:8][None])[1]
        z[n, 4:6] = z[n - 1, 6:8]
        z[n, 6:8] = 0.0
        z[0, :4] = x0
        z[0, 4:6] = u_prev
        return z

    def _run(self, z, par, lbw, ubw):
        sol = self._solver(x0=z.ravel()[: self._nw], p=par, lbx=lbw, ubx=ubw, lbg=self._lbg, ubg=self._ubg)
        stats = self._solver.stats()
        zz = np.zeros((self.params.horizon + 1) * 8)
        zz[: self._nw] = np.asarray(sol["x"]).ravel()
        return zz.reshape(-1, 8), bool(stats.get("success", False)), stats.get("return_status", ""), stats.get("iter_count", -1)

    def solve(self, x0, xref, u_prev, obstacles, radii) -> BaselineResult:
        t0 = time.perf_counter()
        p, n = self.params, self.params.horizon
        x0, xref, u_prev, obstacles, radii = _prepare(p, self.m, x0, xref, u_prev, obstacles, radii)
        par = np.concatenate([xref.ravel(), obstacles.reshape(-1), radii])
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        lbw[:4] = ubw[:4] = x0
        lbw[4:6] = ubw[4:6] = u_prev
        warm = self._warm is not None
        z0 = self._shifted_guess(x0, u_prev) if warm else self._cold_guess(x0, u_prev)
        z, ok, status, iters = self._run(z0, par, lbw, ubw)
        retried = False
        if not ok and warm:
            retried = True
            z, ok, status, iters2 = self._run(self._cold_guess(x0, u_prev), par, lbw, ubw)
            iters = iters + iters2 if iters >= 0 and iters2 >= 0 else iters2
        self._warm = z.copy() if ok else None
        u = z[:n, 6:8]
        return _result(p, self.length, x0, xref, u_prev, u, ok, t0, status, iters, retried)


def baseline_solvers(params: MpcParams, length: float, m: int) -> dict[str, object]:
    """The benchmark baselines: the paper's likely set-up and the best CasADi one (see module docstring)."""
    return {"ipopt_default": OptiIpoptDefault(params, length, m), "fatrop_warm": FatropWarm(params, length, m)}
