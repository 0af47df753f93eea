"""Aggregation of repeated traversals, and the radius index the PP score queries.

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

import ctypes
import os
import sys
import weakref
from collections import OrderedDict
from typing import NamedTuple

import numpy as np
from numba import njit

from modest_bench.dataset import Dataset, Traversal
from modest_bench.errors import ContractError, DataError

__all__ = ["Scan", "read_scan", "load_scan", "scan_to_world", "aggregate_traversal", "ScanCache", "RadiusIndex",
           "query_order", "ego_mask", "without_ego"]

#: a grid spans at most this many cells an axis (the query order packs 21 bits an axis)
_AXIS_CELLS = (1 << 21) - 3
#: the cell is this much larger than r / 2, so that float rounding of the cell
#: coordinates can never put two points within ``r`` more than two cells apart
_CELL_MARGIN = 1.0 + 1e-7
#: up to this many columns (x, y cells) over the bounding box, a dense offset table;
#: beyond, only the occupied columns are kept, looked up by binary search
_DENSE_COLUMNS = 1 << 24
#: layers are this many times thinner than columns are wide (r / 4): the layers a
#: query checks follow the sphere over each column more closely
_LAYER_SPLIT = 2
#: the build sorts the points into strips of columns of about this many points first
_STRIP_POINTS = 8192
#: y is stored relative to blocks of this many columns: neighbouring columns of a row
#: then share a frame and are checked as one run of points
_Y_BLOCK = 32


# ----------------------------------------------------------------------------- scans
class Scan(NamedTuple):
    """One checked scan: ``points`` (N, 4) float32 as read (x y z intensity, LiDAR frame),
    ``pose`` (4, 4) LiDAR-to-world, ``lo`` / ``hi`` (3,) world bounds of its points
    (a hair enlarged)."""

    points: np.ndarray
    pose: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @property
    def xyz(self) -> np.ndarray:
        return self.points[:, :3]

    def world(self) -> np.ndarray:
        """(N, 3) float64 world points."""
        return scan_to_world(self.points, self.pose)


@njit(cache=True)
def _first_bad_and_bounds(pts):
    """The first point with a NaN/inf coordinate (-1 if none), and the x y z bounds."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for i in range(pts.shape[0]):
        for a in range(3):
            v = np.float64(pts[i, a])
            if not np.isfinite(v):
                return i, lo, hi
            lo[a] = min(lo[a], v)
            hi[a] = max(hi[a], v)
    return -1, lo, hi


def _world_bounds(lo, hi, pose):
    """World bounds of a LiDAR-frame box (its 8 corners through the pose), widened far
    above the rounding of the transform."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    world = corners @ pose[:3, :3].T + pose[:3, 3]
    pad = 1e-6 + 1e-12 * np.abs(world).max()
    return world.min(axis=0) - pad, world.max(axis=0) + pad


def read_scan(data: Dataset, frame_id: str, role: str = "frame") -> Scan:
    """Read and check one scan and its pose (see :func:`load_scan`)."""
    what = f"frame {frame_id}" if role == "frame" else f"frame {frame_id} ({role})"
    try:
        pose = np.ascontiguousarray(data.pose(frame_id), np.float64)
    except ContractError as e:
        raise DataError(f"{what}: {e}") from None
    try:
        pts = np.ascontiguousarray(data.points(frame_id), np.float32)
    except ContractError as e:
        raise DataError(f"{what}: {e}") from None
    if len(pts) == 0:
        raise DataError(f"{what}: empty scan (0 points)")
    bad, lo, hi = _first_bad_and_bounds(pts)
    if bad >= 0:
        raise DataError(f"{what}: point {bad} has NaN coordinates")
    pts.setflags(write=False)
    return Scan(pts, pose, *_world_bounds(lo, hi, pose))


def load_scan(data: Dataset, frame_id: str, role: str = "frame") -> tuple[np.ndarray, np.ndarray]:
    """Read and check one scan and its pose.

    Parameters
    ----------
    data : Dataset
    frame_id : str
    role : str
        How the frame is used, for error messages (e.g. ``"traversal s07 of frame 000123"``).

    Returns
    -------
    xyz : ndarray of shape (N, 3), float32, metres, KITTI LiDAR frame
    pose : ndarray of shape (4, 4), float64, LiDAR-to-world

    Raises
    ------
    DataError
        Missing or malformed scan or pose, an empty scan, or a point with a NaN/inf
        coordinate; the message names the frame.
    """
    scan = read_scan(data, frame_id, role)
    return np.ascontiguousarray(scan.xyz), scan.pose


@njit(cache=True, inline="always")
def _to_world(xyz, i, pose, k):
    # the one formula of LiDAR -> world, shared by every path (so they agree bit for bit)
    return (pose[k, 0] * np.float64(xyz[i, 0]) + pose[k, 1] * np.float64(xyz[i, 1])
            + pose[k, 2] * np.float64(xyz[i, 2]) + pose[k, 3])


@njit(cache=True)
def _rigid(xyz, pose, out):
    for i in range(xyz.shape[0]):
        for k in range(3):
            out[i, k] = _to_world(xyz, i, pose, k)


def scan_to_world(xyz: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) LiDAR-frame points (or (N, 4) with intensity) -> (N, 3) float64 world points
    through a 4x4 pose."""
    xyz = np.ascontiguousarray(xyz)
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    xyz = xyz.reshape(len(xyz), -1)
    out = np.empty((len(xyz), 3), np.float64)
    _rigid(xyz, np.ascontiguousarray(pose, np.float64), out)
    return out


