"""``safetaxi bench mpc``: the real-time D-CBF MPC benchmark (committed, not a timed test).

Closed loop, one aircraft (L = 0.5 m), the paper's weights and limits, tracking a
straight reference at 0.5 m/s through a slalom of obstacles (alternating sides,
0.35-0.65 m off the centre line (the D-CBF margin is 0.55 m), every other one drifting away at 0.05 m/s), so
D-CBF constraints are active along the way. 200 steps of 0.1 s.

* ours: ``NativeDcbfMpc`` (and, for comparison, the same loop in Python,
  ``DcbfMpc``) in closed loop; every solve is re-solved by the IPOPT
  reference (tol 1e-10) from the same initial guess and compared:
  |J - J_ref| <= 1e-6 (1 + |J_ref|) and ||u - u_ref||_inf <= 1e-3 count as the
  same optimum;
* baselines, side by side on the very same sequence of problems: CasADi Opti +
  IPOPT with default options (the paper's likely set-up) and fatrop with a
  stage-wise transcription and warm start (the best CasADi set-up measured in
  REFERENCE.md);
* scaling: obstacles 0, 1, 2, 5, 10, 20 at N = 15, and N = 10, 15, 30 with 5
  obstacles.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from safetaxi.core.controller import MpcController
from safetaxi.core.model import barrier, predict_constant_velocity, step
from safetaxi.core.mpc import DcbfMpc, MpcParams
from safetaxi.core.mpc_native import NativeDcbfMpc
from safetaxi.core.mpc_reference import FatropWarm, IpoptReference, OptiIpoptDefault

from .core import machine

LENGTH = 0.5
SPEED = 0.5
STEPS = 200
COST_RTOL = 1e-6
U_TOL = 1e-3


@dataclass
class Problem:
    x0: np.ndarray
    xref: np.ndarray
    u_prev: np.ndarray
    obstacles: np.ndarray
    radii: np.ndarray


def slalom(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Obstacle start positions, velocities and radii."""
    j = np.arange(m)
    side = np.where(j % 2 == 0, 1.0, -1.0)
    pos = np.column_stack([2.0 + 8.0 * (j + 0.5) / max(m, 1), side * (0.35 + 0.3 * ((j * 0.37) % 1.0))])
    vel = np.column_stack([np.zeros(m), np.where(j % 2 == 1, side * 0.05, 0.0)])
    return pos, vel, np.full(m, 0.2)


IMPLEMENTATIONS = {"native": NativeDcbfMpc, "python": DcbfMpc}


def closed_loop(params: MpcParams, m: int, implementation: str = "native") -> tuple[list[Problem], list, float]:
    """Runs ours in closed loop; returns the problems it saw, its results and the minimum h."""
    ctrl = MpcController(params, LENGTH, capacity=m)
    ctrl.solver = IMPLEMENTATIONS[implementation](params, LENGTH, m)
    n = params.horizon
    pos, vel, radii = slalom(m)
    x = np.array([0.0, 0.0, 0.0, SPEED])
    problems, results, min_h = [], [], np.inf
    for k in range(STEPS):
        t = k * params.dt
        tk = t + params.dt * np.arange(n + 1)
        xref = np.column_stack([SPEED * tk, np.zeros(n + 1), np.zeros(n + 1), np.full(n + 1, SPEED)])
        obs = np.array([predict_constant_velocity(pos[j] + t * vel[j], vel[j], n, params.dt) for j in range(m)]).reshape(m, n + 1, 2)
        u_prev = ctrl._u_last.copy()
        cmd = ctrl.control(x, xref, obs, radii)
        problems.append(Problem(x.copy(), xref, u_prev, obs, radii))
        results.append(cmd)
        if m:
            min_h = min(min_h, float(np.min(barrier(x[:2], obs[:, 0], 0.0) - (radii + params.d_safe) ** 2)))
        x = step(x, cmd.u, params.dt, LENGTH)
    return problems, results, min_h


def _stats(ms: list[float], ok: list[bool]) -> dict:
    a = np.array(ms)
    return {
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "success_rate": float(np.mean(ok)),
    }


def verify(params: MpcParams, m: int, problems: list[Problem], results: list) -> dict:
    """Re-solve every problem with IPOPT (tol 1e-10) from the same initial guess ours had
    (the previous plan shifted by one step; zeros after a failure): the problem is not
    convex, so two local solvers are only comparable from the same start."""
    ref = IpoptReference(params, LENGTH, m)
    same, lower, worst_u, worst_cost = 0, 0, 0.0, 0.0
    guess = None
    for pb, cmd in zip(problems, results):
        r = ref.solve(pb.x0, pb.xref, pb.u_prev, pb.obstacles, pb.radii, u_guess=guess)
        guess = np.vstack([cmd.result.u[1:], cmd.result.u[-1:]]) if cmd.result.ok else None
        if not (r.ok and cmd.result.ok):
            continue
        du = float(np.max(np.abs(r.u - cmd.result.u)))
        dc = abs(r.cost - cmd.result.cost) / (1 + abs(r.cost))
        worst_u, worst_cost = max(worst_u, du), max(worst_cost, dc)
        same += du <= U_TOL and dc <= COST_RTOL
        lower += cmd.result.cost < r.cost - COST_RTOL * (1 + abs(r.cost))
    return {"same_optimum": same, "of": len(problems), "ours_lower_cost": lower,
            "max_u_diff": worst_u, "max_cost_rel_diff": worst_cost}


