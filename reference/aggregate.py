"""Aggregation of repeated traversals, and the radius index the PP score queries.

Modules: :mod:`.scans` (checked scans, their cache, the reference aggregation),
:mod:`.grid_build` (the index build), :mod:`.grid_count` and :mod:`.count_lanes` (the
count kernels), :mod:`.arena` (buffer reuse); this module holds :class:`RadiusIndex`,
which ties them together, and re-exports the public names.

MODEST compares each scan of an *origin* frame with the other passes of the same
place (``traversals.jsonl``): a traversal is the union of its scans (one every 2 m over
the window ahead of the origin), brought into a common frame through the world poses
(``pose/ID.txt`` is LiDAR-to-world).

Two implementations:

* the reference, :func:`aggregate_traversal`, does what the paper says: every scan of
  the traversal transformed into the origin's LiDAR frame, concatenated;
* the fast path works in **world** coordinates, so one index serves every origin frame
  that looks at the same scans. :class:`ScanCache` keeps checked scans as read (float32,
  an LRU keyed by the scan id and the files' stat), and :class:`RadiusIndex` is a grid of
  r / 2 x-y columns, points sorted by column then r / 4 z layer, over the union of every
  scan a run of consecutive origin frames needs from one sequence (transformed to world
  while sorted in, and only the points those frames' queries can reach), every point
  tagged with the scan it came from; a query counts only the scans of its frame's
  traversal (``group_mask``). Neighbouring origin frames of a sequence select mostly the
  same scans, so one index is built for a run of them instead of one per frame and
  traversal. A query takes, over each of the 5 x 5 columns around it, only the layers
  its sphere reaches above that column; up to eight queries of one column go through
  those points together.

The count is exact: a float32 pass decides every point farther than float32 rounding
from ``r``, and the rest are decided by ``|p - q|^2 <= r^2`` in float64 in the order
``dx*dx + dy*dy + dz*dz``, which is how ``scipy.spatial.cKDTree.query_ball_point``
decides (points at exactly ``r`` count).
"""

from __future__ import annotations

import weakref

import numpy as np

from .arena import _ARENA, _Arena
from .grid_build import (_AXIS_CELLS, _CELL_MARGIN, _DENSE_COLUMNS, _LAYER_SPLIT, _STRIP_POINTS,
                         _bounds, _column_keys, _mark_queries, _query_order, _reach, _sort_strips, _strip_counts,
                         _strip_scatter, _unforeseen)
from .grid_count import _count_kernel, _patch_x
from .scans import (Scan, ScanCache, _world_bounds, aggregate_traversal, ego_mask, load_scan,  # noqa: F401
                    read_scan, scan_to_world, without_ego)

__all__ = ["Scan", "read_scan", "load_scan", "scan_to_world", "aggregate_traversal", "ScanCache", "RadiusIndex",
           "query_order", "ego_mask", "without_ego"]


def query_order(queries: np.ndarray, radius: float) -> np.ndarray:
    """The order :meth:`RadiusIndex.count` visits ``queries`` in (by cell); every index
    of the same radius shares the cell lattice, so one order serves them all."""
    q = np.ascontiguousarray(np.asarray(queries, np.float64).reshape(-1, 3))
    return _query_order(q, np.zeros(3), 2.0 / (float(radius) * _CELL_MARGIN))



_IDENTITY = np.eye(4)


def _world_cloud(pts: np.ndarray) -> tuple:
    """A float64 world cloud in :meth:`RadiusIndex._build`'s form."""
    if len(pts):
        lo, hi = _bounds(pts)
    else:
        lo = hi = np.zeros(3)
    return (pts, _IDENTITY, False, lo, hi)


