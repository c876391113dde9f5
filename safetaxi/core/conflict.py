"""Conflict resolution via spatiotemporal planning (SAFE-TAXI Sec. III-B, Alg. 1).

For one intersection's conflict zone, from each aircraft's ETA slot
[T~in, T~out] and priority lambda (1 = highest):

* conflict sets U_i = { j : T~in_i < T~in_j <= T~out_i } and the undirected
  conflict graph G^c;
* the priority graph G^p: G^c directed from higher to lower priority, a double
  edge for equal priorities;
* the temporal advantage graph G^t: double edges resolved towards the earlier
  arrival (exact ties by a seeded random draw), plus an edge from the earlier to
  the later arrival between every pair that is not in conflict;
* the passing order v*: the longest walk in G^t from the first arrival;
* the new slots, eq. (timeslots): T_in[v*0] = T~in[v*0],
  T_in[v*i] = max(T~in[v*i], T_in[v*(i-1)] + Delta T_safe).

About the ``max``: the paper's eq. sets T_in[v*i] = T_in[v*(i-1)] + dT_safe
exactly; when an aircraft's own ETA is later than that it cannot arrive
earlier without taxiing faster than its operating speed, so it keeps its ETA.
Slots stay spaced by at least dT_safe and the first aircraft keeps its ETA.

About "longest walk": when G^t is acyclic it is a transitive tournament whose
longest path visits every vertex, in its unique topological order. We compute
that order with Kahn's algorithm on the conflict edges (priority first, the
hard constraint), choosing among the free vertices the earliest arrival. This
equals the longest path whenever G^t is acyclic (tested against networkx) and,
when the time-advantage edges between non-conflicting pairs close a cycle,
still respects every priority edge of a conflicting pair, which is what keeps
the zone conflict-free. Cost O(n^2) in numpy, no Python loop over edges.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Slot:
    t_in: float
    t_out: float


@dataclass(frozen=True)
class Resolution:
    """Everything Alg. 1 produces for one intersection (indices into the input arrays)."""

    eta_in: np.ndarray  # T~in, s
    eta_out: np.ndarray  # T~out, s
    t_in: np.ndarray  # T_in after resolution, s
    t_out: np.ndarray  # T_out = T_in + (T~out - T~in), s
    order: np.ndarray  # v*: indices in passing order
    conflict: np.ndarray  # G^c adjacency, bool (n, n), symmetric
    priority_graph: np.ndarray  # G^p adjacency, bool (n, n): [i, j] = edge i -> j
    temporal_graph: np.ndarray  # G^t adjacency, bool (n, n)
    tie_break: np.ndarray  # the seeded random draw used for exact ties


def conflict_sets(eta_in: np.ndarray, eta_out: np.ndarray) -> np.ndarray:
    """U as a bool matrix: [i, j] true when j in U_i (T~in_i < T~in_j <= T~out_i)."""
    a = eta_in[:, None]
    b = eta_in[None, :]
    return (a < b) & (b <= eta_out[:, None])


def resolve(
    eta_in: np.ndarray,
    eta_out: np.ndarray,
    priority: np.ndarray,
    delta_t_safe: float,
    seed: int = 0,
) -> Resolution:
    eta_in = np.asarray(eta_in, dtype=float)
    eta_out = np.asarray(eta_out, dtype=float)
    priority = np.asarray(priority, dtype=float)
    n = eta_in.size
    if not (eta_out.shape == eta_in.shape == priority.shape):
        raise ValueError("eta_in, eta_out and priority must have the same length")
    if np.any(eta_out < eta_in):
        raise ValueError("every slot needs T~out >= T~in")
    if delta_t_safe < 0:
        raise ValueError("delta_t_safe must be >= 0")
    tie = np.random.default_rng(seed).random(n)

    u = conflict_sets(eta_in, eta_out)
    conflict = u | u.T
    np.fill_diagonal(conflict, False)

    higher = priority[:, None] < priority[None, :]
    equal = priority[:, None] == priority[None, :]
    priority_graph = conflict & (higher | equal)  # equal priority -> both directions

    # "i arrives before j", exact ties broken by the seeded draw: a strict total order.
    earlier = (eta_in[:, None] < eta_in[None, :]) | (
        (eta_in[:, None] == eta_in[None, :]) & (tie[:, None] < tie[None, :])
    )
    temporal_graph = (conflict & (higher | (equal & earlier))) | (~conflict & earlier)
    np.fill_diagonal(temporal_graph, False)

    hard = conflict & (higher | (equal & earlier))
    order = _kahn_by_arrival(hard, eta_in, tie)

    t_in = np.empty(n)
    prev = -np.inf
    for idx in order:
        prev = max(eta_in[idx], prev + delta_t_safe)
        t_in[idx] = prev
    t_out = t_in + (eta_out - eta_in)
    return Resolution(eta_in, eta_out, t_in, t_out, order, conflict, priority_graph, temporal_graph, tie)


def _kahn_by_arrival(edges: np.ndarray, eta_in: np.ndarray, tie: np.ndarray) -> np.ndarray:
    n = eta_in.size
    indegree = edges.sum(axis=0).astype(np.int64)
    # Rank by (arrival, tie) once so each step is one argmin over a masked rank.
    rank = np.lexsort((tie, eta_in)).argsort().astype(float)
    done = np.zeros(n, dtype=bool)
    order = np.empty(n, dtype=np.int64)
    for k in range(n):
        free = np.where((indegree == 0) & ~done, rank, np.inf)
        i = int(np.argmin(free))
        order[k] = i
        done[i] = True
        indegree -= edges[i]
    return order
