"""What several coordination tests share: generated crossings, checks on a plan."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import strategies as st

from safetaxi.core.reference import route_reference


@st.composite
def crossing_corners(draw) -> list[list[tuple[float, float]]]:
    """The corners (ENU m) of 2-5 routes through one point (0, 0) from different directions,
    each starting 4-5.5 m out and leaving 3.2 m."""
    n = draw(st.integers(2, 5))
    angles = draw(st.lists(st.integers(0, 11), min_size=2 * n, max_size=2 * n, unique=True))
    out = []
    for k in range(n):
        a_in, a_out = angles[2 * k] * math.pi / 6, angles[2 * k + 1] * math.pi / 6
        if min((angles[2 * k] - angles[2 * k + 1]) % 12, (angles[2 * k + 1] - angles[2 * k]) % 12) < 2:
            a_out = a_in + math.pi  # too sharp a turn: straight through
        r = draw(st.floats(4.0, 5.5))
        out.append([(r * math.cos(a_in), r * math.sin(a_in)), (0, 0), (3.2 * math.cos(a_out), 3.2 * math.sin(a_out))])
    return out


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