def ego_mask(points, ego_box) -> np.ndarray:
    """(N,) bool: the points *outside* the ego vehicle's box ``(x0, x1, y0, y1)``, LiDAR
    frame, x in [x0, x1) and y in [y0, y1) being the car's own returns (nuScenes' roof
    LiDAR sees the car; the authors drop them from every traversal scan)."""
    x0, x1, y0, y1 = ego_box
    pts = np.asarray(points)
    return ~((pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1))


def without_ego(scan: Scan, ego_box) -> Scan:
    """The scan without the ego vehicle's points (bounds kept: still an enclosing box)."""
    if ego_box is None:
        return scan
    keep = ego_mask(scan.points, ego_box)
    return scan if keep.all() else Scan(np.ascontiguousarray(scan.points[keep]), scan.pose, scan.lo, scan.hi)


def aggregate_traversal(data: Dataset, origin_id: str, traversal: Traversal,
                        origin_pose: np.ndarray | None = None, ego_box=None) -> np.ndarray:
    """The reference aggregation: one traversal as a single cloud in the origin's frame.

    Parameters
    ----------
    data : Dataset
    origin_id : str
        The frame whose LiDAR frame the cloud is expressed in.
    traversal : Traversal
        ``sequence`` and the ``frames`` (scan ids) that make it up.
    origin_pose : ndarray of shape (4, 4), optional
        The origin's LiDAR-to-world pose, if already read.
    ego_box : (x0, x1, y0, y1) or None
        Drop each scan's points in this LiDAR-frame box first (:func:`ego_mask`).

    Returns
    -------
    ndarray of shape (sum of scan sizes, 3), float64, metres, origin LiDAR frame
        The scans in the order listed, points in file order.
    """
    if origin_pose is None:
        _, origin_pose = load_scan(data, origin_id)
    world_to_origin = np.linalg.inv(origin_pose)
    parts = []
    for fid in traversal.frames:
        xyz, pose = load_scan(data, fid, f"traversal {traversal.sequence} of frame {origin_id}")
        if ego_box is not None:
            xyz = xyz[ego_mask(xyz, ego_box)]
        # scan LiDAR -> world -> origin LiDAR, as one rigid transform
        m = world_to_origin @ pose
        parts.append(np.asarray(xyz, np.float64) @ m[:3, :3].T + m[:3, 3])
    if not parts:
        return np.zeros((0, 3))
    return np.concatenate(parts)


class ScanCache:
    """LRU of checked scans (:class:`Scan`, as read: float32), bounded by a total number
    of points.

    The key is the scan id together with the size and modification time of its LiDAR
    and pose files, so a rewritten scan is never served stale.

    Parameters
    ----------
    max_points : int
        Points kept over all cached scans (16 bytes a point).
    """

    def __init__(self, max_points: int = 16_000_000):
        self.max_points = int(max_points)
        self._items: OrderedDict = OrderedDict()
        self._points = 0
        self.hits = 0
        self.misses = 0

    @staticmethod
    def _key(data: Dataset, frame_id: str):
        stats = []
        for kind, ext in (("velodyne", ".bin"), ("pose", ".txt")):
            try:
                st = os.stat(data.path(kind, frame_id, ext))
                stats.append((st.st_size, st.st_mtime_ns))
            except OSError:
                stats.append(None)
        return (str(data.root.resolve()), frame_id, tuple(stats))

    def scan(self, data: Dataset, frame_id: str, role: str = "frame") -> Scan:
        """A checked scan (:func:`read_scan`), read once while it stays cached."""
        key = self._key(data, frame_id)
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
            self.hits += 1
            return hit
        self.misses += 1
        scan = read_scan(data, frame_id, role)
        self._items[key] = scan
        self._points += len(scan.points)
        while self._points > self.max_points and len(self._items) > 1:
            _, old = self._items.popitem(last=False)
            self._points -= len(old.points)
        return scan

    def world(self, data: Dataset, frame_id: str, role: str = "frame") -> np.ndarray:
        """(N, 3) float64 world points of a scan (checked as :func:`load_scan` does)."""
        return self.scan(data, frame_id, role).world()

    def __len__(self) -> int:
        return len(self._items)


# ----------------------------------------------------------------------------- build
@njit(cache=True)
def _cell(v, lo, inv_cell):
    return np.int64(np.floor((v - lo) * inv_cell))


@njit(cache=True)
def _bin_starts(keys, n_bins):
    """CSR offsets (n_bins + 1,) of a counting sort of ``keys`` (ints in [0, n_bins))."""
    start = np.zeros(n_bins + 1, np.int64)
    for i in range(keys.shape[0]):
        start[keys[i] + 1] += 1
    for b in range(n_bins):
        start[b + 1] += start[b]
    return start


