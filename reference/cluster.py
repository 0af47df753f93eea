"""DBSCAN on the point graph, and MODEST's PP-percentile cluster filter.

DBSCAN semantics are those of ``sklearn.cluster.DBSCAN(metric="precomputed")`` on a
sparse graph, reproduced exactly by the numba fast path:

* the neighbours of ``p`` are the *stored* entries of row ``p`` with weight ``<= eps``
  (a stored zero is a neighbour; an absent entry is not);
* ``p`` is its own neighbour: sklearn's ``fit`` sets the diagonal explicitly
  (``X.setdiag(X.diagonal())``), so a missing diagonal becomes a stored 0; a stored
  diagonal value counts only if it is ``<= eps``;
* ``p`` is a core point when it has ``>= min_samples`` neighbours;
* clusters are numbered 0, 1, ... in the order of their lowest-index core point
  (sklearn's ``dbscan_inner`` scans points in index order and expands each unlabelled
  core point); a border point reachable from several clusters takes the first one
  that reaches it, i.e. the lowest-numbered; everything else is noise, -1.

The graph must be canonical CSR (no duplicate entries), as
:func:`modest_bench.reference.graph.mutual_knn_graph` returns.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit

from modest_bench.errors import check_param

EPS_MODEST = 0.1
EPS_MODEST_PP = 1.0
MIN_SAMPLES = 10
ALPHA_PERCENTILE = 20.0
GAMMA = 0.7


def _check(graph, eps, min_samples, owner):
    check_param("eps", eps, eps > 0, "a float in (0, inf)", owner)
    check_param("min_samples", min_samples,
                isinstance(min_samples, (int, np.integer)) and min_samples >= 1, "an int >= 1", owner)
    if not sp.issparse(graph) or graph.shape[0] != graph.shape[1]:
        raise ValueError(f"{owner}: graph must be a square scipy.sparse matrix")
    return sp.csr_matrix(graph)


def dbscan_reference(graph, eps: float = EPS_MODEST, min_samples: int = MIN_SAMPLES) -> np.ndarray:
    """Cluster labels from scikit-learn's DBSCAN on the precomputed sparse graph.

    Parameters
    ----------
    graph : scipy.sparse matrix of shape (N, N), edge weights (stored zeros are edges)
    eps : float
        Neighbourhood threshold on the edge weight (0.1 MODEST, 1.0 MODEST-PP).
    min_samples : int
        Neighbours, the point itself included, that make a core point.

    Returns
    -------
    ndarray of shape (N,), int64; -1 is noise
    """
    from sklearn.cluster import DBSCAN

    graph = _check(graph, eps, min_samples, "dbscan")
    if graph.shape[0] == 0:
        return np.zeros(0, np.int64)
    return DBSCAN(eps=eps, min_samples=min_samples, metric="precomputed").fit(graph).labels_.astype(np.int64)


@njit(cache=True)
def _dbscan_csr(indptr, indices, data, eps, min_samples):
    n = indptr.shape[0] - 1
    core = np.zeros(n, np.bool_)
    for p in range(n):
        count = 0
        has_diag = False
        for e in range(indptr[p], indptr[p + 1]):
            if indices[e] == p:
                has_diag = True
            if data[e] <= eps:
                count += 1
        if not has_diag:
            count += 1  # the implicit diagonal sklearn stores as 0
        core[p] = count >= min_samples
    labels = np.full(n, -1, np.int64)
    stack = np.empty(max(1, indices.shape[0] + n), np.int64)
    label = 0
    for start in range(n):
        if labels[start] != -1 or not core[start]:
            continue
        top = 0
        stack[top] = start
        top += 1
        while top > 0:
            top -= 1
            p = stack[top]
            if labels[p] != -1:
                continue
            labels[p] = label
            if core[p]:
                for e in range(indptr[p], indptr[p + 1]):
                    q = indices[e]
                    if data[e] <= eps and labels[q] == -1:
                        stack[top] = q
                        top += 1
        label += 1
    return labels


def dbscan_graph(graph, eps: float = EPS_MODEST, min_samples: int = MIN_SAMPLES,
                 fast: bool = True) -> np.ndarray:
    """DBSCAN on the graph; labels identical to :func:`dbscan_reference`.

    Same parameters and result as :func:`dbscan_reference`; ``fast=False`` calls it.
    """
    if not fast:
        return dbscan_reference(graph, eps, min_samples)
    graph = _check(graph, eps, min_samples, "dbscan")
    return _dbscan_csr(graph.indptr.astype(np.int64), graph.indices.astype(np.int64),
                       graph.data.astype(np.float64), float(eps), int(min_samples))


def cluster_members(labels) -> list[np.ndarray]:
    """Point indices of each cluster 0..C-1, ascending (noise left out)."""
    labels = np.asarray(labels)
    n_clusters = int(labels.max()) + 1 if len(labels) else 0
    if n_clusters <= 0:
        return []
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n_clusters + 1))
    return [order[bounds[c]:bounds[c + 1]] for c in range(n_clusters)]


def pp_cluster_filter(labels, tau, percentile: float = ALPHA_PERCENTILE,
                      gamma: float = GAMMA) -> np.ndarray:
    """Which clusters MODEST keeps: the ``percentile``-th percentile of their tau <= gamma.

    A mobile object's points have low persistence; a cluster whose 20th percentile
    (alpha) of tau is above 0.7 (gamma) is mostly persistent background and is dropped.
    This is a grouped ``np.percentile`` (linear interpolation), already O(N log N) in
    NumPy, so it has no separate numba path.

    Parameters
    ----------
    labels : ndarray of shape (N,), cluster per point (-1 noise)
    tau : ndarray of shape (N,), PP score per point in [0, 1]
    percentile : float in [0, 100]
    gamma : float

    Returns
    -------
    ndarray of shape (C,), bool: keep cluster c
    """
    check_param("percentile", percentile, 0 <= percentile <= 100, "a float in [0, 100]",
                "pp_cluster_filter")
    tau = np.asarray(tau, np.float64)
    members = cluster_members(labels)
    return np.array([np.percentile(tau[m], percentile) <= gamma for m in members], bool)