class RadiusIndex:
    """Column grid for exact fixed-radius neighbour counts.

    Parameters
    ----------
    points : ndarray of shape (N, 3), metres
        Any common frame (world, for reuse across origin frames).
    radius : float
        The query radius r (metres); columns are r / 2 wide, layers r / 4 thick (a hair
        enlarged).
    groups : ndarray of shape (N,) of int, optional
        A tag per point (the scan it came from); :meth:`count` can restrict to a
        subset of tags. Default: all 0.

    Notes
    -----
    Points are sorted by x-y column, then by z layer, so the points of one column within
    any run of layers are contiguous. A query visits the 5 x 5 columns around it,
    skips those whose x-y square is beyond r, and over each of the others takes the
    layers the sphere reaches above that square (a per-column table gives their
    positions); those of back-to-back columns of a row are checked as one run in one
    vectorised float32 pass. Queries of one column within 0.3 m in z (up to eight, in
    the visiting order) share that pass: their union of layers, one distance each per
    point. Float32 can only be wrong within a bounded band around r (x and y are
    stored relative to their column, so that band is ~1e-7 m^2 wide); a run with a
    point in the band is decided again in float64 in scipy's order. Counts
    therefore equal ``cKDTree(points).query_ball_point(q, r, return_length=True)``.
    Building is O(N): the points go to strips of columns, then each strip is sorted in
    cache by two counting sorts.
    """

    def __init__(self, points: np.ndarray, radius: float, groups: np.ndarray | None = None):
        pts = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
        if groups is not None:
            groups = np.asarray(groups)
            if groups.shape != (len(pts),):
                raise ValueError(f"groups must have shape ({len(pts)},), got {groups.shape}")
            if len(pts) and (groups.min() < 0 or groups.max() >= 2**31 - 1):
                raise ValueError("groups must be ints in [0, 2**31 - 1)")
            groups = np.ascontiguousarray(groups, np.int32)
        self._build([_world_cloud(pts)], None if groups is None else [groups], radius)

    @classmethod
    def from_clouds(cls, clouds: list, radius: float) -> "RadiusIndex":
        """One index over several clouds (N_k, 3); the group of a point is its cloud's
        position in the list. The clouds are read in place, never concatenated."""
        self = cls.__new__(cls)
        self._build([_world_cloud(np.ascontiguousarray(np.asarray(c, np.float64).reshape(-1, 3))) for c in clouds],
                    None, radius)
        return self

    @classmethod
    def from_scans(cls, scans: list, radius: float, near: list | None = None) -> "RadiusIndex":
        """One index over the world points of several :class:`Scan` (group: the scan's
        position in the list), transformed while they are sorted in: the same points
        as ``from_clouds([s.world() for s in scans])``.

        ``near``: world query clouds (M_k, 3) known in advance. Then only the points
        that one of them could reach are indexed (those within two columns), and
        :meth:`count` takes only queries that lie in a column of one of them."""
        self = cls.__new__(cls)
        self._build([(s.points, s.pose, True, s.lo, s.hi) for s in scans], None, radius, near)
        return self

    def _build(self, clouds: list, groups: list | None, radius: float, near: list | None = None) -> None:
        """Sort the clouds' points into the grid. ``clouds``: (xyz, pose, transform, lo,
        hi) each (world bounds); ``groups``: an int32 array a cloud, or None for the
        cloud's position in the list; ``near``: see :meth:`from_scans`."""
        self.radius = float(radius)
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be a finite float > 0, got {radius!r}")
        self.n = int(sum(len(c[0]) for c in clouds))
        if self.n >= 2**31 - 1:
            raise ValueError(f"{self.n} points: an index holds fewer than 2**31")
        if groups is None:
            self.n_groups = max(len(clouds), 1)
        else:
            self.n_groups = max([int(g.max()) + 1 for g in groups if len(g)] + [1])
        self._inv_cell = 2.0 / (self.radius * _CELL_MARGIN)
        self._inv_layer = self._inv_cell * _LAYER_SPLIT
        filled = [(g, c) for g, c in enumerate(clouds) if len(c[0])]
        if filled:
            lo = np.min([c[3] for _, c in filled], axis=0)
            hi = np.max([c[4] for _, c in filled], axis=0)
            span = (hi - lo) * self._inv_cell
            if np.any(span > _AXIS_CELLS - 6):
                raise ValueError(f"cloud spans {np.max(span):.0f} cells an axis; the grid "
                                 f"holds {_AXIS_CELLS - 6} (radius {self.radius} m)")
            # on the world lattice of cells (so one query order serves every index of this
            # radius), with two empty cells of margin below: neighbour cells are >= 0
            self._origin = (np.floor(lo * self._inv_cell) - 2.0) / self._inv_cell
            nx, ny = (int(v) for v in np.floor((hi[:2] - self._origin[:2]) * self._inv_cell) + 3)
            nz = int(np.floor((hi[2] - self._origin[2]) * self._inv_layer)) + 3
        else:
            self._origin = np.zeros(3)
            nx = ny = nz = 1
        self._shape = (nx, ny, nz)
        if nx * ny <= _DENSE_COLUMNS:
            self._col_keys = np.zeros(0, np.int64)
        else:
            self._col_keys = np.unique(np.concatenate(
                [_column_keys(c[0], c[1], c[2], self._origin, self._inv_cell, ny) for _, c in filled]))
        ncols = nx * ny if self._col_keys.size == 0 else len(self._col_keys)
        keep = np.zeros(0, np.bool_)
        self._has_query = None
        if near is not None and self._col_keys.size == 0 and filled:
            self._has_query = np.zeros(ncols, np.bool_)
            for q in near:
                _mark_queries(np.ascontiguousarray(q, np.float64).reshape(-1, 3), self._origin, self._inv_cell,
                              nx, ny, self._has_query)
            keep = _reach(self._has_query, nx, ny)
        # strips of consecutive columns of ~_STRIP_POINTS points: the points go to their
        # strip's bucket first (a few hundred write streams), then each strip is sorted
        # in cache
        strip_shift = max(0, int(np.log2(max(ncols * _STRIP_POINTS / max(self.n, 1), 1.0))))
        counts = np.zeros((ncols >> strip_shift) + 2, np.int64)
        for _, c in filled:
            _strip_counts(c[0], c[1], c[2], self._origin, self._inv_cell, ny, self._col_keys, keep, strip_shift,
                          counts[1:])
        strip_start = np.cumsum(counts)
        fill = strip_start[:-1].copy()
        self.n = n = int(strip_start[-1])
        # the index's arrays share one buffer, the buckets another (see _Arena)
        kept = [((n, 3), np.float64)] + [((n,), np.float32)] * 4 + [((n,), np.int32)] * 3
        temp = [((n,), np.float32)] * 3 + [((n,), np.int32)] * 3
        self._buffer = _ARENA.take(_Arena.nbytes(kept))
        weakref.finalize(self, _ARENA.give, self._buffer)
        # _points: bucket order, for the float64 re-check; _work_x: see _x_for
        (self._points, self._px, self._py, self._pz, self._work_x, self._perm, self._layer,
         self._group_pos) = _ARENA.carve(self._buffer, kept)
        scratch = _ARENA.take(_Arena.nbytes(temp))
        b_px, b_py, b_pz, b_group, b_col, b_layer = _ARENA.carve(scratch, temp)
        no_groups = np.zeros(0, np.int32)
        for g, c in filled:
            _strip_scatter(c[0], c[1], c[2], no_groups if groups is None else groups[g], g, self._origin,
                           self._inv_cell, self._inv_layer, ny, self._col_keys, keep, strip_shift, fill, self._points,
                           b_px, b_py, b_pz, b_group, b_col, b_layer)
        (self._start, self._group_start, self._table_start, self._table_layer, self._table) = _sort_strips(
            strip_start, strip_shift, ncols, nz, self.n_groups, b_px, b_py, b_pz, b_group, b_col, b_layer,
            self._px, self._py, self._pz, self._perm, self._layer, self._group_pos)
        del b_px, b_py, b_pz, b_group, b_col, b_layer
        _ARENA.give(scratch)
        self._work_mask = None  # see _x_for

    def _x_for(self, group_mask) -> np.ndarray:
        """The sorted float32 x with the points of unmasked groups moved to +inf, where
        no distance can reach them: the kernel then needs no per-point mask. One working
        copy is patched from the previous mask: consecutive origin frames differ by a
        scan or two, so only those points are rewritten."""
        mask = np.zeros(max(self.n_groups, 1), np.bool_)
        gm = np.asarray(group_mask, np.bool_).reshape(-1)
        mask[:min(len(gm), len(mask))] = gm[:len(mask)]
        if mask.all():
            return self._px
        if self._work_mask is None:
            self._work_x[:] = self._px
            self._work_mask = np.ones_like(mask)
        _patch_x(self._work_x, self._px, self._group_pos, self._group_start, self._work_mask, mask)
        self._work_mask = mask
        return self._work_x

    def count(self, queries: np.ndarray, group_mask: np.ndarray | None = None,
              order: np.ndarray | None = None) -> np.ndarray:
        """Points within ``radius`` of each query (distance <= r counts).

        Parameters
        ----------
        queries : ndarray of shape (M, 3), same frame as the points
        group_mask : ndarray of shape (n_groups,) of bool, optional
            Count only points whose group is True. Default: every point.
        order : ndarray of shape (M,), optional
            :func:`query_order` of ``queries`` for this radius, when several indexes
            are queried with the same points (any permutation gives the same counts).

        Returns
        -------
        ndarray of shape (M,), int64
        """
        q = np.ascontiguousarray(np.asarray(queries, np.float64).reshape(-1, 3))
        out = np.zeros(len(q), np.int64)
        if not len(q) or not self.n:
            return out
        if self._has_query is not None and _unforeseen(q, self._origin, self._inv_cell, *self._shape[:2],
                                                       self._has_query) >= 0:
            raise ValueError("a query lies in no column of the queries this index was built near")
        px = self._px if group_mask is None else self._x_for(group_mask)
        if order is None:
            order = _query_order(q, self._origin, self._inv_cell)
        elif len(order) != len(q):
            raise ValueError(f"order has {len(order)} entries for {len(q)} queries")
        nx, ny, nz = self._shape
        _count_kernel(q, order, self._origin, self._inv_cell, self._inv_layer, nx, ny, nz, self._col_keys,
                      self._start, self._points, self._perm, px, self._py, self._pz, self._layer,
                      self._table_start, self._table_layer, self._table, self.radius * self.radius, out)
        return out