@njit(cache=True)
def _column_of(x, y, origin, inv_cell, ny, col_keys):
    """The column of a point: ``ix * ny + iy``, or its position among ``col_keys``."""
    key = _cell(x, origin[0], inv_cell) * ny + _cell(y, origin[1], inv_cell)
    if col_keys.shape[0] == 0:
        return key
    return np.searchsorted(col_keys, key)


@njit(cache=True, inline="always")
def _point(xyz, i, pose, transform):
    if transform:
        return _to_world(xyz, i, pose, 0), _to_world(xyz, i, pose, 1), _to_world(xyz, i, pose, 2)
    return np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), np.float64(xyz[i, 2])


@njit(cache=True)
def _strip_counts(xyz, pose, transform, origin, inv_cell, ny, col_keys, keep, strip_shift, counts):
    """Add the points of a cloud (through ``pose`` when ``transform``) in each strip of
    ``2 ** strip_shift`` consecutive columns; only those of ``keep`` columns (when not
    empty)."""
    some = keep.shape[0] > 0
    dense = col_keys.shape[0] == 0
    # the loop is written twice: np.searchsorted in it slows the dense case threefold
    if dense:
        for i in range(xyz.shape[0]):
            x, y, _ = _point(xyz, i, pose, transform)
            c = _cell(x, origin[0], inv_cell) * ny + _cell(y, origin[1], inv_cell)
            if some and not keep[c]:
                continue
            counts[c >> strip_shift] += 1
    else:
        for i in range(xyz.shape[0]):
            x, y, _ = _point(xyz, i, pose, transform)
            c = _column_of(x, y, origin, inv_cell, ny, col_keys)
            if some and not keep[c]:
                continue
            counts[c >> strip_shift] += 1


@njit(cache=True, inline="always")
def _put(k, x, y, z, ix, iy, c, g, origin, a, inv_layer, b_xyz, b_px, b_py, b_pz, b_group, b_col, b_layer):
    b_xyz[k, 0] = x
    b_xyz[k, 1] = y
    b_xyz[k, 2] = z
    b_px[k] = x - (origin[0] + ix * a)
    b_py[k] = y - (origin[1] + (iy - iy % _Y_BLOCK) * a)
    b_pz[k] = z - origin[2]
    b_group[k] = g
    b_col[k] = c
    b_layer[k] = _cell(z, origin[2], inv_layer)


@njit(cache=True)
def _strip_scatter(xyz, pose, transform, groups, group, origin, inv_cell, inv_layer, ny, col_keys, keep,
                   strip_shift, fill, b_xyz, b_px, b_py, b_pz, b_group, b_col, b_layer):
    """Append the points of a cloud (through ``pose`` when ``transform``) to their strips'
    buckets: float64 and column-relative float32 coordinates, group (``groups``, or
    ``group`` for all when it is empty), column, layer. x is relative to the point's
    column corner, y to the corner of its block of ``_Y_BLOCK`` columns (float32 then
    keeps ~1e-7 m), z to the grid origin."""
    a = 1.0 / inv_cell
    per_point = groups.shape[0] > 0
    some = keep.shape[0] > 0
    if col_keys.shape[0] == 0:  # written twice, as in _strip_counts
        for i in range(xyz.shape[0]):
            x, y, z = _point(xyz, i, pose, transform)
            ix = _cell(x, origin[0], inv_cell)
            iy = _cell(y, origin[1], inv_cell)
            c = ix * ny + iy
            if some and not keep[c]:
                continue
            k = fill[c >> strip_shift]
            fill[c >> strip_shift] = k + 1
            _put(k, x, y, z, ix, iy, c, groups[i] if per_point else group, origin, a, inv_layer,
                 b_xyz, b_px, b_py, b_pz, b_group, b_col, b_layer)
    else:
        for i in range(xyz.shape[0]):
            x, y, z = _point(xyz, i, pose, transform)
            ix = _cell(x, origin[0], inv_cell)
            iy = _cell(y, origin[1], inv_cell)
            c = np.searchsorted(col_keys, ix * ny + iy)
            if some and not keep[c]:  # as _strip_counts: the two must agree
                continue
            k = fill[c >> strip_shift]
            fill[c >> strip_shift] = k + 1
            _put(k, x, y, z, ix, iy, c, groups[i] if per_point else group, origin, a, inv_layer,
                 b_xyz, b_px, b_py, b_pz, b_group, b_col, b_layer)


@njit(cache=True)
def _mark_queries(queries, origin, inv_cell, nx, ny, has_query):
    """Mark the (dense) columns that hold a query."""
    for i in range(queries.shape[0]):
        ix = _cell(queries[i, 0], origin[0], inv_cell)
        iy = _cell(queries[i, 1], origin[1], inv_cell)
        if 0 <= ix < nx and 0 <= iy < ny:
            has_query[ix * ny + iy] = True


@njit(cache=True)
def _reach(has_query, nx, ny):
    """Columns within two columns of one that holds a query: the only ones whose points
    a query can reach."""
    along_y = np.zeros(nx * ny, np.bool_)
    for ix in range(nx):
        for iy in range(ny):
            if has_query[ix * ny + iy]:
                for t in range(max(iy - 2, 0), min(iy + 3, ny)):
                    along_y[ix * ny + t] = True
    reach = np.zeros(nx * ny, np.bool_)
    for ix in range(nx):
        for iy in range(ny):
            if along_y[ix * ny + iy]:
                for t in range(max(ix - 2, 0), min(ix + 3, nx)):
                    reach[t * ny + iy] = True
    return reach


