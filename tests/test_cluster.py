"""DBSCAN on the graph: numba labels identical to sklearn's; PP cluster filter."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from modest_bench.reference.cluster import (cluster_members, dbscan_graph, dbscan_reference,
                                            pp_cluster_filter)
from modest_bench.reference.graph import mutual_knn_graph


def scene(seed, n=1500):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-15, 15, (10, 3))
    which = rng.integers(0, 10, n)
    pts = centres[which] + rng.normal(0, rng.uniform(0.3, 1.2, 10)[which, None], (n, 3))
    # per-cluster tau levels plus noise, quantised so that ties (zero weights) are common
    tau = np.round(rng.uniform(0, 1, 10)[which] + rng.normal(0, 0.05, n), 2).clip(0, 1)
    return pts, tau.astype(np.float32)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("variant", [("pp", 0.1, 10), ("euclidean", 1.0, 10), ("pp", 0.05, 4),
                                     ("euclidean", 0.7, 20)])
def test_numba_labels_identical_to_sklearn(seed, variant):
    weight, eps, min_samples = variant
    pts, tau = scene(seed)
    g = mutual_knn_graph(pts, tau, k=70, radius=2.0, weight=weight)
    ref = dbscan_reference(g, eps, min_samples)
    fast = dbscan_graph(g, eps, min_samples)
    case = f"seed={seed} weight={weight} eps={eps} min_samples={min_samples}"
    assert ref.max() >= 1, f"{case}: degenerate test, sklearn found {ref.max() + 1} clusters"
    assert (ref == -1).any() or weight == "euclidean"
    np.testing.assert_array_equal(fast, ref, err_msg=case)


def test_zero_weight_edges_make_neighbours():
    # a star: point 0 joined to 1..10 by weight 0 (equal tau); nothing else
    n = 11
    rows = np.r_[np.zeros(10, int), np.arange(1, 11)]
    cols = np.r_[np.arange(1, 11), np.zeros(10, int)]
    g = sp.csr_matrix((np.zeros(20), (rows, cols)), shape=(n, n))
    g = sp.csr_matrix((np.zeros(20), g.indices, g.indptr), shape=(n, n))  # keep the zeros stored
    assert g.nnz == 20
    # point 0: 10 neighbours + itself = 11 >= 10 -> core; the leaves are border points
    for fn in (dbscan_reference, dbscan_graph):
        assert fn(g, 0.1, 10).tolist() == [0] * 11, fn.__name__
        assert fn(g, 0.1, 12).tolist() == [-1] * 11, fn.__name__
    # the same star without stored zeros is 11 isolated points
    g.eliminate_zeros()
    for fn in (dbscan_reference, dbscan_graph):
        assert fn(g, 0.1, 2).tolist() == [-1] * 11, fn.__name__


def test_border_point_goes_to_first_cluster_and_numbering():
    # two cores A (point 5) and B (point 1), each with 2 leaves, sharing border point 3.
    # min_samples = 4 (3 neighbours + self). Scanning in index order meets core 1 first,
    # so B's cluster is 0 and takes the shared border point 3.
    edges = [(5, 0), (5, 2), (5, 3), (1, 4), (1, 6), (1, 3)]
    r = [a for a, b in edges] + [b for a, b in edges]
    c = [b for a, b in edges] + [a for a, b in edges]
    g = sp.csr_matrix((np.full(len(r), 0.05), (r, c)), shape=(7, 7))
    expect = [1, 0, 1, 0, 0, 1, 0]
    for fn in (dbscan_reference, dbscan_graph):
        assert fn(g, 0.1, 4).tolist() == expect, fn.__name__


def test_stored_diagonal_counts_only_within_eps():
    # sklearn keeps a stored diagonal value: a self-weight above eps does not count
    g = sp.csr_matrix((np.r_[np.zeros(4), [5.0]], ([0, 0, 1, 2, 0], [1, 2, 0, 0, 0])), shape=(3, 3))
    for ms in (2, 3, 4):
        np.testing.assert_array_equal(dbscan_graph(g, 0.1, ms), dbscan_reference(g, 0.1, ms),
                                      err_msg=f"min_samples={ms}")


def test_empty_graph():
    g = sp.csr_matrix((0, 0))
    assert dbscan_graph(g).shape == (0,)
    assert dbscan_reference(g).shape == (0,)


def test_pp_cluster_filter_hand_worked():
    labels = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 1, -1, 2])
    tau = np.array([0.1, 0.2, 0.9, 0.9, 0.9,  0.72, 0.8, 0.9, 0.95, 1.0,  0.0, 0.7])
    # cluster 0: 20th percentile of [.1 .2 .9 .9 .9] = 0.1 + 0.8 * 0.1 = 0.18 -> keep
    # cluster 1: 20th percentile of [.72 .8 .9 .95 1] = 0.72 + 0.8 * 0.08 = 0.784 -> drop
    # cluster 2: 0.7, not above gamma -> keep
    assert pp_cluster_filter(labels, tau).tolist() == [True, False, True]
    assert [m.tolist() for m in cluster_members(labels)] == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], [11]]
    assert pp_cluster_filter(np.full(3, -1), np.zeros(3)).tolist() == []
