"""Alg. 1 (conflict graph -> passing order -> slots): the paper's example and properties."""
import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safetaxi.core.conflict import conflict_sets, resolve


def test_paper_four_aircraft_all_in_conflict():
    # Four aircraft at one intersection, every pair in conflict (Fig. 3a/b): staggered ETAs
    # whose slots all overlap; priorities 2, 1, 2, 3 (1 = highest).
    eta_in = np.array([5.5, 6.1, 6.7, 7.3])
    eta_out = eta_in + 6.0
    res = resolve(eta_in, eta_out, np.array([2, 1, 2, 3]), delta_t_safe=4.0, seed=0)
    assert res.conflict.sum() == 12  # complete graph on 4 vertices, both directions of the symmetric matrix
    # G^p: aircraft 1 (priority 1) over everyone; 0 and 2 equal -> double edge; 3 below all.
    assert res.priority_graph[1, [0, 2, 3]].all() and not res.priority_graph[[0, 2, 3], 1].any()
    assert res.priority_graph[0, 2] and res.priority_graph[2, 0]
    # G^t resolves the double edge by arrival: 0 arrives before 2.
    assert res.temporal_graph[0, 2] and not res.temporal_graph[2, 0]
    assert res.order.tolist() == [1, 0, 2, 3]
    # eq. (timeslots): the first keeps its ETA, each next one enters Delta T_safe later.
    np.testing.assert_allclose(res.t_in[[1, 0, 2, 3]], [6.1, 10.1, 14.1, 18.1])
    np.testing.assert_allclose(res.t_out - res.t_in, eta_out - eta_in)


def test_conflict_sets_definition():
    eta_in = np.array([0.0, 1.0, 5.0])
    eta_out = np.array([2.0, 3.0, 6.0])
    u = conflict_sets(eta_in, eta_out)
    assert u.tolist() == [[False, True, False], [False, False, False], [False, False, False]]


def test_bad_inputs():
    with pytest.raises(ValueError):
        resolve(np.array([1.0]), np.array([0.0]), np.array([1]), 1.0)
    with pytest.raises(ValueError):
        resolve(np.array([1.0]), np.array([2.0]), np.array([1]), -1.0)


@st.composite
def arrivals(draw):
    n = draw(st.integers(1, 12))
    eta_in = np.array(draw(st.lists(st.floats(0, 30, allow_nan=False), min_size=n, max_size=n)))
    occupancy = np.array(draw(st.lists(st.floats(0.5, 8, allow_nan=False), min_size=n, max_size=n)))
    prio = np.array(draw(st.lists(st.integers(1, 3), min_size=n, max_size=n)))
    dts = draw(st.floats(0.5, 5))
    seed = draw(st.integers(0, 1000))
    return eta_in, eta_in + occupancy, prio, dts, seed


@settings(max_examples=200, deadline=None)
@given(arrivals())
def test_properties(case):
    eta_in, eta_out, prio, dts, seed = case
    res = resolve(eta_in, eta_out, prio, dts, seed)
    n = len(eta_in)
    order = res.order.tolist()
    assert sorted(order) == list(range(n))  # a permutation
    t = res.t_in[res.order]
    assert np.all(np.diff(t) >= dts - 1e-9)  # spaced by at least Delta T_safe
    assert res.t_in[order[0]] == pytest.approx(eta_in[order[0]])  # the first keeps its ETA
    assert np.all(res.t_in >= eta_in - 1e-9)  # nobody is asked to be early
    pos = {a: k for k, a in enumerate(order)}
    for i in range(n):
        for j in range(n):
            if i != j and res.conflict[i, j]:
                if prio[i] < prio[j]:
                    assert pos[i] < pos[j]  # higher priority passes first
                elif prio[i] == prio[j] and eta_in[i] < eta_in[j]:
                    assert pos[i] < pos[j]  # equal priorities: arrival order
    if len(set(prio.tolist())) == 1:
        assert np.all(np.diff(eta_in[res.order]) >= 0)  # all equal: pure arrival order
    g = nx.DiGraph()
    g.add_nodes_from(range(n))
    g.add_edges_from(zip(*np.nonzero(res.temporal_graph)))
    if nx.is_directed_acyclic_graph(g):
        # Alg. 1 step 4: the longest walk in G^t from the first arrival is the order.
        assert nx.dag_longest_path(g) == order


def test_seeded_tie_break_is_reproducible():
    eta = np.zeros(6)
    a = resolve(eta, eta + 3, np.ones(6), 1.0, seed=7).order
    b = resolve(eta, eta + 3, np.ones(6), 1.0, seed=7).order
    assert a.tolist() == b.tolist()
    orders = {tuple(resolve(eta, eta + 3, np.ones(6), 1.0, seed=s).order) for s in range(10)}
    assert len(orders) > 1  # the tie-break is random across seeds