@njit(cache=True)
def _unforeseen(queries, origin, inv_cell, nx, ny, has_query):
    """The first query inside the grid in a column without a query given at build, or -1."""
    for i in range(queries.shape[0]):
        ix = _cell(queries[i, 0], origin[0], inv_cell)
        iy = _cell(queries[i, 1], origin[1], inv_cell)
        if 0 <= ix < nx and 0 <= iy < ny and not has_query[ix * ny + iy]:
            return i
    return -1


@njit(cache=True)
def _column_keys(xyz, pose, transform, origin, inv_cell, ny):
    out = np.empty(xyz.shape[0], np.int64)
    for i in range(xyz.shape[0]):
        x, y, _ = _point(xyz, i, pose, transform)
        out[i] = _cell(x, origin[0], inv_cell) * ny + _cell(y, origin[1], inv_cell)
    return out


@njit(cache=True, inline="always")
def _place(k, i, b_px, b_py, b_pz, b_group, b_layer, px, py, pz, perm, pl, group_pos, group_fill):
    """Bucket point i goes to sorted position k."""
    px[k] = b_px[i]
    py[k] = b_py[i]
    pz[k] = b_pz[i]
    perm[k] = i
    pl[k] = b_layer[i]
    g = b_group[i]
    group_pos[group_fill[g]] = k
    group_fill[g] += 1


@njit(cache=True)
def _sort_strips(strip_start, strip_shift, ncols, nz, n_groups, b_px, b_py, b_pz, b_group, b_col, b_layer,
                 px, py, pz, perm, pl, group_pos):
    """Within each strip's bucket (the buckets lie in column order, and hold a few
    thousand points: in cache), a counting sort by column, then in each column a stable
    counting sort by layer.

    Fills px, py, pz (N,) float32, perm (N,) the bucket position of each sorted point,
    pl (N,) its layer, group_pos (N,) the sorted positions of each group's points
    (CSR); returns (start (ncols + 1,), group_start (G + 1,), table_start (ncols + 1,),
    table_layer (ncols,), table (E,)). The layer table of column c is
    ``table[table_start[c]:table_start[c + 1]]``: entry e is the first sorted position of
    layer ``table_layer[c] + e`` or above, the last entry the column's end. A column
    with many more layers than points (a few points far apart in z) has no table; it is
    searched."""
    start = _bin_starts(b_col, ncols)
    group_start = _bin_starts(b_group, n_groups)
    group_fill = group_start[:-1].copy()
    table_start = np.zeros(ncols + 1, np.int64)
    table_layer = np.zeros(ncols, np.int32)
    strip_cols = 1 << strip_shift
    fill = np.empty(strip_cols + 1, np.int64)
    hist = np.zeros(nz + 2, np.int64)
    by_col = np.empty(0, np.int32)
    for s in range(strip_start.shape[0] - 1):
        b0 = strip_start[s]
        b1 = strip_start[s + 1]
        if b1 == b0:
            continue
        if by_col.shape[0] < b1 - b0:
            by_col = np.empty(2 * (b1 - b0), np.int32)
        c0 = s * strip_cols
        c1 = min(c0 + strip_cols, ncols)
        for c in range(c0, c1):
            fill[c - c0] = start[c] - b0
        for k in range(b0, b1):
            c = b_col[k] - c0
            by_col[fill[c]] = k
            fill[c] += 1
        for c in range(c0, c1):
            s0 = start[c]
            s1 = start[c + 1]
            if s1 == s0:
                continue
            lmin = b_layer[by_col[s0 - b0]]
            lmax = lmin
            for t in range(s0 - b0, s1 - b0):
                v = b_layer[by_col[t]]
                lmin = min(lmin, v)
                lmax = max(lmax, v)
            table_layer[c] = lmin
            if lmax - lmin + 2 <= 2 * (s1 - s0) + 16:
                table_start[c + 1] = lmax - lmin + 2
            if lmin == lmax:  # one layer (most of the ground): already in order
                for t in range(s0 - b0, s1 - b0):
                    _place(s0 + t - (s0 - b0), by_col[t], b_px, b_py, b_pz, b_group, b_layer, px, py, pz, perm,
                           pl, group_pos, group_fill)
                continue
            for v in range(lmax - lmin + 2):
                hist[v] = 0
            for t in range(s0 - b0, s1 - b0):
                hist[b_layer[by_col[t]] - lmin + 1] += 1
            hist[0] = s0
            for v in range(1, lmax - lmin + 2):
                hist[v] += hist[v - 1]
            for t in range(s0 - b0, s1 - b0):
                i = by_col[t]
                v = b_layer[i] - lmin
                k = hist[v]
                hist[v] = k + 1
                _place(k, i, b_px, b_py, b_pz, b_group, b_layer, px, py, pz, perm, pl, group_pos, group_fill)
    for c in range(ncols):
        table_start[c + 1] += table_start[c]
    table = np.empty(table_start[ncols], np.int32)
    for c in range(ncols):
        e0 = table_start[c]
        e1 = table_start[c + 1]
        if e1 == e0:
            continue
        lmin = table_layer[c]
        t = start[c]
        for e in range(e1 - e0 - 1):
            table[e0 + e] = t
            while t < start[c + 1] and pl[t] == lmin + e:
                t += 1
        table[e1 - 1] = start[c + 1]
    return start, group_start, table_start, table_layer, table


