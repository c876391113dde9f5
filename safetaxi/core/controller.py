"""The local controller: D-CBF MPC with a defined safe behaviour when the solver is not.

Every control step returns a command that is safe to send:

1. ``mpc``: the solver converged (status optimal) -> its first input;
2. ``shifted``: otherwise, the previous converged plan shifted by the steps
   elapsed since it was computed, if rolled out from the current state it
   still satisfies every D-CBF constraint and the speed limits against the
   current obstacle predictions;
3. ``brake``: otherwise, maximum deceleration (never below standstill), steering onto the
   reference path's heading a short look-ahead on (``BRAKE_TURN_S``): an aircraft that brakes in a corner with
   its rudder centred stops off its route, pointing the wrong way, and a car-like vehicle
   cannot turn back onto the route from rest without straying from it by a turn's width.
   The safety net (:mod:`safetaxi.core.safety_net`) checks this command as any other; its
   own backup brakes holding the steering of the last command that went out.

Each fallback is counted by cause; the next step tries the solver again. The
solver is the compiled ``mpc_native.NativeDcbfMpc`` where a C compiler is
available, else the Python ``mpc.DcbfMpc`` (same problem, same optimum).
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from .model import dcbf, rollout
from .mpc import MpcParams, SolveResult, Status
from .mpc_native import make_solver

BRAKE_TURN_S = 0.3  # s: the braking fallback turns a heading error away over this long


@dataclass
class Command:
    u: np.ndarray  # [phi (rad), beta (m/s^2)]
    source: str  # "mpc" | "shifted" | "brake"
    result: SolveResult


class MpcController:
    def __init__(self, params: MpcParams, length: float, capacity: int = 8) -> None:
        self.params = params
        self.length = length
        self.solver = make_solver(params, length, capacity)
        self.events: Counter[str] = Counter()
        self._plan: np.ndarray | None = None  # last converged plan (N, 2)
        self._plan_age = 0
        self._u_last = np.zeros(2)

    def control(
        self,
        x: np.ndarray,
        xref: np.ndarray,
        obstacles: np.ndarray,
        radii: np.ndarray,
        deadline_s: float | None = ...,  # type: ignore[assignment]
        max_iter: int | None = None,
    ) -> Command:
        result = self.solver.solve(x, xref, self._u_last, obstacles, radii, deadline_s=deadline_s, max_iter=max_iter)
        if result.ok and np.all(np.isfinite(result.u)):
            self._plan, self._plan_age = result.u, 0
            return self._emit(result.u[0], "mpc", result)
        self.events[result.status.value] += 1
        self._plan_age += 1
        shifted = self._shifted_plan()
        if shifted is not None and self._plan_is_safe(x, shifted, obstacles, radii):
            self.events["fallback_shifted"] += 1
            return self._emit(shifted[0], "shifted", result)
        self.events["fallback_brake"] += 1
        self._plan = None
        return self._emit(self.brake(x, xref), "brake", result)

    def brake(self, x: np.ndarray, xref: np.ndarray) -> np.ndarray:
        """Maximum deceleration to rest, steering onto the heading the reference path has where
        the aircraft will be ``BRAKE_TURN_S`` ahead (its nearest reference sample)."""
        p = self.params
        v = max(float(x[3]), 0.0)
        beta = -min(p.beta_max, v / p.dt)
        ref = np.asarray(xref, float)
        if v <= 0.0 or not np.all(np.isfinite(ref[:, :3])):
            return np.array([0.0, beta])
        ahead = x[:2] + v * BRAKE_TURN_S * np.array([math.cos(x[2]), math.sin(x[2])])
        d = ref[:, :2] - ahead
        k = int(np.argmin(np.einsum("ij,ij->i", d, d)))
        err = math.remainder(float(ref[k, 2] - x[2]), math.tau)
        phi = math.atan2(self.length * err, v * BRAKE_TURN_S)
        return np.array([float(np.clip(phi, -p.phi_max, p.phi_max)), beta])

    def _emit(self, u: np.ndarray, source: str, result: SolveResult) -> Command:
        self._u_last = np.asarray(u, dtype=float).copy()
        return Command(self._u_last.copy(), source, result)

    def _shifted_plan(self) -> np.ndarray | None:
        if self._plan is None or self._plan_age >= len(self._plan):
            return None
        rest = self._plan[self._plan_age:]
        return np.vstack([rest, np.repeat(rest[-1:], self._plan_age, axis=0)])

    def _plan_is_safe(self, x, plan, obstacles, radii) -> bool:
        p = self.params
        xs = rollout(np.asarray(x, float), plan, p.dt, self.length)
        if not np.all(np.isfinite(xs)):
            return False
        v = xs[1:, 3]
        if np.any(v > p.v_max + p.feas_tol) or np.any(v < p.v_min - p.feas_tol):
            return False
        obstacles = np.asarray(obstacles, float).reshape(-1, p.horizon + 1, 2)
        if not len(obstacles):
            return True
        rad = np.asarray(radii, float).reshape(-1) + p.d_safe
        diff = xs[None, :, :2] - obstacles
        h = np.einsum("mls,mls->ml", diff, diff) - (rad**2)[:, None]
        return bool(np.all(dcbf(h, p.gamma) >= -p.feas_tol))


__all__ = ["Command", "MpcController", "MpcParams", "Status"]
