"""``NativeDcbfMpc``: ``mpc.DcbfMpc`` with its whole SQP loop in compiled C.

Same problem, same algorithm, same interface as ``safetaxi.core.mpc.DcbfMpc``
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

Both implementations run side by side in ``safetaxi bench mpc``. Per 3-iteration
solve roughly: CasADi evaluations 23 us, Hessian 12 us, Cholesky/convexification
6 us, QP 6 us, line search 5 us, Python packing and result 20 us.

Build and cache: two shared libraries under ``mpc_functions.cache_dir()``
(``$SAFETAXI_CACHE``, default ``~/.cache/safetaxi``), each named by the SHA-256 of
what it is compiled from, written atomically, so concurrent processes and stale
versions never clash:

* ``safetaxi_native_sqp-<hash>.so``: ``native/sqp.c`` (gcc -O2), one for all sizes;
* ``safetaxi_native_fn_n<N>_m<cap>-<hash>.so``: the CasADi C of the (qp, merit)
  functions for that horizon and capacity (gcc -O2), hash of what generates it (the
  sources of ``mpc_functions`` and ``model``, the sizes, the CasADi version), so a
  process that finds it built neither imports CasADi nor generates code.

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
import os
import shutil
import subprocess
import tempfile
import threading
import time
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Callable

import numpy as np

from .model import DCBF_FIRST_STEP
from .mpc import _QP_PRIMAL_TOL, _RHO, DcbfMpc, MpcParams, SolveResult, SolverBase, Status, compiled_slots
from .mpc_functions import ParamLayout, _symbolic, cache_dir

__all__ = ["NativeDcbfMpc", "NativeUnavailable", "make_solver", "native_available"]

_SOURCE = Path(__file__).with_name("native") / "sqp.c"
_CORE_FLAGS = ["-O3", "-shared", "-fPIC"]  # small file: -O3 vectorises the QP's axpys
_FN_FLAGS = ["-O2", "-shared", "-fPIC"]  # 0.7 MB of straight-line code: -O3 only costs compile time
_STATUS = (Status.OPTIMAL, Status.MAX_ITER, Status.DEADLINE, Status.INFEASIBLE, Status.ERROR)
_BUILD_LOCK = threading.Lock()


class NativeUnavailable(RuntimeError):
    """The compiled solver cannot be built here (no C compiler, codegen disabled, build error)."""


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def _build(name: str, sources: Callable[[], dict[str, bytes]], key: bytes, compiler: str,
           flags: list[str]) -> Path:
    """Compiles ``sources()`` (file name -> code) into cache_dir()/name-<hash of key>.so once;
    returns its path (``sources`` is called only to build)."""
    digest = hashlib.sha256(key + " ".join(flags).encode()).hexdigest()[:16]
    target = cache_dir() / f"{name}-{digest}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        files = []
        for fname, code in sources().items():
            path = Path(tmp) / fname
            path.write_bytes(code)
            files.append(str(path))
        so = Path(tmp) / f"{name}.so"
        done = subprocess.run([compiler, *flags, *files, "-o", str(so), "-lm"], capture_output=True)
        if done.returncode != 0:
            raise NativeUnavailable(f"compiling {name} failed: {done.stderr.decode(errors='replace')[-2000:]}")
        os.replace(so, target)  # atomic: concurrent processes never load a half-written file
    return target


def _expressions_key(horizon: int, capacity: int) -> bytes:
    """What the generated code of one (horizon, capacity) is a function of: the modules that
    build the expressions and the CasADi version. A cached build under this key needs no
    code generation (which alone takes about 0.2 s of a companion's start-up)."""
    from . import model, mpc_functions

    sources = b"".join(Path(m.__file__).read_bytes() for m in (mpc_functions, model))
    return sources + f"n{horizon} m{capacity} casadi {metadata.version('casadi')}".encode()


def _generated_code(horizon: int, capacity: int) -> bytes:
    import casadi as ca

    qp, merit = _symbolic(ParamLayout(horizon, capacity))
    name = _function_library_name(horizon, capacity)
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(qp)
        gen.add(merit)
        gen.generate(str(Path(tmp)) + os.sep)
        code = (Path(tmp) / f"{name}.c").read_bytes()
    return code + f"\n/* casadi {ca.__version__} */\n".encode()


def _function_library_name(horizon: int, capacity: int) -> str:
    return f"safetaxi_native_fn_n{horizon}_m{capacity}"


class _Library:
    """The loaded SQP core and the generated functions of one (horizon, capacity)."""

    def __init__(self, horizon: int, capacity: int) -> None:
        _check_enabled()
        compiler = _compiler()
        if compiler is None:
            raise NativeUnavailable("no C compiler found ($CC, gcc, cc)")
        core_src = _SOURCE.read_bytes()
        name = _function_library_name(horizon, capacity)
        with _BUILD_LOCK:
            core_path = _build("safetaxi_native_sqp", lambda: {"sqp.c": core_src}, core_src, compiler, _CORE_FLAGS)
            fn_path = _build(name, lambda: {f"{name}.c": _generated_code(horizon, capacity)},
                             _expressions_key(horizon, capacity), compiler, _FN_FLAGS)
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


def _check_enabled() -> None:
    if os.environ.get("SAFETAXI_NO_CODEGEN") or os.environ.get("SAFETAXI_NO_NATIVE"):
        raise NativeUnavailable("native solver disabled by SAFETAXI_NO_CODEGEN / SAFETAXI_NO_NATIVE")


@lru_cache(maxsize=None)
def _library(horizon: int, capacity: int) -> _Library:
    return _Library(horizon, capacity)


def native_available(horizon: int = 15, capacity: int = 8) -> bool:
    """Whether ``NativeDcbfMpc`` can be built here (builds and caches it when it can)."""
    try:
        _check_enabled()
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


class NativeDcbfMpc(SolverBase):
    """One aircraft's D-CBF MPC solver, SQP loop in C. Not thread-safe: it owns buffers.

    Drop-in for ``DcbfMpc`` (same constructor, attributes, ``solve`` and ``reset``;
    the shared parts live in ``mpc.SolverBase``). Raises ``NativeUnavailable`` when
    the compiled code cannot be built (see ``make_solver``).
    """

    def __init__(self, params: MpcParams, length: float, capacity: int = 8) -> None:
        if DCBF_FIRST_STEP != 1:
            raise NativeUnavailable("native/sqp.c assumes DCBF_FIRST_STEP == 1")
        _check_enabled()
        slots = compiled_slots(capacity)
        super().__init__(params, length, capacity, slots)
        n = params.horizon
        self._lib = _library(n, slots)
        settings = np.array([params.tol, params.accept_step, params.kkt_tol, params.feas_tol, _RHO, _QP_PRIMAL_TOL,
                             params.dt, params.beta_max, params.v_min], float)
        self._c_arrays = (settings, np.ascontiguousarray(self._lb), np.ascontiguousarray(self._ub),
                          np.ascontiguousarray(self._hess_r), np.ascontiguousarray(self._gn_weights))
        core = self._lib.core
        handle = core.sqp_new(n, slots, self._lib.qp_ptr, self._lib.merit_ptr, self._lib.sz_w,
                              *(a.ctypes.data for a in self._c_arrays))
        if not handle:
            raise MemoryError("sqp_new failed")
        self._handle = handle
        self._free = core.sqp_free
        self._solve_c = core.sqp_solve
        n_con = 3 * n + slots * self._nc
        self._u = np.zeros(2 * n)
        self._mu = np.zeros(slots * self._nc)
        self._active = np.zeros(n_con, dtype=np.int8)
        self._X = np.zeros(4 * (n + 1))
        self._out = np.zeros(16)
        self._ptrs = tuple(a.ctypes.data for a in (self._par, self._u, self._mu, self._active, self._X, self._out))
        self.last_qp_iterations = 0  # Goldfarb-Idnani iterations of the last QP (diagnostics)

    def phase_times(self) -> dict[str, float]:
        """Cumulative wall time (s) of the C solver's phases over this object's solves (diagnostics)."""
        names = ("evaluation", "hessian", "convexification", "qp", "line_search", "total")
        return dict(zip(names, (float(v) for v in self._out[3:9])))

    def __del__(self) -> None:
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._free(handle)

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
        t_start, budget, iters_cap, _, m = self._begin(x0, xref, u_prev, obstacles, radii, deadline_s, max_iter)
        n, nc = self.params.horizon, self._nc
        mu = self._mu
        u = self._u
        u[:] = self._initial_guess()
        n_con = 3 * n + m * nc
        act = self._active
        act[:] = 0
        act[:n_con] = self._shifted_active(m)
        if budget is None:
            budget_c = -1.0  # no budget
        else:
            budget_c = float(budget)
            budget_c = max(budget_c, 0.0) if budget_c == budget_c else 0.0  # NaN -> no time at all
        pp, pu, pmu, pact, px, pout = self._ptrs
        code = self._solve_c(self._handle, pp, m, int(iters_cap), budget_c, time.perf_counter() - t_start,
                             pu, pmu, pact, px, pout)
        status = _STATUS[code] if 0 <= code < len(_STATUS) else Status.ERROR
        out = self._out
        self.last_qp_iterations = int(out[2])
        mult = mu[: m * nc].reshape(m, nc).copy()
        self._keep_warm(status, u, mult, act[:n_con])
        return SolveResult(
            status=status,
            u=u.reshape(n, 2).copy(),
            x=self._X.reshape(n + 1, 4).copy(),
            iterations=int(out[1]),
            solve_ms=(time.perf_counter() - t_start) * 1e3,
            cost=float(out[0]),
            multipliers=mult,
        )
