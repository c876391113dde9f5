"""What is on the floor besides the aircraft: the scenario's obstacles and a fault's
unplanned ones, where they are at a scenario time."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from safetaxi.core.scenario import Scenario

from .faults import FaultInjector


@dataclass(frozen=True)
class ObstacleBody:
    """A body that is not an aircraft: a scenario obstacle (on the floor throughout,
    moving from scenario time 0) or a fault's unplanned one (on the floor over
    [t_on, t_off), moving from t_on)."""

    p0: np.ndarray  # ENU m
    v: np.ndarray  # ENU m/s
    radius: float  # m
    t_move: float = 0.0
    t_on: float = -math.inf
    t_off: float = math.inf
    fault: Optional[int] = None  # index of the obstacle fault

    def position(self, t_scn: float) -> Optional[np.ndarray]:
        """Where it is at scenario time t; None while it is not on the floor."""
        if not self.t_on <= t_scn < self.t_off:
            return None
        return self.p0 + max(0.0, t_scn - self.t_move) * self.v


def obstacle_bodies(scenario: Scenario, injector: FaultInjector) -> dict[str, ObstacleBody]:
    """Every obstacle body of a run by name: the scenario's, then the obstacle faults'."""
    bodies = {o.id: ObstacleBody(np.array(o.position, float), np.array(o.velocity, float), o.radius)
              for o in scenario.obstacles}
    for i, f in injector.of_kind("obstacle"):
        p = f.params
        bodies[p["id"]] = ObstacleBody(np.array(p["position"], float), np.array(p["velocity"], float),
                                       p["radius"], f.t0, f.t0, f.t1, i)
    return bodies


__all__ = ["ObstacleBody", "obstacle_bodies"]
