"""``NativeDcbfMpc``: ``mpc.DcbfMpc`` with its whole SQP loop in compiled C.

Same problem, same algorithm, same interface as ``companion.safetaxi.mpc.DcbfMpc``
(see that module's docstring): ``solve(x0, xref, u_prev, obstacles, radii,
deadline_s=..., max_iter=None) -> SolveResult`` with the statuses OPTIMAL / MAX_ITER /
DEADLINE / INFEASIBLE / ERROR, warm starts across calls (shifted plan, multipliers,
shifted active set), ``reset()``, ``capacity``, ``truncated``, and the braking-guess
retry when the first QP is infeasible. What moves to C (``native/sqp.c``) is
everything ``DcbfMpc._sqp`` does per iteration: the CasADi-generated evaluation of
X, dX/du and the constraint rows (``mpc_functions._symbolic``, the very same
expressions), the exact Lagrangian Hessian, its convexification (Cholesky test,
active-set augmentation, Gauss-Newton), the QP (a dense Goldfarb-Idnani dual
active-set solver written for it, replacing DAQP, preferring the previous active
set's constraints), the convergence tests, the l1-merit line search, the deadline
check (wall time, inside the loop) and the retry. Python only packs the parameters
and keeps the warm start: one ctypes call per solve.

Build and cache: two shared libraries under ``mpc_functions.cache_dir()``
(``$SAFETAXI_CACHE``, default ``~/.cache/safetaxi``), each named by the SHA-256 of
what it is compiled from, written atomically, so concurrent processes and stale
versions never clash:

* ``safetaxi_native_sqp-<hash>.so``: ``native/sqp.c`` (gcc -O2), one for all sizes;
* ``safetaxi_native_fn_n<N>_m<cap>-<hash>.so``: the CasADi C of the (qp, merit)
  functions for that horizon and capacity (gcc -O2), hash of the generated source
  and the CasADi version.

The SQP library gets the function pointers of the second one. The compiler is
``$CC`` or gcc or cc. Without one (or with ``SAFETAXI_NO_CODEGEN`` /
``SAFETAXI_NO_NATIVE`` set, or if a build fails) ``NativeDcbfMpc(...)`` raises
``NativeUnavailable``; ``make_solver(params, length, capacity)`` returns a
``NativeDcbfMpc`` when it can be built and the Python ``DcbfMpc`` otherwise, so callers
(e.g. ``MpcController``, whose ``solver`` attribute either fills) never depend on a
compiler.
"""
from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import threading
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from .model import DCBF_FIRST_STEP
from .mpc import _FAR, _QP_PRIMAL_TOL, _RHO, DcbfMpc, MpcParams, SolveResult, Status
from .mpc_functions import ParamLayout, _symbolic, cache_dir

__all__ = ["NativeDcbfMpc", "NativeUnavailable", "make_solver", "native_available"]

_SOURCE = Path(__file__).with_name("native") / "sqp.c"
_CFLAGS = ["-O3", "-shared", "-fPIC"]
_STATUS = (Status.OPTIMAL, Status.MAX_ITER, Status.DEADLINE, Status.INFEASIBLE, Status.ERROR)
_BUILD_LOCK = threading.Lock()


class NativeUnavailable(RuntimeError):
    """The compiled solver cannot be built here (no C compiler, codegen disabled, build error)."""


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def _build(name: str, sources: dict[str, bytes], key: bytes, compiler: str) -> Path:
    """Compiles sources (file name -> code) into cache_dir()/name-<hash>.so once; returns its path."""
    digest = hashlib.sha256(key + " ".join(_CFLAGS).encode()).hexdigest()[:16]
    target = cache_dir() / f"{name}-{digest}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        files = []
        for fname, code in sources.items():
            path = Path(tmp) / fname
            path.write_bytes(code)
            files.append(str(path))
        so = Path(tmp) / f"{name}.so"
        done = subprocess.run([compiler, *_CFLAGS, *files, "-o", str(so), "-lm"], capture_output=True)
        if done.returncode != 0:
            raise NativeUnavailable(f"compiling {name} failed: {done.stderr.decode(errors='replace')[-2000:]}")
        os.replace(so, target)  # atomic: concurrent processes never load a half-written file
    return target


