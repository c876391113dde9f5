"""Decentralized D-CBF MPC (SAFE-TAXI Sec. III-D, eq. (mpc)) and its solver.

Problem, for one aircraft with prediction horizon N:

    min_u  sum_{l=0}^{N-1} ||x_l - xbar_l||_Q^2 + ||u_l - u_{l-1}||_R^2  +  ||x_N - xbar_N||_P^2
    s.t.   x_0 = x(k),  x_{l+1} = f(x_l, u_l)                            (eq. (1))
           |phi_l| <= phi_max,  |beta_l| <= beta_max,  v_min <= v_{l+1} <= v_max
           h(x_{l+1}, o_{j,l+1}) - (1 - gamma) h(x_l, o_{j,l}) >= 0   for every obstacle j, l = 1..N-1
           h(x, o) = ||p - o||^2 - (r_j + d_safe)^2

u_{-1} is the input applied at the previous step. The D-CBF index range is the
paper's, l = 1..N-1 (see ``model.DCBF_FIRST_STEP`` for why not l = 0). Terminal ingredients: P = Q
and Gamma_i = { x : v_min <= v <= v_max }, the state constraint set itself.
Why: a stopping terminal set (v_N = 0) would make the D-CBF problem
infeasible whenever a moving obstacle is near, and the D-CBF constraints,
not the terminal set, carry the safety argument (forward invariance of each
C^j); N = 15 at 0.1 s covers a full stop from v_max at beta_max (1 s).

Solver: sequential quadratic programming on the single-shooting problem (same
optimum as the multiple-shooting one: the dynamics are eliminated exactly).
Each iteration evaluates X, dX/du, the cost, the curvature and the constraint
rows in compiled code (``mpc_functions``), builds the exact Hessian of the
Lagrangian (Gauss-Newton part plus the curvature of the dynamics weighted by
the cost residuals and the D-CBF multipliers), makes it positive definite when
it is not (``_convexify``: active-set augmentation, else Gauss-Newton), solves
the QP and steps with an l1-merit backtracking line search. Converged when
every constraint holds to ``feas_tol`` and either the QP step is below ``tol``,
or the stationarity residual (grad + A^T lambda = -H d with the QP's
multipliers) is below ``kkt_tol``, or a full step below ``accept_step`` was just
taken on an unchanged active set (Newton's quadratic convergence: the next step
would be O(|d|^2)): a KKT point of the problem above, the same optimum IPOPT
finds from the same start (checked in tests and in ``safetaxi bench mpc``). Warm
start: the previous plan, multipliers and active set, shifted by one step; a
braking guess when the first QP is infeasible.

Two implementations share ``SolverBase``: ``DcbfMpc`` here (the loop in Python,
QPs by DAQP: the reference implementation, and the one used without a C
compiler) and ``mpc_native.NativeDcbfMpc`` (the same loop in C with its own
QP solver: the controller's solver).

Safe when the solver is not: see ``MpcController.control``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from .model import DCBF_FIRST_STEP
from .mpc_functions import ParamLayout, mpc_functions

def _daqp():
    # DAQP and LAPACK (scipy.linalg, ~0.25 s to import) serve this Python SQP only: a companion
    # running the compiled one (mpc_native) starts without them
    import daqp

    return daqp


def _dpotrf():
    from scipy.linalg.lapack import dpotrf

    return dpotrf


SLOT_STEP = 4
_INF = 1e30  # DAQP's infinity
_FAR = 1e6  # m: where unused obstacle slots sit (their rows are not passed to the QP)
_RHO = 10.0  # weight of the active-set augmentation, relative to the Hessian's largest diagonal entry
_QP_PRIMAL_TOL = 1e-10  # DAQP's default (1e-6) would leave constraints violated beyond feas_tol


@dataclass(frozen=True)
class MpcParams:
    """The controller's parameters and their defaults. The metadata bounds every value for the
    files that set them (``safetaxi.files``: a scenario's and a companion's ``[controller]``)."""

    dt: float = field(default=0.1, metadata={"gt": 0, "le": 1, "unit": "s", "doc": "control period"})
    horizon: int = field(default=15, metadata={"ge": 1, "le": 200, "doc": "prediction horizon N (steps)"})
    gamma: float = field(default=0.1, metadata={"gt": 0, "le": 1, "doc": "D-CBF decay rate"})
    d_safe: float = field(default=0.35, metadata={
        "gt": 0, "le": 10, "unit": "m",
        "doc": "safety distance, measured from the aircraft's reference point: includes its own radius"})
    q: tuple[float, float, float, float] = field(default=(10.0, 10.0, 5.0, 5.0), metadata={
        "ge": 0, "le": 1e6, "doc": "state weights Q = diag(px, py, theta, v)"})
    r: tuple[float, float] = field(default=(0.01, 0.1), metadata={
        "gt": 0, "le": 1e6, "doc": "input-rate weights R = diag(phi, beta)"})
    p: tuple[float, float, float, float] | None = field(default=None, metadata={
        "ge": 0, "le": 1e6, "doc": "terminal weights P; absent: P = Q"})
    phi_max: float = field(default=math.pi / 6, metadata={"gt": 0, "lt": math.pi / 2, "unit": "rad",
                                                          "doc": "steering limit |phi|"})
    beta_max: float = field(default=1.0, metadata={"gt": 0, "le": 10, "unit": "m/s^2",
                                                   "doc": "acceleration limit |beta|"})
    v_min: float = field(default=0.0, metadata={"ge": 0, "le": 10, "unit": "m/s",
                                                "doc": "least speed (taxiing aircraft do not reverse)"})
    v_max: float = field(default=1.0, metadata={"gt": 0, "le": 10, "unit": "m/s", "doc": "greatest speed"})
    max_iter: int = field(default=60, metadata={  # the slowest converging solve in the benchmarks needed 50
        "ge": 1, "le": 200, "doc": "SQP iterations per solve at most"})
    tol: float = field(default=1e-6, metadata={"gt": 0, "le": 1,
                                               "doc": "QP step infinity norm at convergence (rad, m/s^2)"})
    accept_step: float = field(default=1e-4, metadata={
        "gt": 0, "le": 1, "doc": "a full step this small on a settled active set ends the iteration (rad, m/s^2)"})
    kkt_tol: float = field(default=1e-6, metadata={
        "gt": 0, "le": 1, "doc": "stationarity residual at convergence, relative to 1 + |grad|_inf"})
    feas_tol: float = field(default=1e-7, metadata={
        "gt": 0, "le": 1, "doc": "constraint violation at convergence (m^2 for D-CBF, m/s for v)"})
    deadline_s: float | None = field(default=None, metadata={
        "gt": 0, "le": 10, "unit": "s", "doc": "wall-clock budget per solve; None: no budget"})


class Status(str, Enum):
    OPTIMAL = "optimal"
    MAX_ITER = "max_iter"
    DEADLINE = "deadline"
    INFEASIBLE = "infeasible"
    ERROR = "error"


@dataclass
class SolveResult:
    status: Status
    u: np.ndarray  # (N, 2) plan
    x: np.ndarray  # (N+1, 4) predicted states
    iterations: int
    solve_ms: float
    cost: float
    multipliers: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (m, N - DCBF_FIRST_STEP)

    @property
    def ok(self) -> bool:
        return self.status is Status.OPTIMAL


def compiled_slots(capacity: int) -> int:
    """Obstacle slots compiled for a capacity: multiples of SLOT_STEP, so a handful of
    cached builds serve every capacity (unused slots are sliced off the QP)."""
    return max(SLOT_STEP, SLOT_STEP * math.ceil(max(capacity, 0) / SLOT_STEP))


class SolverBase:
    """What every implementation of the D-CBF MPC solver shares: the parameter vector
    (``mpc_functions.ParamLayout``), the obstacle selection, the warm start (plan,
    multipliers and active set, shifted one stage per call) and the bounds.

    ``capacity``: the most obstacles one solve takes (the compiled code has a
    slot for each); beyond it the nearest ``capacity`` are kept and the rest
    counted in ``truncated`` (they cannot reach the aircraft within a horizon
    when the capacity exceeds the bodies within v_max * N * dt plus their own
    travel). ``slots`` (>= capacity) is the compiled size.
    """

    def __init__(self, params: MpcParams, length: float, capacity: int, slots: int) -> None:
        if length <= 0:
            raise ValueError("aircraft length must be > 0")
        if capacity < 0:
            raise ValueError("capacity must be >= 0")
        self.params = params
        self.length = float(length)
        self.capacity = int(capacity)
        self.truncated = 0
        n = params.horizon
        self._nc = n - DCBF_FIRST_STEP  # D-CBF constraints per obstacle
        self._layout = ParamLayout(n, slots)
        self._sl = sl = self._layout.slices
        self._par = np.zeros(self._layout.size)
        q = np.asarray(params.q, float)
        p = q if params.p is None else np.asarray(params.p, float)
        wd = np.vstack([np.tile(q, (n, 1)), p])  # (N+1, 4) stage weights, terminal last
        rb = np.tile(np.asarray(params.r, float), n)
        self._par[sl["length"]] = self.length
        self._par[sl["dt"]] = params.dt
        self._par[sl["gamma"]] = params.gamma
        self._par[sl["wd"]] = wd.ravel()
        self._par[sl["rb"]] = rb
        self._par[sl["v_min"]] = params.v_min
        self._par[sl["v_max"]] = params.v_max
        self._par[sl["obs"]] = _FAR
        self._obs_view = self._par[sl["obs"]].reshape(slots, n + 1, 2)
        # sum ||u_l - u_{l-1}||_R^2 = (D u - d)^T diag(rb) (D u - d): its Hessian is constant.
        dmat = np.eye(2 * n) - np.eye(2 * n, k=-2)
        self._hess_r = 2.0 * dmat.T @ (rb[:, None] * dmat)
        self._gn_weights = 2.0 * wd.ravel()
        self._lb = np.tile([-params.phi_max, -params.beta_max], n)
        self._ub = -self._lb
        self._warm_u: np.ndarray | None = None
        self._warm_mu: np.ndarray | None = None
        self._warm_active: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the warm start (e.g. after a restart or a new reference)."""
        self._warm_u = None
        self._warm_mu = None
        self._warm_active = None

    def _prepare(self, x0, xref, u_prev, obstacles, radii) -> tuple[np.ndarray, int]:
        """Fills the parameter vector for one solve; returns (x0 on the reference's heading branch, m)."""
        p = self.params
        n = p.horizon
        sl = self._sl
        x0 = np.array(x0, dtype=float)
        xref = np.asarray(xref, dtype=float)
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, n + 1, 2)
        radii = np.asarray(radii, dtype=float).reshape(-1)
        if obstacles.shape[0] > self.capacity:
            self.truncated += 1
            nearest = np.argsort(np.linalg.norm(obstacles[:, 0] - x0[:2], axis=1))[: self.capacity]
            obstacles, radii = obstacles[nearest], radii[nearest]
        m = obstacles.shape[0]
        # Heading: put theta_0 on the reference's branch so the cost sees the true angle error.
        x0[2] = xref[0, 2] + math.remainder(x0[2] - xref[0, 2], 2 * math.pi)
        par = self._par
        par[sl["x0"]] = x0
        par[sl["xref"]] = xref.ravel()
        par[sl["u_prev"]] = u_prev
        self._obs_view[:m] = obstacles
        self._obs_view[m:] = _FAR
        rad2 = par[sl["rad2"]]
        rad2[:m] = (radii + p.d_safe) ** 2
        rad2[m:] = 0.0
        return x0, m

    def _begin(self, x0, xref, u_prev, obstacles, radii, deadline_s, max_iter):
        """Start of every ``solve``: the parameters, the budget, the warm multipliers in
        ``self._mu``. Returns (t_start, budget or None, iteration cap, x0, m)."""
        t_start = time.perf_counter()
        p = self.params
        budget = p.deadline_s if deadline_s is ... else deadline_s
        iters_cap = p.max_iter if max_iter is None else max_iter
        x0, m = self._prepare(x0, xref, u_prev, obstacles, radii)
        nc = self._nc
        self._mu[:] = 0.0
        if self._warm_mu is not None and self._warm_mu.shape == (m, nc):
            self._mu[: m * nc] = self._warm_mu.ravel()
        return t_start, budget, iters_cap, x0, m

    def _initial_guess(self) -> np.ndarray:
        """The last plan shifted by one step, its last input repeated (zeros without one)."""
        if self._warm_u is None:
            return np.zeros(2 * self.params.horizon)
        u = np.empty_like(self._warm_u)
        u[:-2] = self._warm_u[2:]
        u[-2:] = self._warm_u[-2:]
        return u

    def _shifted_active(self, m: int) -> np.ndarray:
        """The last solve's active set moved one stage on (bounds, speed rows, D-CBF rows)."""
        n, nc = self.params.horizon, self._nc
        out = np.zeros(3 * n + m * nc, dtype=bool)
        prev = self._warm_active
        if prev is None or prev.size != out.size:
            return out
        out[: 2 * n - 2] = prev[2: 2 * n]
        out[2 * n: 3 * n - 1] = prev[2 * n + 1: 3 * n]
        if m:
            rows = prev[3 * n:].reshape(m, nc)
            out[3 * n:].reshape(m, nc)[:, :-1] = rows[:, 1:]
        return out

    def _keep_warm(self, status: "Status", u: np.ndarray, mu: np.ndarray, active: np.ndarray) -> None:
        if status is Status.OPTIMAL:
            self._warm_u = u.copy()
            self._warm_mu = mu.copy()
            self._warm_active = active.astype(bool)
        else:
            self.reset()