@njit(cache=True)
def _bounds(pts):
    lo = pts[0].copy()
    hi = pts[0].copy()
    for i in range(pts.shape[0]):
        for a in range(3):
            v = pts[i, a]
            if v < lo[a]:
                lo[a] = v
            if v > hi[a]:
                hi[a] = v
    return lo, hi


# ----------------------------------------------------------------------------- count
@njit(cache=True)
def _query_order(queries, origin, inv_cell):
    """Queries sorted by cell, so consecutive queries share their column look-ups and
    those of a column close in z go through the points together."""
    n = queries.shape[0]
    keys = np.empty(n, np.int64)
    for i in range(n):
        keys[i] = (_cell(queries[i, 0], origin[0], inv_cell) * 2097152
                   + _cell(queries[i, 1], origin[1], inv_cell)) * 2097152 \
            + _cell(queries[i, 2], origin[2], inv_cell)
    return np.argsort(keys, kind="mergesort")


@njit(cache=True)
def _first_at_least(layer, lo, hi, v):
    while lo < hi:
        m = (lo + hi) >> 1
        if layer[m] < v:
            lo = m + 1
        else:
            hi = m
    return lo


@njit(cache=True)
def _search_window(pl, s0, s1, layer0, layer1):
    """Sorted positions of the layers [layer0, layer1) of a column without a table."""
    lo = _first_at_least(pl, s0, s1, layer0)
    return lo, _first_at_least(pl, lo, s1, layer1)


@njit(cache=True)
def _float32_band(r2, a, z_extent):
    """float32 thresholds (lo, hi) around r^2: a float32 squared distance <= lo is
    within r for certain, one > hi beyond r for certain; in between, float64 decides.

    x and y are stored relative to a corner at most ``_Y_BLOCK + 4`` cells away
    (|v| < (_Y_BLOCK + 4) a + r), z to the grid origin (|v| < z_extent + r); each
    float32 coordinate and difference is off by at most u |v| (u = 2^-24), which bounds
    the error of the squared distance."""
    u = 2.0 ** -24
    r = np.sqrt(r2)
    exy = 3 * u * ((_Y_BLOCK + 4) * a + r)
    ez = 3 * u * (z_extent + r)
    tol = (2 * (2 * (r + exy) * exy + exy * exy) + 2 * (r + ez) * ez + ez * ez
           + 6 * u * (r2 + 1e-3) + 1e-15)
    lo = np.float32(r2 - tol)
    while np.float64(lo) > r2 - tol:
        lo = np.nextafter(lo, np.float32(0))
    hi = np.float32(r2 + tol)
    while np.float64(hi) < r2 + tol:
        hi = np.nextafter(hi, np.float32(np.inf))
    return lo, hi


#: the longest range :func:`_range_count` takes: both counts share one int32
_RANGE_MAX = 32767


@njit(cache=True, fastmath={"contract"})
def _range_count(px, py, pz, x, y, z, r2_lo, r2_hi, c):
    # both counts packed in one int32 (low and high 16 bits), a plain loop from 0 over
    # slices, the query read from and the count written to arrays: this form LLVM
    # vectorises 8 wide (an offset start, int64 or two counters are two to four times
    # slower, and scalar arguments and result make it 4 wide). Fused multiply-adds only
    # round less, so the band of _float32_band still holds.
    x0 = x[0]
    y0 = y[0]
    z0 = z[0]
    c0 = np.int32(0)
    for j in range(px.shape[0]):
        dx = px[j] - x0
        dy = py[j] - y0
        dz = pz[j] - z0
        s = dx * dx + dy * dy + dz * dz
        c0 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
    c[0] = c0


@njit(cache=True)
def _recount(px, py, pz, pts, perm, lo, hi, x32, y32, z32, qx, qy, qz, r2, r2_lo, r2_hi):
    """Exact count of the points [lo, hi) within r of the query, when a point lies within
    float32 rounding of r: those points are decided in float64 in scipy's order (point
    minus query, summed x, y, z). The whole run is counted again on its own: the
    vectorised loop and this one need not round alike."""
    cnt = 0
    for j in range(lo, hi):
        dx = px[j] - x32
        dy = py[j] - y32
        dz = pz[j] - z32
        s = dx * dx + dy * dy + dz * dz
        if s <= r2_lo:
            cnt += 1
        elif s <= r2_hi:
            p = perm[j]
            d = pts[p, 0] - qx
            t = d * d
            d = pts[p, 1] - qy
            t += d * d
            d = pts[p, 2] - qz
            t += d * d
            cnt += t <= r2
    return cnt


@njit(cache=True)
def _column(ix, iy, nx, ny, col_keys):
    if ix < 0 or ix >= nx or iy < 0 or iy >= ny:
        return -1
    key = ix * ny + iy
    if col_keys.shape[0] == 0:
        return key
    c = np.searchsorted(col_keys, key)
    if c < col_keys.shape[0] and col_keys[c] == key:
        return c
    return -1