def _generated_code(horizon: int, capacity: int) -> tuple[str, bytes]:
    import casadi as ca

    qp, merit = _symbolic(ParamLayout(horizon, capacity))
    name = f"safetaxi_native_fn_n{horizon}_m{capacity}"
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(qp)
        gen.add(merit)
        gen.generate(str(Path(tmp)) + os.sep)
        code = (Path(tmp) / f"{name}.c").read_bytes()
    return name, code + f"\n/* casadi {ca.__version__} */\n".encode()


class _Library:
    """The loaded SQP core and the generated functions of one (horizon, capacity)."""

    def __init__(self, horizon: int, capacity: int) -> None:
        if os.environ.get("SAFETAXI_NO_CODEGEN") or os.environ.get("SAFETAXI_NO_NATIVE"):
            raise NativeUnavailable("native solver disabled by SAFETAXI_NO_CODEGEN / SAFETAXI_NO_NATIVE")
        compiler = _compiler()
        if compiler is None:
            raise NativeUnavailable("no C compiler found ($CC, gcc, cc)")
        core_src = _SOURCE.read_bytes()
        with _BUILD_LOCK:
            core_path = _build("safetaxi_native_sqp", {"sqp.c": core_src}, core_src, compiler)
            name, code = _generated_code(horizon, capacity)
            fn_path = _build(name, {f"{name}.c": code}, code, compiler)
        self.core = ctypes.CDLL(str(core_path))
        self.fns = ctypes.CDLL(str(fn_path))
        n, m = horizon, capacity
        qp = getattr(self.fns, f"safetaxi_qp_n{n}_m{m}")
        merit = getattr(self.fns, f"safetaxi_merit_n{n}_m{m}")
        self.qp_ptr = ctypes.cast(qp, ctypes.c_void_p).value
        self.merit_ptr = ctypes.cast(merit, ctypes.c_void_p).value
        sz_w = 0
        for fname in (f"safetaxi_qp_n{n}_m{m}", f"safetaxi_merit_n{n}_m{m}"):
            work = getattr(self.fns, f"{fname}_work")
            sizes = [ctypes.c_longlong(0) for _ in range(4)]
            if work(*[ctypes.byref(s) for s in sizes]) != 0:
                raise NativeUnavailable(f"{fname}_work failed")
            sz_arg, sz_res, sz_iw, w = (s.value for s in sizes)
            if sz_arg > 16 or sz_res > 16 or sz_iw > 0:
                raise NativeUnavailable(f"{fname}: unexpected work sizes {sz_arg, sz_res, sz_iw}")
            sz_w = max(sz_w, w)
        self.sz_w = int(sz_w)
        vp, i, d = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
        self.core.sqp_new.restype = vp
        self.core.sqp_new.argtypes = [i, i, vp, vp, i, vp, vp, vp, vp, vp]
        self.core.sqp_free.restype = None
        self.core.sqp_free.argtypes = [vp]
        self.core.sqp_solve.restype = i
        self.core.sqp_solve.argtypes = [vp, vp, i, i, d, d, vp, vp, vp, vp, vp]


@lru_cache(maxsize=None)
def _library(horizon: int, capacity: int) -> _Library:
    return _Library(horizon, capacity)


def native_available(horizon: int = 15, capacity: int = 8) -> bool:
    """Whether ``NativeDcbfMpc`` can be built here (builds and caches it when it can)."""
    try:
        _library(horizon, capacity)
    except (NativeUnavailable, OSError):
        return False
    return True


