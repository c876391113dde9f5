"""Checks on a coordination's plan that several tests share."""
from __future__ import annotations

import numpy as np

from safetaxi.core.reference import route_reference


def assert_references_apart(plan, agents, min_distance: float, dt: float = 0.1) -> None:
    """Followed exactly, the plan's references (``dt``-sampled, s) keep every pair of aircraft
    at least ``min_distance`` (m, less 1 mm) apart."""
    refs = {a.id: route_reference(a.route, *plan.knots(a.id), dt) for a in agents}
    t_end = max(r.t_end for r in refs.values())
    for t in np.arange(0.0, t_end + dt, dt):
        pos = {k: r.window(t, 0)[0, :2] for k, r in refs.items()}
        ids = sorted(pos)
        for i, a in enumerate(ids):
            for b in ids[i + 1:]:
                assert np.linalg.norm(pos[a] - pos[b]) >= min_distance - 1e-3, (t, a, b)