def baseline(solver, problems: list[Problem]) -> dict:
    ms, ok = [], []
    for pb in problems:
        r = solver.solve(pb.x0, pb.xref, pb.u_prev, pb.obstacles, pb.radii)
        ms.append(r.solve_ms)
        ok.append(bool(r.ok))
    return _stats(ms, ok)


def run() -> dict:
    params = MpcParams()
    m = 5
    problems, results, min_h = closed_loop(params, m)
    ours = _stats([c.result.solve_ms for c in results], [c.result.ok for c in results])
    check = verify(params, m, problems, results)
    _, py_results, _ = closed_loop(params, m, "python")
    python = _stats([c.result.solve_ms for c in py_results], [c.result.ok for c in py_results])
    baselines = {
        "ipopt_default": baseline(OptiIpoptDefault(params, LENGTH, m), problems),
        "fatrop_warm": baseline(FatropWarm(params, LENGTH, m), problems),
    }
    for b in baselines.values():
        b["median_ratio"] = b["median_ms"] / ours["median_ms"]
    scaling = []
    for n_obs, horizon in [(0, 15), (1, 15), (2, 15), (5, 15), (10, 15), (20, 15), (5, 10), (5, 30)]:
        p = replace(params, horizon=horizon)
        _, res, mh = closed_loop(p, n_obs)
        row = _stats([c.result.solve_ms for c in res], [c.result.ok for c in res])
        scaling.append({"obstacles": n_obs, "horizon": horizon, **row, "min_h": mh if n_obs else None})
    report = {
        **ours,
        "min_h": min_h,
        "obstacles": m,
        "horizon": params.horizon,
        "steps": STEPS,
        "iterations": {"median": float(np.median([c.result.iterations for c in results])),
                       "max": int(max(c.result.iterations for c in results))},
        "reference_check": check,
        "python_implementation": python,
        "baselines": baselines,
        "scaling": scaling,
        "machine": machine(),
    }
    report["text"] = _text(report)
    return report


def _text(r: dict) -> str:
    c = r["reference_check"]
    lines = [
        f"machine: {r['machine']}",
        f"D-CBF MPC, closed loop, N = {r['horizon']}, {r['obstacles']} obstacles, {r['steps']} steps",
        f"  ours (native) median {r['median_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms  max {r['max_ms']:.3f} ms  "
        f"success {r['success_rate']:.1%}  min h {r['min_h']:.4f}  iterations median {r['iterations']['median']:.0f} max {r['iterations']['max']}",
        f"  ours (python) median {r['python_implementation']['median_ms']:.3f} ms  p99 {r['python_implementation']['p99_ms']:.3f} ms  "
        f"max {r['python_implementation']['max_ms']:.3f} ms  (the same SQP loop in Python: the reference implementation)",
        f"  same optimum as IPOPT (tol 1e-10, same initial guess): {c['same_optimum']}/{c['of']} "
        f"(|dJ|/(1+|J|) <= {COST_RTOL:g}, |du| <= {U_TOL:g}; worst {c['max_cost_rel_diff']:.1e}, {c['max_u_diff']:.1e})",
    ]
    for name, b in r["baselines"].items():
        lines.append(
            f"  {name:<13} median {b['median_ms']:.3f} ms  p99 {b['p99_ms']:.3f} ms  max {b['max_ms']:.3f} ms  "
            f"success {b['success_rate']:.1%}  -> ours is {b['median_ratio']:.0f}x faster (median)"
        )
    lines += ["", "scaling", f"  {'obstacles':>9} {'N':>3} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'success':>8}"]
    for s in r["scaling"]:
        lines.append(f"  {s['obstacles']:>9} {s['horizon']:>3} {s['median_ms']:>10.3f} {s['p99_ms']:>8.3f} {s['max_ms']:>8.3f} {s['success_rate']:>8.1%}")
    return "\n".join(lines)


def scaling_plot(report: dict, out_dir) -> Path:
    """Median / p99 / max solve time against obstacles (N = 15) and horizon (5 obstacles)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = report["scaling"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, select, key, label in (
        (axes[0], lambda r: r["horizon"] == 15, "obstacles", "obstacles (N = 15)"),
        (axes[1], lambda r: r["obstacles"] == 5, "horizon", "horizon N (5 obstacles)"),
    ):
        sel = sorted((r for r in rows if select(r)), key=lambda r: r[key])
        xs = [r[key] for r in sel]
        for stat in ("median_ms", "p99_ms", "max_ms"):
            ax.plot(xs, [r[stat] for r in sel], "o-", label=stat.replace("_ms", ""))
        ax.set_xlabel(label)
        ax.set_ylabel("solve time (ms)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle("D-CBF MPC solve time, closed loop")
    fig.tight_layout()
    path = out_dir / "mpc_scaling.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