@njit(cache=True, fastmath={"contract"})
def _range_count4(px, py, pz, x, y, z, r2_lo, r2_hi, c):
    """:func:`_range_count` for four queries at once (one pass over the points), into c."""
    x0 = x[0]
    x1 = x[1]
    x2 = x[2]
    x3 = x[3]
    y0 = y[0]
    y1 = y[1]
    y2 = y[2]
    y3 = y[3]
    z0 = z[0]
    z1 = z[1]
    z2 = z[2]
    z3 = z[3]
    c0 = np.int32(0)
    c1 = np.int32(0)
    c2 = np.int32(0)
    c3 = np.int32(0)
    for j in range(px.shape[0]):
        u = px[j]
        v = py[j]
        w = pz[j]
        dx = u - x0
        dy = v - y0
        dz = w - z0
        s = dx * dx + dy * dy + dz * dz
        c0 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x1
        dy = v - y1
        dz = w - z1
        s = dx * dx + dy * dy + dz * dz
        c1 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x2
        dy = v - y2
        dz = w - z2
        s = dx * dx + dy * dy + dz * dz
        c2 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x3
        dy = v - y3
        dz = w - z3
        s = dx * dx + dy * dy + dz * dz
        c3 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
    c[0] = c0
    c[1] = c1
    c[2] = c2
    c[3] = c3


@njit(cache=True, fastmath={"contract"})
def _range_count2(px, py, pz, x, y, z, r2_lo, r2_hi, c):
    """:func:`_range_count` for two queries at once, into c[0], c[1]."""
    x0 = x[0]
    x1 = x[1]
    y0 = y[0]
    y1 = y[1]
    z0 = z[0]
    z1 = z[1]
    c0 = np.int32(0)
    c1 = np.int32(0)
    for j in range(px.shape[0]):
        u = px[j]
        v = py[j]
        w = pz[j]
        dx = u - x0
        dy = v - y0
        dz = w - z0
        s = dx * dx + dy * dy + dz * dz
        c0 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x1
        dy = v - y1
        dz = w - z1
        s = dx * dx + dy * dy + dz * dz
        c1 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
    c[0] = c0
    c[1] = c1


@njit(cache=True, fastmath={"contract"})
def _range_count8(px, py, pz, x, y, z, r2_lo, r2_hi, c):
    """:func:`_range_count` for eight queries at once, into c. Written out lane by lane:
    scalar queries and counters are what LLVM vectorises over the points (an inner loop
    over an array of lanes is not)."""
    x0 = x[0]
    y0 = y[0]
    z0 = z[0]
    c0 = np.int32(0)
    x1 = x[1]
    y1 = y[1]
    z1 = z[1]
    c1 = np.int32(0)
    x2 = x[2]
    y2 = y[2]
    z2 = z[2]
    c2 = np.int32(0)
    x3 = x[3]
    y3 = y[3]
    z3 = z[3]
    c3 = np.int32(0)
    x4 = x[4]
    y4 = y[4]
    z4 = z[4]
    c4 = np.int32(0)
    x5 = x[5]
    y5 = y[5]
    z5 = z[5]
    c5 = np.int32(0)
    x6 = x[6]
    y6 = y[6]
    z6 = z[6]
    c6 = np.int32(0)
    x7 = x[7]
    y7 = y[7]
    z7 = z[7]
    c7 = np.int32(0)
    for j in range(px.shape[0]):
        u = px[j]
        v = py[j]
        w = pz[j]
        dx = u - x0
        dy = v - y0
        dz = w - z0
        s = dx * dx + dy * dy + dz * dz
        c0 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x1
        dy = v - y1
        dz = w - z1
        s = dx * dx + dy * dy + dz * dz
        c1 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x2
        dy = v - y2
        dz = w - z2
        s = dx * dx + dy * dy + dz * dz
        c2 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x3
        dy = v - y3
        dz = w - z3
        s = dx * dx + dy * dy + dz * dz
        c3 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x4
        dy = v - y4
        dz = w - z4
        s = dx * dx + dy * dy + dz * dz
        c4 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x5
        dy = v - y5
        dz = w - z5
        s = dx * dx + dy * dy + dz * dz
        c5 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x6
        dy = v - y6
        dz = w - z6
        s = dx * dx + dy * dy + dz * dz
        c6 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
        dx = u - x7
        dy = v - y7
        dz = w - z7
        s = dx * dx + dy * dy + dz * dz
        c7 += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
    c[0] = c0
    c[1] = c1
    c[2] = c2
    c[3] = c3
    c[4] = c4
    c[5] = c5
    c[6] = c6
    c[7] = c7


#: queries of one column (x-y cell) and within this many cells (0.3 m) in z of the
#: first go through the points together, up to _BLOCK at a time (in a pass of 2, 4 or
#: 8 lanes): they share the look-ups and the runs, one distance each per point
_BLOCK_DZ = 2.0
_BLOCK = 8


