"""The point graph MODEST clusters on: mutual K-nearest neighbours within r'.

Two points ``p, q`` are joined when each is among the other's ``K`` nearest neighbours
(the point itself not counted) and they are closer than ``r'`` (3D, metres). The edge
weight is ``|tau_p - tau_q|`` (MODEST: neighbours with similar persistence belong to
the same object) or the Euclidean distance (the MODEST-PP baseline).

The graph is a symmetric ``scipy.sparse.csr_matrix`` whose stored entries are exactly
the edges, columns sorted within each row, no diagonal. A weight of 0 (two points with
equal tau) is an *explicit* stored zero and still an edge: DBSCAN on a precomputed
sparse graph treats stored entries as neighbours and absent ones as infinitely far, so
dropping zeros would cut the most similar pairs apart.

The reference builds the directed K-NN relation as a boolean sparse matrix and keeps
the entries that its transpose also has; the fast path does the mutual check and the
CSR assembly in one numba pass, scanning q's distance-sorted neighbour row for p only
up to p's distance. Both take neighbours from ``scipy.spatial.cKDTree``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit
from scipy.spatial import cKDTree

from modest_bench.errors import check_param

K = 70
RADIUS = 2.0
WEIGHTS = ("pp", "euclidean")


def _prepare(points, tau, k, radius, weight, owner):
    check_param("k", k, isinstance(k, (int, np.integer)) and k >= 1, "an int >= 1", owner)
    check_param("radius", radius, radius > 0, "a float in (0, inf)", owner)
    check_param("weight", weight, weight in WEIGHTS, f"one of {WEIGHTS}", owner)
    pts = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    if weight == "pp":
        if tau is None:
            raise ValueError(f"{owner}: weight='pp' needs tau")
        tau = np.ascontiguousarray(tau, dtype=np.float64).reshape(-1)
        if len(tau) != len(pts):
            raise ValueError(f"{owner}: tau has {len(tau)} values for {len(pts)} points")
    else:
        tau = np.zeros(len(pts))
    return pts, tau


def _empty(n):
    return sp.csr_matrix((np.zeros(0), np.zeros(0, np.int32), np.zeros(n + 1, np.int32)), shape=(n, n))


def _edge_weights(pts, tau, rows, cols, weight):
    if weight == "pp":
        return np.abs(tau[rows] - tau[cols])
    d = pts[rows] - pts[cols]
    # written out so the numba kernel can use the very same operation order
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])


def mutual_knn_graph_reference(points, tau=None, k: int = K, radius: float = RADIUS,
                               weight: str = "pp") -> sp.csr_matrix:
    """Mutual K-NN graph, readable NumPy/SciPy version.

    Parameters
    ----------
    points : ndarray of shape (N, 3+), metres
    tau : ndarray of shape (N,), PP score per point (needed for ``weight="pp"``)
    k : int
        Neighbours per point, the point itself not counted (K = 70).
    radius : float
        Edges only between points closer than this, metres (r' = 2.0).
    weight : {"pp", "euclidean"}

    Returns
    -------
    scipy.sparse.csr_matrix of shape (N, N), float64, symmetric, explicit zeros kept
    """
    pts, tau = _prepare(points, tau, k, radius, weight, "mutual_knn_graph")
    n = len(pts)
    if n < 2:
        return _empty(n)
    kk = min(k + 1, n)
    dist, idx = cKDTree(pts).query(pts, k=kk)
    dist, idx = dist.reshape(n, kk), idx.reshape(n, kk)
    rows, cols = [], []
    for p in range(n):
        # the point itself is normally first, but exact duplicates may come before it
        others = [(d, q) for d, q in zip(dist[p], idx[p]) if q != p][:k]
        for d, q in others:
            if d < radius:
                rows.append(p)
                cols.append(q)
    directed = sp.csr_matrix((np.ones(len(rows), bool), (rows, cols)), shape=(n, n))
    mutual = directed.multiply(directed.T).tocoo()  # q in N(p) and p in N(q)
    order = np.lexsort((mutual.col, mutual.row))
    r, c = mutual.row[order].astype(np.int64), mutual.col[order].astype(np.int64)
    w = _edge_weights(pts, tau, r, c, weight)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=n))])
    # build from (data, indices, indptr): this constructor stores zeros as given
    return sp.csr_matrix((w, c.astype(np.int32), indptr.astype(np.int32)), shape=(n, n))


@njit(cache=True)
def _mutual_csr(pts, tau, dist, idx, k, radius, use_pp):
    """CSR (data, indices, indptr) of the mutual K-NN graph from a radius-bounded K-NN
    query (rows sorted by distance, ``n`` marking "no more within the bound").
    Columns come out in distance order; the caller sorts them."""
    n = idx.shape[0]
    kk = idx.shape[1]
    # distance of each point's K-th nearest other point (inf when fewer within the bound):
    # p is among q's K nearest iff d(p, q) < kth[q], up to ties at kth[q] itself
    kth = np.full(n, np.inf)
    for q in range(n):
        seen = 0
        for j in range(kk):
            r = idx[q, j]
            if r == q:
                continue
            if r >= n:
                break
            seen += 1
            if seen == k:
                kth[q] = dist[q, j]
                break
    cols = np.empty(n * k, np.int32)
    deg = np.zeros(n + 1, np.int64)
    e = 0
    for p in range(n):
        taken = 0  # non-self neighbours seen: the K nearest, whatever their distance
        for j in range(kk):
            q = idx[p, j]
            if q == p:
                continue
            if taken == k or q >= n:
                break
            taken += 1
            dpq = dist[p, j]
            if not dpq < radius:
                break  # sorted: every later neighbour is at least as far
            if dpq < kth[q] - 1e-9:
                cols[e] = q
                e += 1
                deg[p + 1] += 1
                continue
            if dpq > kth[q] + 1e-9:
                continue
            # a near-tie with q's K-th distance: look p up in q's row. The row is sorted,
            # and p sits at distance dpq from q, so the scan can stop past dpq
            seen = 0
            for j2 in range(kk):
                r = idx[q, j2]
                if r == q:
                    continue
                if seen == k or r >= n or dist[q, j2] > dpq + 1e-9:
                    break
                seen += 1
                if r == p:
                    cols[e] = q
                    e += 1
                    deg[p + 1] += 1
                    break
    for p in range(n):
        deg[p + 1] += deg[p]
    data = np.empty(e, np.float64)
    for p in range(n):
        for m in range(deg[p], deg[p + 1]):
            q = cols[m]
            if use_pp:
                data[m] = abs(tau[p] - tau[q])
            else:
                dx = pts[p, 0] - pts[q, 0]
                dy = pts[p, 1] - pts[q, 1]
                dz = pts[p, 2] - pts[q, 2]
                data[m] = np.sqrt(dx * dx + dy * dy + dz * dz)
    return data, cols[:e].copy(), deg.astype(np.int32)


def mutual_knn_graph(points, tau=None, k: int = K, radius: float = RADIUS, weight: str = "pp",
                     fast: bool = True) -> sp.csr_matrix:
    """Mutual K-NN graph within ``radius`` (see the module docstring).

    Same parameters and result as :func:`mutual_knn_graph_reference`; ``fast=False``
    calls the reference. The fast path bounds the tree search by ``radius`` and does the
    mutual check in numba.
    """
    if not fast:
        return mutual_knn_graph_reference(points, tau, k, radius, weight)
    pts, tau = _prepare(points, tau, k, radius, weight, "mutual_knn_graph")
    n = len(pts)
    if n < 2:
        return _empty(n)
    kk = min(k + 1, n)
    dist, idx = cKDTree(pts).query(pts, k=kk, distance_upper_bound=radius)
    dist = np.ascontiguousarray(dist.reshape(n, kk))
    idx = np.ascontiguousarray(idx.reshape(n, kk), dtype=np.int64)
    data, indices, indptr = _mutual_csr(pts, tau, dist, idx, int(k), float(radius), weight == "pp")
    out = sp.csr_matrix((data, indices, indptr), shape=(n, n))
    out.sort_indices()  # canonical column order, as the reference (keeps stored zeros)
    return out