def make_solver(params: MpcParams, length: float, capacity: int = 8):
    """``NativeDcbfMpc`` when it can be built, else the Python ``DcbfMpc`` (same interface, same optimum)."""
    try:
        return NativeDcbfMpc(params, length, capacity)
    except (NativeUnavailable, OSError):
        return DcbfMpc(params, length, capacity)


class NativeDcbfMpc:
    """One aircraft's D-CBF MPC solver, SQP loop in C. Not thread-safe: it owns buffers.

    Drop-in for ``DcbfMpc`` (same constructor, attributes ``params``, ``length``,
    ``capacity``, ``truncated``, methods ``solve`` and ``reset``). Raises
    ``NativeUnavailable`` when the compiled code cannot be built (see ``make_solver``).
    """

    def __init__(self, params: MpcParams, length: float, capacity: int = 8) -> None:
        if length <= 0:
            raise ValueError("aircraft length must be > 0")
        if capacity < 0:
            raise ValueError("capacity must be >= 0")
        self.params = params
        self.length = float(length)
        self.capacity = int(capacity)
        self.truncated = 0
        n = params.horizon
        self._nc = n - DCBF_FIRST_STEP
        if DCBF_FIRST_STEP != 1:
            raise NativeUnavailable("native/sqp.c assumes DCBF_FIRST_STEP == 1")
        self._lib = _library(n, self.capacity)
        self._layout = ParamLayout(n, self.capacity)
        self._sl = sl = self._layout.slices
        self._par = np.zeros(self._layout.size)
        q = np.asarray(params.q, float)
        p = q if params.p is None else np.asarray(params.p, float)
        wd = np.vstack([np.tile(q, (n, 1)), p])
        rb = np.tile(np.asarray(params.r, float), n)
        self._par[sl["length"]] = self.length
        self._par[sl["dt"]] = params.dt
        self._par[sl["gamma"]] = params.gamma
        self._par[sl["wd"]] = wd.ravel()
        self._par[sl["rb"]] = rb
        self._par[sl["v_min"]] = params.v_min
        self._par[sl["v_max"]] = params.v_max
        self._par[sl["obs"]] = _FAR
        self._obs_view = self._par[sl["obs"]].reshape(self.capacity, n + 1, 2)
        self._rad2_view = self._par[sl["rad2"]]
        dmat = np.eye(2 * n) - np.eye(2 * n, k=-2)
        hess_r = np.ascontiguousarray(2.0 * dmat.T @ (rb[:, None] * dmat))
        gn_weights = np.ascontiguousarray(2.0 * wd.ravel())
        lb = np.tile([-params.phi_max, -params.beta_max], n).astype(float)
        ub = np.ascontiguousarray(-lb)
        settings = np.array([params.tol, params.accept_step, params.kkt_tol, params.feas_tol, _RHO, _QP_PRIMAL_TOL,
                             params.dt, params.beta_max, params.v_min], float)
        core = self._lib.core
        handle = core.sqp_new(n, self.capacity, self._lib.qp_ptr, self._lib.merit_ptr, self._lib.sz_w,
                              settings.ctypes.data, lb.ctypes.data, ub.ctypes.data, hess_r.ctypes.data,
                              gn_weights.ctypes.data)
        if not handle:
            raise MemoryError("sqp_new failed")
        self._handle = handle
        self._free = core.sqp_free
        self._solve_c = core.sqp_solve
        n_con = 3 * n + self.capacity * self._nc
        self._u = np.zeros(2 * n)
        self._mu = np.zeros(self.capacity * self._nc)
        self._active = np.zeros(n_con, dtype=np.int8)
        self._X = np.zeros(4 * (n + 1))
        self._out = np.zeros(4)
        self._ptrs = tuple(a.ctypes.data for a in (self._par, self._u, self._mu, self._active, self._X, self._out))
        self._warm_u: np.ndarray | None = None
        self._warm_mu: np.ndarray | None = None
        self._warm_active: np.ndarray | None = None
        self.last_qp_iterations = 0  # Goldfarb-Idnani iterations of the last QP (diagnostics)

    def __del__(self) -> None:
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._free(handle)

    def reset(self) -> None:
        """Forget the warm start (e.g. after a restart or a new reference)."""
        self._warm_u = None
        self._warm_mu = None
        self._warm_active = None

    def _select(self, x0, obstacles, radii):
        m = obstacles.shape[0]
        if m <= self.capacity:
            return obstacles, radii
        self.truncated += 1
        nearest = np.argsort(np.linalg.norm(obstacles[:, 0] - x0[:2], axis=1))[: self.capacity]
        return obstacles[nearest], radii[nearest]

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
        t_start = time.perf_counter()
        p = self.params
        n = p.horizon
        sl = self._sl
        budget = p.deadline_s if deadline_s is ... else deadline_s
        iters_cap = p.max_iter if max_iter is None else max_iter
        x0 = np.array(x0, dtype=float)
        xref = np.asarray(xref, dtype=float)
        obstacles, radii = self._select(
            x0, np.asarray(obstacles, dtype=float).reshape(-1, n + 1, 2), np.asarray(radii, dtype=float).reshape(-1)
        )
        m = obstacles.shape[0]
        x0[2] = xref[0, 2] + math.remainder(x0[2] - xref[0, 2], 2 * math.pi)
        par = self._par
        par[0:4] = x0
        par[sl["xref"]] = xref.ravel()
        par[sl["u_prev"]] = u_prev
        obs_view = self._obs_view
        obs_view[:m] = obstacles
        obs_view[m:] = _FAR
        rad2 = self._rad2_view
        rad2[:m] = (radii + p.d_safe) ** 2
        rad2[m:] = 0.0

        nc = self._nc
        mu = self._mu
        mu[:] = 0.0
        warm_mu = self._warm_mu
        if warm_mu is not None and warm_mu.shape == (m, nc):
            mu[: m * nc] = warm_mu.ravel()
        # Initial guess: the last plan shifted by one step, last input repeated.
        u = self._u
        if self._warm_u is None:
            u[:] = 0.0
        else:
            u[:-2] = self._warm_u[2:]
            u[-2:] = self._warm_u[-2:]
        # Active-set guess: the last one moved one stage on (bounds, speed rows, D-CBF rows).
        n_con = 3 * n + m * nc
        act = self._active
        act[:] = 0
        prev = self._warm_active
        if prev is not None and prev.size == n_con:
            act[: 2 * n - 2] = prev[2: 2 * n]
            act[2 * n: 3 * n - 1] = prev[2 * n + 1: 3 * n]
            if m:
                act[3 * n: n_con].reshape(m, nc)[:, :-1] = prev[3 * n:].reshape(m, nc)[:, 1:]
        if budget is None:
            budget_c = -1.0
        else:
            budget_c = float(budget)
            budget_c = max(budget_c, 0.0) if budget_c == budget_c else 0.0
        pp, pu, pmu, pact, px, pout = self._ptrs
        code = self._solve_c(self._handle, pp, m, int(iters_cap), budget_c, time.perf_counter() - t_start,
                             pu, pmu, pact, px, pout)
        status = _STATUS[code] if 0 <= code < len(_STATUS) else Status.ERROR
        out = self._out
        self.last_qp_iterations = int(out[2])
        u_plan = u.reshape(n, 2).copy()
        mult = mu[: m * nc].reshape(m, nc).copy()
        if status is Status.OPTIMAL:
            self._warm_u = u.copy()
            self._warm_mu = mult.copy()
            self._warm_active = act[:n_con].copy()
        else:
            self.reset()
        return SolveResult(
            status=status,
            u=u_plan,
            x=self._X.reshape(n + 1, 4).copy(),
            iterations=int(out[1]),
            solve_ms=(time.perf_counter() - t_start) * 1e3,
            cost=float(out[0]),
            multipliers=mult,
        )