@njit(cache=True)
def _count_kernel(queries, order, origin, inv_cell, inv_layer, nx, ny, nz, col_keys, start, pts, perm,
                  px, py, pz, pl, table_start, table_layer, table, r2, out):
    a = 1.0 / inv_cell
    h_layer = 1.0 / inv_layer
    r2_lo, r2_hi = _float32_band(r2, a, (nz + 4) * h_layer)
    # columns are half the radius wide: neighbours lie within two columns
    cols = np.zeros(25, np.int64)
    col_e0 = np.zeros(25, np.int64)
    col_ne = np.zeros(25, np.int64)
    col_lm = np.zeros(25, np.int64)
    bq = np.zeros(_BLOCK, np.int64)  # the block's queries
    x32 = np.zeros(_BLOCK, np.float32)
    y32 = np.zeros(_BLOCK, np.float32)
    z32 = np.zeros(_BLOCK, np.float32)
    cnt = np.zeros(_BLOCK, np.int64)
    packed = np.zeros(_BLOCK, np.int32)
    prev_x = np.int64(-1 << 40)
    prev_y = prev_x
    n = order.shape[0]
    ii = 0
    while ii < n:
        i = order[ii]
        fx = np.floor((queries[i, 0] - origin[0]) * inv_cell)
        fy = np.floor((queries[i, 1] - origin[1]) * inv_cell)
        fz = np.floor((queries[i, 2] - origin[2]) * inv_layer)
        # far outside the grid (also keeps the float -> int conversions defined)
        if not (-3.0 <= fx <= nx + 2.0 and -3.0 <= fy <= ny + 2.0 and -8.0 <= fz <= nz + 8.0):
            out[i] = 0
            ii += 1
            continue
        # the block: the next queries of this column, close in z
        bq[0] = i
        nq = 1
        while nq < _BLOCK and ii + nq < n:
            j = order[ii + nq]
            if (np.floor((queries[j, 0] - origin[0]) * inv_cell) != fx
                    or np.floor((queries[j, 1] - origin[1]) * inv_cell) != fy
                    or abs(queries[j, 2] - queries[i, 2]) * inv_cell > _BLOCK_DZ):
                break
            bq[nq] = j
            nq += 1
        ii += nq
        lanes = 1 if nq == 1 else 2 if nq == 2 else 4 if nq <= 4 else _BLOCK  # the pass that takes them
        for t in range(nq, lanes):  # unused lanes repeat the first query
            bq[t] = i
        xlo = queries[i, 0]
        xhi = xlo
        ylo = queries[i, 1]
        yhi = ylo
        zlo = queries[i, 2]
        zhi = zlo
        for t in range(1, nq):
            j = bq[t]
            xlo = min(xlo, queries[j, 0])
            xhi = max(xhi, queries[j, 0])
            ylo = min(ylo, queries[j, 1])
            yhi = max(yhi, queries[j, 1])
            zlo = min(zlo, queries[j, 2])
            zhi = max(zhi, queries[j, 2])
        cx = np.int64(fx)
        cy = np.int64(fy)
        if cx != prev_x or cy != prev_y:
            # the 5 x 5 columns' tables, looked up once for every block of this column
            k = 0
            for ix in range(cx - 2, cx + 3):
                for iy in range(cy - 2, cy + 3):
                    c = _column(ix, iy, nx, ny, col_keys)
                    cols[k] = c if c >= 0 and start[c] < start[c + 1] else -1
                    if cols[k] >= 0:
                        col_e0[k] = table_start[c]
                        col_ne[k] = table_start[c + 1] - table_start[c]
                        col_lm[k] = table_layer[c]
                    k += 1
            prev_x = cx
            prev_y = cy
        for t in range(lanes):
            z32[t] = np.float32(queries[bq[t], 2] - origin[2])
            cnt[t] = 0
        zq_lo = (zlo - origin[2]) * inv_layer
        zq_hi = (zhi - origin[2]) * inv_layer
        k = -1
        for ix in range(cx - 2, cx + 3):
            x0 = origin[0] + ix * a
            for t in range(lanes):
                x32[t] = np.float32(queries[bq[t], 0] - x0)
            # from the block's box to the column's x extent, widened far above the
            # rounding of a point's cell
            dminx = max(x0 - 1e-7 - xhi, 0.0, xlo - (x0 + a + 1e-7))
            # the layer windows of the columns of a row that lie back to back in memory
            # (the common case on the ground) join into one run, so the vectorised loop
            # sees long runs
            run_lo = np.int64(0)
            run_hi = np.int64(0)
            run_block = np.int64(-1)
            for iy in range(cy - 2, cy + 4):
                lo = np.int64(0)
                hi = np.int64(0)
                block = np.int64(-2)
                if iy < cy + 3:
                    k += 1
                    c = cols[k]
                    if c < 0:
                        continue
                    y0 = origin[1] + iy * a
                    dminy = max(y0 - 1e-7 - yhi, 0.0, ylo - (y0 + a + 1e-7))
                    d2 = dminx * dminx + dminy * dminy
                    if d2 > r2:
                        continue
                    # the layers within reach of the block over this column's square
                    h = (np.sqrt(r2 - d2) + 1e-7) * inv_layer
                    l0 = np.int64(np.floor(zq_lo - h))
                    l1 = np.int64(np.floor(zq_hi + h)) + 1
                    e0 = col_e0[k]
                    ne = col_ne[k]
                    if ne > 0:
                        lm = col_lm[k]
                        lo = np.int64(table[e0 + min(max(l0 - lm, 0), ne - 1)])
                        hi = np.int64(table[e0 + min(max(l1 - lm, 0), ne - 1)])
                    else:  # rare: a column without a table
                        lo, hi = _search_window(pl, start[c], start[c + 1], l0, l1)
                    if lo >= hi:
                        continue
                    block = iy - iy % _Y_BLOCK
                    if block == run_block and lo == run_hi:
                        run_hi = hi
                        continue
                if run_lo < run_hi:
                    y0 = origin[1] + run_block * a
                    for t in range(lanes):
                        y32[t] = np.float32(queries[bq[t], 1] - y0)
                    for s0 in range(run_lo, run_hi, _RANGE_MAX):
                        s1 = min(s0 + _RANGE_MAX, run_hi)
                        if nq == 1:
                            _range_count(px[s0:s1], py[s0:s1], pz[s0:s1], x32, y32, z32, r2_lo, r2_hi, packed)
                        elif nq == 2:
                            _range_count2(px[s0:s1], py[s0:s1], pz[s0:s1], x32, y32, z32, r2_lo, r2_hi, packed)
                        elif nq <= 4:
                            _range_count4(px[s0:s1], py[s0:s1], pz[s0:s1], x32, y32, z32, r2_lo, r2_hi, packed)
                        else:
                            _range_count8(px[s0:s1], py[s0:s1], pz[s0:s1], x32, y32, z32, r2_lo, r2_hi, packed)
                        for t in range(nq):
                            c_lo = packed[t] & 0xFFFF
                            if c_lo == packed[t] >> 16:
                                cnt[t] += c_lo
                            else:
                                j = bq[t]
                                cnt[t] += _recount(px, py, pz, pts, perm, s0, s1, x32[t], y32[t], z32[t],
                                                   queries[j, 0], queries[j, 1], queries[j, 2], r2, r2_lo, r2_hi)
                run_lo = lo
                run_hi = hi
                run_block = block
        for t in range(nq):
            out[bq[t]] = cnt[t]