class DcbfMpc(SolverBase):
    """One aircraft's D-CBF MPC solver, SQP loop in Python (the reference implementation;
    ``mpc_native.NativeDcbfMpc`` runs the same loop in C). Not thread-safe: it owns
    evaluation buffers.
    """

    def __init__(self, params: MpcParams, length: float, capacity: int = 8) -> None:
        slots = compiled_slots(capacity)
        super().__init__(params, length, capacity, slots)
        n = params.horizon
        self._qp, self._merit = mpc_functions(n, slots)
        self._u = np.zeros(2 * n)
        self._mu = np.zeros(slots * self._nc)
        self._cost = np.zeros(1)
        self._grad = np.zeros(2 * n)
        self._X = np.zeros(4 * (n + 1))
        self._JT = np.zeros((2 * n, 4 * (n + 1)))
        self._omega = np.zeros(4 * (n + 1))
        self._curv = np.zeros((2 * n, 2 * n))
        self._viol = np.zeros(1)
        self._a = np.zeros((n + slots * self._nc, 2 * n))
        self._lba = np.zeros(n + slots * self._nc)
        self._uba_v = np.zeros(n)
        self._m_cost = np.zeros(1)
        self._m_viol = np.zeros(1)
        self._bufs = []
        self._eval_qp = self._bind(
            self._qp,
            [self._u, self._par, self._mu],
            [self._cost, self._grad, self._X, self._JT, self._omega, self._curv, self._viol, self._a, self._lba, self._uba_v],
        )
        self._eval_merit = self._bind(self._merit, [self._u, self._par], [self._m_cost, self._m_viol])
        self._last_active = np.zeros(0, dtype=bool)

    def _bind(self, fn, ins, outs):
        buf, ev = fn.buffer()
        for i, a in enumerate(ins):
            buf.set_arg(i, memoryview(a.reshape(-1)))
        for i, a in enumerate(outs):
            buf.set_res(i, memoryview(a.reshape(-1)))
        self._bufs.append(buf)  # the evaluator reads through buf: keep it alive
        return ev

    def solve(
        self,
        x0: np.ndarray,
        xref: np.ndarray,
        u_prev: np.ndarray,
        obstacles: np.ndarray,
        radii: np.ndarray,
        deadline_s: float | None = ...,  # type: ignore[assignment]
        max_iter: int | None = None,
    ) -> SolveResult:
        """Solve from state x0 tracking xref (N+1, 4) around predicted obstacles (m, N+1, 2).

        ``radii`` are the obstacles' r_j; the constraint radius is r_j + d_safe.
        Never raises for numerical trouble: the status says what happened.
        """
        t_start, budget, iters_cap, x0, m = self._begin(x0, xref, u_prev, obstacles, radii, deadline_s, max_iter)
        n, nc = self.params.horizon, self._nc
        mu = self._mu
        u = self._initial_guess()
        status, u, it = self._sqp(u, self._shifted_active(m), m, t_start, budget, iters_cap)
        if status is Status.INFEASIBLE and it == 1:
            # The QP linearised at the guess had no solution; that says little about
            # the problem. Start once more from braking, which keeps the D-CBF rows
            # feasible whenever stopping can.
            mu[:] = 0.0
            none = np.zeros(3 * n + m * nc, dtype=bool)
            status, u, it2 = self._sqp(self._brake_guess(x0), none, m, t_start, budget, iters_cap - 1)
            it += it2
        self._u[:] = u
        self._eval_qp()  # predicted states and cost of the plan returned
        xs = self._X.reshape(n + 1, 4)
        self._keep_warm(status, u, mu[: m * nc].reshape(m, nc), self._last_active)
        return SolveResult(
            status=status,
            u=u.reshape(n, 2).copy(),
            x=xs.copy(),
            iterations=it,
            solve_ms=(time.perf_counter() - t_start) * 1e3,
            cost=float(self._cost[0]),
            multipliers=mu[: m * nc].reshape(m, nc).copy(),
        )

    def _sqp(self, u, active, m, t_start, budget, iters_cap):
        """SQP iterations from u and a guess of the active set; multipliers in self._mu.

        Returns (status, u, iterations); the last QP's active set is left in
        ``self._last_active``.
        """
        p = self.params
        n, nc = p.horizon, self._nc
        mu = self._mu
        nu = 10.0  # l1 merit penalty, raised with the multipliers
        status = Status.MAX_ITER
        n_rows = n + m * nc
        sense = np.zeros(2 * n + n_rows, dtype=np.int32)
        lower = np.empty(2 * n + n_rows)
        upper = np.full(2 * n + n_rows, _INF)  # D-CBF rows: no upper bound
        it = 0
        try:
            for it in range(1, iters_cap + 1):
                if budget is not None and time.perf_counter() - t_start > budget:
                    status = Status.DEADLINE
                    break
                self._u[:] = u
                self._eval_qp()
                cost = float(self._cost[0])
                viol = float(self._viol[0])
                grad = self._grad
                a_mat = self._a[:n_rows]
                upper[: 2 * n] = self._ub - u
                lower[: 2 * n] = self._lb - u
                upper[2 * n: 3 * n] = self._uba_v
                lower[2 * n:] = self._lba[:n_rows]
                hess = (self._JT * self._omega) @ self._JT.T + self._hess_r + self._curv
                hess = _convexify(hess, a_mat, active, self._JT, self._gn_weights, self._hess_r)
                sense[:] = active  # DAQP_WARM (1): start DAQP from the last active set
                d, _, flag, info = _daqp().solve(hess, grad, a_mat, upper, lower, sense, primal_tol=_QP_PRIMAL_TOL)
                if flag != 1:
                    status = Status.INFEASIBLE if flag == -1 else Status.ERROR
                    break
                lam = info["lam"]
                new_active = lam != 0.0
                settled = not (new_active != active).any()
                active = new_active
                mu_qp = -lam[3 * n:]
                # KKT at u with the QP's multipliers: stationarity residual grad + A^T lam = -H d.
                step_norm = float(np.abs(d).max())
                converged = step_norm <= p.tol or (
                    step_norm <= 1e-2 and float(np.abs(hess @ d).max()) <= p.kkt_tol * (1.0 + float(np.abs(grad).max()))
                )
                if viol <= p.feas_tol and converged:
                    mu[: m * nc] = mu_qp
                    status = Status.OPTIMAL
                    break
                # l1 merit line search.
                nu = max(nu, 1.1 * float(np.abs(lam[2 * n:]).max()) + 1.0)
                merit0 = cost + nu * viol
                slope = min(float(grad @ d) - nu * viol, 0.0)
                alpha = 1.0
                for _ in range(12):
                    u_try = np.minimum(np.maximum(u + alpha * d, self._lb), self._ub)
                    self._u[:] = u_try
                    self._eval_merit()
                    if self._m_cost[0] + nu * self._m_viol[0] <= merit0 + 1e-4 * alpha * slope + 1e-12 * max(1.0, abs(merit0)):
                        break
                    alpha *= 0.5
                u = u_try
                mu[: m * nc] += alpha * (mu_qp - mu[: m * nc])
                # A full step this small on an unchanged active set is inside the region of
                # quadratic convergence: the next step would be O(|d|^2), far below tol.
                if alpha == 1.0 and settled and step_norm <= p.accept_step and self._m_viol[0] <= p.feas_tol:
                    status = Status.OPTIMAL
                    break
        except (np.linalg.LinAlgError, ValueError, FloatingPointError, RuntimeError):
            status = Status.ERROR
        self._last_active = active
        return status, u, it

    def _brake_guess(self, x0: np.ndarray) -> np.ndarray:
        """Inputs that stop as fast as the limits allow, rudder centred."""
        p = self.params
        u = np.zeros(2 * p.horizon)
        v = float(x0[3])
        for k in range(p.horizon):
            beta = -min(p.beta_max, max(v - p.v_min, 0.0) / p.dt)
            u[2 * k + 1] = beta
            v += p.dt * beta
        return u


def _convexify(hess, a_mat, active, jt, gn_weights, hess_r) -> np.ndarray:
    """A positive-definite QP Hessian that keeps the exact one's step where it can.

    The exact Lagrangian Hessian is often indefinite only across directions the
    active constraints pin (e.g. rudder x throttle cross terms once v = 0 is
    active), while the reduced Hessian on their null space is positive definite.
    Adding rho * (sum of a a^T over the previous QP's active constraints) leaves
    the QP step unchanged while that active set holds, so the exact-Hessian step
    and its fast local convergence survive. Failing that (no active set yet, or
    a reduced Hessian that is not positive definite), the Gauss-Newton Hessian
    J^T diag(2 W) J + R-part, positive definite by the input-increment weights.
    """
    _, info = _dpotrf()(hess)
    if info == 0:
        return hess
    n = hess.shape[0]
    if active.any():
        scale = max(1.0, float(np.abs(np.diag(hess)).max()))
        rows = a_mat[active[n:]]
        aug = hess + _RHO * scale * (rows.T @ rows)
        aug[np.diag_indices(n)] += _RHO * scale * active[:n]
        _, info = _dpotrf()(aug)
        if info == 0:
            return aug
    return (jt * gn_weights) @ jt.T + hess_r
