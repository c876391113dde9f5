"""The MPC's numerics as CasADi functions, built once per (horizon, obstacle capacity) and compiled once.

Single shooting: the decision variable is the input sequence
u = [phi_0, beta_0, ..., phi_{N-1}, beta_{N-1}] and the states follow from
eq. (1). Two functions carry everything the SQP iteration needs:

* ``qp(u, par, mu) -> (cost, grad, X, JT, omega, curv, viol, A, lbA, ubA_v)``:
  what the QP in the step d at u needs. X = [x_0 .. x_N], JT = (dX/du)^T; the
  exact Hessian of the Lagrangian cost - mu^T c (mu: D-CBF multipliers) is
  JT diag(omega) JT^T + curv + the constant input-increment part, a dense
  product the solver forms with BLAS (expanded here it would bloat the
  generated code). A holds the constraint rows (speeds v_1..v_N, then the
  D-CBF rows obstacle by obstacle), lbA their lower bounds, ubA_v the speed
  rows' upper bounds (the D-CBF rows have none).
* ``merit(u, par) -> (cost, viol)`` for the line search; viol is the l1 norm
  of the constraint violation.

``par`` packs x0, L, dt, gamma, x_bar (N+1 x 4), u_prev, the stage weights,
obstacle predictions (capacity x (N+1) x 2) and their squared constraint
radii; the layout is ``ParamLayout``. Unused obstacle slots have their rows
sliced off by the solver.

The functions are generated as C, compiled with the system C compiler (-O3)
and cached by the hash of the generated source under ``$SAFETAXI_CACHE``
(default ``~/.cache/safetaxi``); without a compiler CasADi's virtual machine
evaluates the same expressions, slower, with identical results.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

from .model import DCBF_FIRST_STEP, dcbf

if TYPE_CHECKING:
    import casadi as ca


@dataclass(frozen=True)
class ParamLayout:
    horizon: int
    capacity: int

    @property
    def slices(self) -> dict[str, slice]:
        n, m = self.horizon, self.capacity
        sizes = [("x0", 4), ("length", 1), ("dt", 1), ("gamma", 1), ("xref", 4 * (n + 1)), ("u_prev", 2),
                 ("wd", 4 * (n + 1)), ("rb", 2 * n), ("v_min", 1), ("v_max", 1), ("obs", 2 * (n + 1) * m), ("rad2", m)]
        out, k = {}, 0
        for name, size in sizes:
            out[name] = slice(k, k + size)
            k += size
        return out

    @property
    def size(self) -> int:
        return max(s.stop for s in self.slices.values())


def _symbolic(layout: ParamLayout) -> tuple[ca.Function, ca.Function]:
    import casadi as ca  # here, not at the top: a companion with its compiled solver cached never needs it

    n, m = layout.horizon, layout.capacity
    sl = layout.slices
    u = ca.SX.sym("u", 2 * n)
    par = ca.SX.sym("par", layout.size)
    nc = n - DCBF_FIRST_STEP  # D-CBF constraints per obstacle
    mu = ca.SX.sym("mu", m * nc)
    x0 = par[sl["x0"]]
    length, dt, gamma = par[sl["length"]], par[sl["dt"]], par[sl["gamma"]]
    xref = ca.reshape(par[sl["xref"]], 4, n + 1)
    u_prev = par[sl["u_prev"]]
    wd = ca.reshape(par[sl["wd"]], 4, n + 1)
    rb = par[sl["rb"]]
    v_min, v_max = par[sl["v_min"]], par[sl["v_max"]]
    obs = ca.reshape(par[sl["obs"]], 2, (n + 1) * m)  # column l + (n+1) j = obstacle j at step l
    rad2 = par[sl["rad2"]]

    x = x0
    xs = [x]
    for k in range(n):
        th, v = x[2], x[3]
        x = x + dt * ca.vertcat(v * ca.cos(th), v * ca.sin(th), v / length * ca.tan(u[2 * k]), u[2 * k + 1])
        xs.append(x)
    big_x = ca.horzcat(*xs)  # 4 x (N+1)
    e = big_x - xref
    du = u - ca.vertcat(u_prev, u[: 2 * n - 2])
    cost = ca.sum1(ca.sum2(wd * e * e)) + ca.sum1(rb * du * du)
    speeds = big_x[3, 1:].T

    # Second-order weights of the Lagrangian cost - mu^T c on the states:
    # hess = J^T diag(omega) J + sum_i w_i d2X_i/du2 + (input increments), J = dX/du.
    omega = 2 * wd
    w = 2 * wd * e
    cbf = []
    for j in range(m):
        dj = big_x[:2, :] - obs[:, j * (n + 1):(j + 1) * (n + 1)]
        h = ca.sum1(dj * dj) - rad2[j]
        cbf.append(dcbf(h, gamma).T)
        mu_j = mu[j * nc:(j + 1) * nc].T
        lead = ca.SX(1, DCBF_FIRST_STEP)
        # 1 x (N+1): sum over constraints of mu * d c / d h_l (h_l is "next" in c_{l-1}, "current" in c_l).
        coef = ca.horzcat(lead, 0, mu_j) - (1 - gamma) * ca.horzcat(lead, mu_j, 0)
        omega[:2, :] -= 2 * ca.repmat(coef, 2, 1)
        w[:2, :] -= 2 * ca.repmat(coef, 2, 1) * dj
    c = ca.vertcat(*cbf) if cbf else ca.SX(0, 1)
    viol = ca.sum1(ca.fmax(speeds - v_max, 0)) + ca.sum1(ca.fmax(v_min - speeds, 0))
    if cbf:
        viol += ca.sum1(ca.fmax(-c, 0))

    wsym = ca.SX.sym("w", 4 * (n + 1))
    curv_f = ca.Function("curv", [u, par, wsym], [ca.hessian(ca.dot(wsym, ca.vec(big_x)), u)[0]])
    curv = curv_f(u, par, ca.vec(w))  # w evaluated at u, not differentiated
    jx = ca.jacobian(ca.vec(big_x), u)
    grad = ca.gradient(cost, u)
    # Constraint rows of the QP, built from J's rows (structural zeros of the causal
    # dynamics keep this small): speeds v_1..v_N, then per obstacle the D-CBF rows
    # 2 (p_{l+1} - o)^T dp_{l+1}/du - (1 - gamma) 2 (p_l - o)^T dp_l/du.
    rows = [jx[4 * l + 3, :] for l in range(1, n + 1)]
    lower = [v_min - speeds]
    for j in range(m):
        dj = big_x[:2, :] - obs[:, j * (n + 1):(j + 1) * (n + 1)]
        dh = [2 * (dj[0, l] * jx[4 * l, :] + dj[1, l] * jx[4 * l + 1, :]) for l in range(n + 1)]
        rows += [dh[l + 1] - (1 - gamma) * dh[l] for l in range(DCBF_FIRST_STEP, n)]
    if cbf:
        lower.append(-c)
    a_rows = ca.vertcat(*rows)
    name = f"n{n}_m{m}"
    # A matrix M^T in CasADi's column-major layout reads as M in numpy's row-major one:
    # dX/du is read as (dX/du)^T, the rows' transpose as the rows.
    qp = ca.Function(
        f"safetaxi_qp_{name}",
        [u, par, mu],
        [cost, grad, ca.vec(big_x), ca.densify(jx), ca.vec(omega), ca.densify(curv), viol,
         ca.densify(a_rows.T), ca.vertcat(*lower), v_max - speeds],
    )
    merit = ca.Function(f"safetaxi_merit_{name}", [u, par], [cost, viol])
    return qp, merit


def cache_dir() -> Path:
    return Path(os.environ.get("SAFETAXI_CACHE", Path.home() / ".cache" / "safetaxi"))


def _compile(functions: list[ca.Function], name: str) -> list[ca.Function] | None:
    import casadi as ca

    compiler = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if compiler is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in functions:
            gen.add(f)
        gen.generate(str(Path(tmp)) + os.sep)
        code = (Path(tmp) / f"{name}.c").read_bytes()
    digest = hashlib.sha256(code + ca.__version__.encode()).hexdigest()[:16]
    target = cache_dir() / f"{name}-{digest}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
            c_file = Path(tmp) / f"{name}.c"
            c_file.write_bytes(code)
            so = Path(tmp) / f"{name}.so"
            done = subprocess.run(
                [compiler, "-O1", "-shared", "-fPIC", str(c_file), "-o", str(so), "-lm"], capture_output=True
            )
            if done.returncode != 0:
                return None
            os.replace(so, target)  # atomic: concurrent processes never load a half-written file
    return [ca.external(f.name(), str(target)) for f in functions]


@lru_cache(maxsize=None)
def mpc_functions(horizon: int, capacity: int) -> tuple[ca.Function, ca.Function]:
    """(qp, merit) for this horizon and obstacle capacity, compiled when possible."""
    qp, merit = _symbolic(ParamLayout(horizon, capacity))
    compiled = None if os.environ.get("SAFETAXI_NO_CODEGEN") else _compile([qp, merit], f"safetaxi_mpc_n{horizon}_m{capacity}")
    return tuple(compiled) if compiled else (qp, merit)
