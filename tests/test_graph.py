"""Mutual K-NN graph: fast == reference == brute force; explicit zero-weight edges."""

from __future__ import annotations

import numpy as np
import pytest

from modest_bench.reference.graph import mutual_knn_graph, mutual_knn_graph_reference


def brute_force_graph(pts, tau, k, radius, weight):
    """Dense O(N^2) mutual K-NN: the definition, written out."""
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    knn = np.zeros_like(d, bool)
    nearest = np.argsort(d, axis=1, kind="stable")[:, :k]
    np.put_along_axis(knn, nearest, True, axis=1)
    adj = knn & knn.T & (d < radius)
    w = np.abs(tau[:, None] - tau[None, :]) if weight == "pp" else d
    return adj, w


def clumpy_points(seed, n=600):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-10, 10, (6, 3))
    pts = centres[rng.integers(0, 6, n)] + rng.normal(0, 0.8, (n, 3))
    tau = rng.uniform(0, 1, n).astype(np.float32)
    tau[rng.random(n) < 0.3] = 0.25  # many equal scores -> zero-weight edges
    return pts, tau


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("weight", ["pp", "euclidean"])
@pytest.mark.parametrize("k", [5, 70])
def test_fast_equals_reference_equals_brute_force(seed, weight, k):
    pts, tau = clumpy_points(seed)
    fast = mutual_knn_graph(pts, tau, k=k, radius=2.0, weight=weight)
    ref = mutual_knn_graph_reference(pts, tau, k=k, radius=2.0, weight=weight)
    case = f"seed={seed} weight={weight} k={k}"
    np.testing.assert_array_equal(fast.indptr, ref.indptr, err_msg=case)
    np.testing.assert_array_equal(fast.indices, ref.indices, err_msg=case)
    np.testing.assert_allclose(fast.data, ref.data, rtol=0, atol=1e-12, err_msg=case)
    adj, w = brute_force_graph(pts, tau.astype(np.float64), k, 2.0, weight)
    dense = np.zeros(adj.shape, bool)
    coo = fast.tocoo()
    dense[coo.row, coo.col] = True
    assert (dense == adj).all(), f"{case}: {np.count_nonzero(dense != adj)} edges differ from brute force"
    np.testing.assert_allclose(coo.data, w[coo.row, coo.col], atol=1e-9, err_msg=case)
    assert (fast != fast.T).nnz == 0, f"{case}: not symmetric"
    assert fast.diagonal().sum() == 0 and not any(fast.indices[fast.indptr[i]:fast.indptr[i + 1]].tolist().count(i)
                                                   for i in range(0, len(pts), 50))


def test_zero_weight_edges_are_stored():
    # two tight groups with constant tau inside each: all in-group edges weigh exactly 0
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(0, 0.2, (30, 3)), rng.normal(5, 0.2, (30, 3))])
    tau = np.r_[np.full(30, 0.1), np.full(30, 0.9)].astype(np.float32)
    for fast in (True, False):
        g = mutual_knn_graph(pts, tau, k=70, radius=2.0, fast=fast)
        assert g.nnz == 2 * (30 * 29) // 1, f"fast={fast}: {g.nnz} stored edges"
        assert np.all(g.data == 0.0)
        assert g.count_nonzero() == 0  # they are all zeros, yet stored


def test_mutual_and_radius_hand_worked():
    # points on a line at 0, 1, 1.5, 4 (m); K = 1:
    # NN(0)=1, NN(1)=1.5, NN(1.5)=1, NN(4)=1.5 -> mutual pairs: (1, 1.5) only
    pts = np.array([[0, 0, 0], [1, 0, 0], [1.5, 0, 0], [4, 0, 0]], float)
    g = mutual_knn_graph(pts, k=1, radius=2.0, weight="euclidean")
    assert sorted(zip(*g.nonzero())) == [(1, 2), (2, 1)]
    np.testing.assert_allclose(g[1, 2], 0.5)
    # K = 3, r' = 2: everything is mutual, but 0-4 (4 m), 1-4 (3 m), 1.5-4 (2.5 m) are too long
    g = mutual_knn_graph(pts, k=3, radius=2.0, weight="euclidean")
    assert sorted(zip(*g.nonzero())) == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]


def test_small_and_input_untouched():
    assert mutual_knn_graph(np.zeros((0, 3)), np.zeros(0), k=70).shape == (0, 0)
    assert mutual_knn_graph(np.zeros((1, 3)), np.zeros(1), k=70).nnz == 0
    pts, tau = clumpy_points(9, n=100)
    p0, t0 = pts.copy(), tau.copy()
    mutual_knn_graph(pts, tau)
    np.testing.assert_array_equal(pts, p0)
    np.testing.assert_array_equal(tau, t0)