@njit(cache=True)
def _patch_x(work, px, group_pos, group_start, old_mask, new_mask):
    for g in range(new_mask.shape[0]):
        if old_mask[g] == new_mask[g]:
            continue
        for t in range(group_start[g], group_start[g + 1]):
            k = group_pos[t]
            work[k] = px[k] if new_mask[g] else np.inf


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


def _no_huge_pages(buf: np.ndarray) -> None:
    """Ask Linux for small pages for a fresh buffer. NumPy asks for transparent huge
    pages for large arrays; the kernel then compacts memory to find them at the first
    touch, 3 to 8 times slower than small pages here (1 GB: 1.2-2.8 s against 0.36 s).
    A buffer that is reused gains nothing from them afterwards."""
    if _MADVISE is None or buf.nbytes < (1 << 22):
        return
    start = -(-buf.ctypes.data // 4096) * 4096
    end = (buf.ctypes.data + buf.nbytes) // 4096 * 4096
    if end > start:
        _MADVISE(ctypes.c_void_p(start), ctypes.c_size_t(end - start), 15)  # MADV_NOHUGEPAGE


try:
    _MADVISE = ctypes.CDLL(None, use_errno=True).madvise if sys.platform.startswith("linux") else None
except (OSError, AttributeError):
    _MADVISE = None


class _Arena:
    """Large buffers handed from released indexes to the next ones.

    A run builds one index after another of about the same size; fresh memory costs a
    page fault every 4 KiB (on a virtual machine, many microseconds each), which is as
    much as the build itself. A released index gives its buffer back here (at most
    ``keep`` buffers are kept)."""

    def __init__(self, keep: int = 4):
        self.keep = keep
        self._free: list = []

    def take(self, nbytes: int) -> np.ndarray:
        """A uint8 buffer of at least ``nbytes`` (the smallest free one that fits, unless
        it is more than twice that large)."""
        fits = [b for b in self._free if nbytes <= b.nbytes <= 2 * nbytes + (1 << 20)]
        if fits:
            buf = min(fits, key=lambda b: b.nbytes)
            self._free = [b for b in self._free if b is not buf]
            return buf
        # a little room, so that the next index of about this size fits
        buf = np.empty(max(int(nbytes * 1.125), 1), np.uint8)
        _no_huge_pages(buf)
        return buf

    def give(self, buf: np.ndarray) -> None:
        self._free.append(buf)
        del self._free[:-self.keep]

    def carve(self, buf: np.ndarray, specs: list) -> list:
        """Arrays of (shape, dtype) laid out back to back (64-byte aligned) in ``buf``."""
        out, at = [], 0
        for shape, dtype in specs:
            dtype = np.dtype(dtype)
            size = int(np.prod(shape)) * dtype.itemsize
            out.append(buf[at:at + size].view(dtype).reshape(shape))
            at += (size + 63) // 64 * 64
        return out

    @staticmethod
    def nbytes(specs: list) -> int:
        return sum((int(np.prod(shape)) * np.dtype(dtype).itemsize + 63) // 64 * 64 for shape, dtype in specs)


_ARENA = _Arena()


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
