"""Aggregation of repeated traversals, and the radius index the PP score queries.

MODEST compares each scan of an *origin* frame with the other passes of the same
place (``traversals.jsonl``): a traversal is the union of its scans (one every 2 m over
the window ahead of the origin), brought into a common frame through the world poses
(``pose/ID.txt`` is LiDAR-to-world).

Two implementations:

* the reference, :func:`aggregate_traversal`, does what the paper says: every scan of
  the traversal transformed into the origin's LiDAR frame, concatenated;
* the fast path keeps every cloud in **world** coordinates, so one index serves every
  origin frame that looks at the same scans. :class:`ScanCache` keeps per-scan world
  clouds (an LRU keyed by the scan id and the files' stat), and :class:`RadiusIndex` is a
  grid of half-radius x-y columns, points sorted by column then z layer, over the union
  of every scan a run of consecutive origin frames needs from one sequence, every point
  tagged with the scan it came from; a query counts only the scans of its frame's
  traversal (``group_mask``). Neighbouring origin frames of a sequence select mostly the
  same scans, so one index is built for a run of them instead of one per frame and
  traversal.

The count is exact: a float32 pass decides every point farther than float32 rounding
from ``r``, and the rest are decided by ``|p - q|^2 <= r^2`` in float64 in the order
``dx*dx + dy*dy + dz*dz``, which is how ``scipy.spatial.cKDTree.query_ball_point``
decides (points at exactly ``r`` count).
"""

from __future__ import annotations

import os
from collections import OrderedDict

import numpy as np
from numba import njit

from modest_bench.dataset import Dataset, Traversal
from modest_bench.errors import ContractError, DataError

__all__ = ["load_scan", "scan_to_world", "aggregate_traversal", "ScanCache", "RadiusIndex", "query_order"]

#: a grid spans at most this many cells an axis (the query order packs 21 bits an axis)
_AXIS_CELLS = (1 << 21) - 3
#: the cell is this much larger than r / 2, so that float rounding of the cell
#: coordinates can never put two points within ``r`` more than two cells apart
_CELL_MARGIN = 1.0 + 1e-7
#: up to this many columns (x, y cells) over the bounding box, a dense offset table;
#: beyond, only the occupied columns are kept, looked up by binary search
_DENSE_COLUMNS = 1 << 24
#: y is stored relative to blocks of this many columns: neighbouring columns of a row
#: then share a frame and are checked as one run of points
_Y_BLOCK = 32


# ----------------------------------------------------------------------------- scans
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
    what = f"frame {frame_id}" if role == "frame" else f"frame {frame_id} ({role})"
    try:
        pose = data.pose(frame_id)
    except ContractError as e:
        raise DataError(f"{what}: {e}") from None
    try:
        pts = data.points(frame_id)
    except ContractError as e:
        raise DataError(f"{what}: {e}") from None
    if len(pts) == 0:
        raise DataError(f"{what}: empty scan (0 points)")
    xyz = np.ascontiguousarray(pts[:, :3])
    if not np.isfinite(xyz.reshape(-1)).all():  # one flat pass; the row only on failure
        bad = int(np.flatnonzero(~np.isfinite(xyz).all(axis=1))[0])
        raise DataError(f"{what}: point {bad} has NaN coordinates")
    return xyz, pose


@njit(cache=True)
def _rigid(xyz, pose, out):
    for i in range(xyz.shape[0]):
        x = np.float64(xyz[i, 0])
        y = np.float64(xyz[i, 1])
        z = np.float64(xyz[i, 2])
        for k in range(3):
            out[i, k] = pose[k, 0] * x + pose[k, 1] * y + pose[k, 2] * z + pose[k, 3]


def scan_to_world(xyz: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) LiDAR-frame points -> (N, 3) float64 world points through a 4x4 pose."""
    xyz = np.ascontiguousarray(xyz)
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    out = np.empty((len(xyz), 3), np.float64)
    _rigid(xyz.reshape(-1, 3), np.ascontiguousarray(pose, np.float64), out)
    return out


def aggregate_traversal(data: Dataset, origin_id: str, traversal: Traversal,
                        origin_pose: np.ndarray | None = None) -> np.ndarray:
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
        # scan LiDAR -> world -> origin LiDAR, as one rigid transform
        m = world_to_origin @ pose
        parts.append(np.asarray(xyz, np.float64) @ m[:3, :3].T + m[:3, 3])
    if not parts:
        return np.zeros((0, 3))
    return np.concatenate(parts)


class ScanCache:
    """LRU of per-scan world clouds, bounded by a total number of points.

    The key is the scan id together with the size and modification time of its LiDAR
    and pose files, so a rewritten scan is never served stale.

    Parameters
    ----------
    max_points : int
        Points kept over all cached scans (float64, 24 bytes a point).
    """

    def __init__(self, max_points: int = 12_000_000):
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

    def world(self, data: Dataset, frame_id: str, role: str = "frame") -> np.ndarray:
        """(N, 3) float64 world points of a scan (checked as :func:`load_scan` does)."""
        key = self._key(data, frame_id)
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
            self.hits += 1
            return hit
        self.misses += 1
        xyz, pose = load_scan(data, frame_id, role)
        world = scan_to_world(xyz, pose)
        world.setflags(write=False)
        self._items[key] = world
        self._points += len(world)
        while self._points > self.max_points and len(self._items) > 1:
            _, old = self._items.popitem(last=False)
            self._points -= len(old)
        return world

    def size(self, data: Dataset, frame_id: str, role: str = "frame") -> int:
        """Points of a scan, from its file size when not cached (no read)."""
        hit = self._items.get(self._key(data, frame_id))
        if hit is not None:
            return len(hit)
        try:
            return os.path.getsize(data.path("velodyne", frame_id, ".bin")) // 16
        except OSError:
            return 0  # reported as missing when the scan is read

    def __len__(self) -> int:
        return len(self._items)


# ----------------------------------------------------------------------------- kernels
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
def _build_columns(pts, groups, n_groups, origin, inv_cell, nx, ny, nz, col_keys):
    """Sort points by (column, layer): a counting sort by layer, then a stable one by
    column. ``col_keys`` empty: columns are dense ``ix * ny + iy``; otherwise the sorted
    keys of the occupied columns, and a column is its position among them.

    Returns (start (ncols + 1,), perm (N,), px, py, pz float32, layer (N,) int32,
    group (N,) int32, group_start (G + 1,), group_pos (N,)): x relative to the point's
    column corner, y to the corner of its block of ``_Y_BLOCK`` columns (so float32
    keeps ~1e-7 m), z to the grid's origin; the group of each sorted point, and the
    sorted positions of each group's points (CSR), for masks."""
    n = pts.shape[0]
    a = 1.0 / inv_cell
    dense = col_keys.shape[0] == 0
    ncols = nx * ny if dense else col_keys.shape[0]
    col = np.empty(n, np.int32)
    lay = np.empty(n, np.int32)
    for i in range(n):
        key = _cell(pts[i, 0], origin[0], inv_cell) * ny + _cell(pts[i, 1], origin[1], inv_cell)
        col[i] = key if dense else np.searchsorted(col_keys, key)
        lay[i] = _cell(pts[i, 2], origin[2], inv_cell)
    start = _bin_starts(col, ncols)
    # stable counting sort by column, then within each column (a few dozen points, in
    # cache) a stable counting sort by layer: (column, layer, input order)
    fill = start[:-1].copy()
    by_col = np.empty(n, np.int32)
    for i in range(n):
        c = col[i]
        by_col[fill[c]] = i
        fill[c] += 1
    perm = np.empty(n, np.int32)
    hist = np.zeros(nz + 1, np.int64)
    for c in range(ncols):
        s0 = start[c]
        s1 = start[c + 1]
        if s1 - s0 < 2:
            if s1 > s0:
                perm[s0] = by_col[s0]
            continue
        lmin = lay[by_col[s0]]
        lmax = lmin
        for t in range(s0, s1):
            v = lay[by_col[t]]
            lmin = min(lmin, v)
            lmax = max(lmax, v)
        if lmin == lmax:
            for t in range(s0, s1):
                perm[t] = by_col[t]
            continue
        for v in range(lmax - lmin + 2):
            hist[v] = 0
        for t in range(s0, s1):
            hist[lay[by_col[t]] - lmin + 1] += 1
        hist[0] = s0
        for v in range(1, lmax - lmin + 2):
            hist[v] += hist[v - 1]
        for t in range(s0, s1):
            i = by_col[t]
            v = lay[i] - lmin
            perm[hist[v]] = i
            hist[v] += 1
    px = np.empty(n, np.float32)
    py = np.empty(n, np.float32)
    pz = np.empty(n, np.float32)
    pl = np.empty(n, np.int32)
    sg = np.empty(n, np.int32)
    group_start = _bin_starts(groups, n_groups)
    group_fill = group_start[:-1].copy()
    group_pos = np.empty(n, np.int32)
    for k in range(n):
        i = perm[k]
        g = groups[i]
        sg[k] = g
        group_pos[group_fill[g]] = k
        group_fill[g] += 1
        x = pts[i, 0]
        y = pts[i, 1]
        z = pts[i, 2]
        ix = _cell(x, origin[0], inv_cell)
        iy = _cell(y, origin[1], inv_cell)
        px[k] = x - (origin[0] + ix * a)
        py[k] = y - (origin[1] + (iy - iy % _Y_BLOCK) * a)
        pz[k] = z - origin[2]
        pl[k] = _cell(z, origin[2], inv_cell)
    return start, perm, px, py, pz, pl, sg, group_start, group_pos


@njit(cache=True)
def _query_order(queries, origin, inv_cell):
    """Queries sorted by cell, so consecutive queries share their column look-ups."""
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
def _float32_band(r2, a, nz):
    """float32 thresholds (lo, hi) around r^2: a float32 squared distance <= lo is
    within r for certain, one > hi beyond r for certain; in between, float64 decides.

    x and y are stored relative to a corner at most ``_Y_BLOCK + 4`` cells away
    (|v| < (_Y_BLOCK + 4) a + r), z to the grid origin (|v| < (nz + 4) a + r); each
    float32 coordinate and difference is off by at most u |v| (u = 2^-24), which bounds
    the error of the squared distance."""
    u = 2.0 ** -24
    r = np.sqrt(r2)
    exy = 3 * u * ((_Y_BLOCK + 4) * a + r)
    ez = 3 * u * ((nz + 4) * a + r)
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
def _range_count(px, py, pz, x, y, z, r2_lo, r2_hi):
    # a plain loop from 0 over slices and one int32 counter holding both counts (low
    # and high 16 bits): this form LLVM vectorises (an offset start, int64 counters or
    # two counters are two to four times slower). Fused multiply-adds only round less,
    # so the band of _float32_band still holds.
    c = np.int32(0)
    for j in range(px.shape[0]):
        dx = px[j] - x
        dy = py[j] - y
        dz = pz[j] - z
        s = dx * dx + dy * dy + dz * dz
        c += np.int32(s <= r2_lo) + (np.int32(s <= r2_hi) << 16)
    return c & 0xFFFF, c >> 16


@njit(cache=True)
def _run_count(px, py, pz, pts, perm, lo, hi, x32, y32, z32, qx, qy, qz, r2, r2_lo, r2_hi):
    """Exact count of the points [lo, hi) within r of the query."""
    cnt = np.int64(0)
    unsure = False
    for a in range(lo, hi, _RANGE_MAX):
        b = min(a + _RANGE_MAX, hi)
        c_lo, c_hi = _range_count(px[a:b], py[a:b], pz[a:b], x32, y32, z32, r2_lo, r2_hi)
        cnt += c_lo
        unsure |= c_hi != c_lo
    if not unsure:
        return cnt
    # a point within float32 rounding of r: count the run again on its own (the two
    # loops need not round alike), deciding those points in float64 in scipy's order
    # (point minus query, summed x, y, z)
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


@njit(cache=True)
def _count_kernel(queries, order, origin, inv_cell, nx, ny, nz, col_keys, start, perm, pts,
                  px, py, pz, pl, r2, out):
    a = 1.0 / inv_cell
    r2_lo, r2_hi = _float32_band(r2, a, nz)
    # a column is half the radius wide: neighbours lie within two columns and two layers
    los = np.zeros(25, np.int64)
    his = np.zeros(25, np.int64)
    prev_x = np.int64(-1 << 40)
    prev_y = prev_x
    prev_z = prev_x
    for ii in range(order.shape[0]):
        i = order[ii]
        qx = queries[i, 0]
        qy = queries[i, 1]
        qz = queries[i, 2]
        fx = np.floor((qx - origin[0]) * inv_cell)
        fy = np.floor((qy - origin[1]) * inv_cell)
        fz = np.floor((qz - origin[2]) * inv_cell)
        # far outside the grid (also keeps the float -> int conversion defined)
        if not (-3.0 <= fx <= nx + 2.0 and -3.0 <= fy <= ny + 2.0 and -3.0 <= fz <= nz + 2.0):
            out[i] = 0
            continue
        cx = np.int64(fx)
        cy = np.int64(fy)
        cz = np.int64(fz)
        if cx != prev_x or cy != prev_y or cz != prev_z:
            # the points of each of the 5 x 5 columns in layers cz - 2 .. cz + 2
            k = 0
            for ix in range(cx - 2, cx + 3):
                for iy in range(cy - 2, cy + 3):
                    c = _column(ix, iy, nx, ny, col_keys)
                    if c < 0 or start[c] == start[c + 1]:
                        los[k] = 0
                        his[k] = 0
                    else:
                        lo = _first_at_least(pl, start[c], start[c + 1], cz - 2)
                        los[k] = lo
                        his[k] = _first_at_least(pl, lo, start[c + 1], cz + 3)
                    k += 1
            prev_x = cx
            prev_y = cy
            prev_z = cz
        z32 = np.float32(qz - origin[2])
        cnt = np.int64(0)
        k = -1
        for ix in range(cx - 2, cx + 3):
            x0 = origin[0] + ix * a
            x32 = np.float32(qx - x0)
            # the column's x extent, widened far above the rounding of a point's cell
            dminx = max(x0 - 1e-7 - qx, 0.0, qx - (x0 + a + 1e-7))
            # columns of a row that pass the x-y test and lie back to back in memory (no
            # points of other layers between them: the common case on the ground) are
            # one run, so the vectorised loop sees long runs
            run_lo = 0
            run_hi = 0
            run_block = np.int64(-1)
            for iy in range(cy - 2, cy + 4):
                lo = 0
                hi = 0
                block = np.int64(-2)
                if iy < cy + 3:
                    k += 1
                    lo = los[k]
                    hi = his[k]
                    if lo < hi:
                        y0 = origin[1] + iy * a
                        dminy = max(y0 - 1e-7 - qy, 0.0, qy - (y0 + a + 1e-7))
                        if dminx * dminx + dminy * dminy > r2:
                            hi = lo
                        block = iy - iy % _Y_BLOCK
                    if lo >= hi:
                        continue
                    if block == run_block and lo == run_hi:
                        run_hi = hi
                        continue
                if run_lo < run_hi:
                    y32 = np.float32(qy - (origin[1] + run_block * a))
                    cnt += _run_count(px, py, pz, pts, perm, run_lo, run_hi, x32, y32, z32,
                                      qx, qy, qz, r2, r2_lo, r2_hi)
                run_lo = lo
                run_hi = hi
                run_block = block
        out[i] = cnt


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


@njit(cache=True)
def _group_ids(sizes):
    out = np.empty(sizes.sum(), np.int32)
    at = 0
    for g in range(sizes.shape[0]):
        out[at:at + sizes[g]] = g
        at += sizes[g]
    return out


class RadiusIndex:
    """Column grid for exact fixed-radius neighbour counts.

    Parameters
    ----------
    points : ndarray of shape (N, 3), metres
        Any common frame (world, for reuse across origin frames).
    radius : float
        The query radius r (metres); columns and layers are r / 2 a hair enlarged.
    groups : ndarray of shape (N,) of int, optional
        A tag per point (the scan it came from); :meth:`count` can restrict to a
        subset of tags. Default: all 0.

    Notes
    -----
    Points are sorted by x-y column (r / 2 square), then by z layer, so the points of
    one column within any run of layers are contiguous. A query visits the 5 x 5
    columns around it (queries go in cell order, so neighbours share the look-ups),
    skips those whose x-y square is beyond r, and checks the layers within two of its
    own in one vectorised float32 pass. Float32 can only be wrong within a bounded
    band around r (x and y are stored relative to their column, so that band is
    ~1e-7 m^2 wide); a point in the band is decided again in float64 in scipy's order.
    Counts therefore equal ``cKDTree(points).query_ball_point(q, r,
    return_length=True)``. Building is two counting sorts, O(N).
    """

    def __init__(self, points: np.ndarray, radius: float, groups: np.ndarray | None = None):
        pts = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
        self.radius = float(radius)
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be a finite float > 0, got {radius!r}")
        self.n = len(pts)
        if self.n >= 2**31 - 1:
            raise ValueError(f"{self.n} points: an index holds fewer than 2**31")
        groups = np.zeros(self.n, np.int32) if groups is None else np.asarray(groups)
        if groups.shape != (self.n,):
            raise ValueError(f"groups must have shape ({self.n},), got {groups.shape}")
        if self.n and (groups.min() < 0 or groups.max() >= 2**31 - 1):
            raise ValueError("groups must be ints in [0, 2**31 - 1)")
        self.n_groups = int(groups.max()) + 1 if self.n else 1
        groups = np.ascontiguousarray(groups, np.int32)
        self._inv_cell = 2.0 / (self.radius * _CELL_MARGIN)
        if self.n:
            lo, hi = _bounds(pts)
            span = (hi - lo) * self._inv_cell
            if np.any(span > _AXIS_CELLS - 6):
                raise ValueError(f"cloud spans {np.max(span):.0f} cells an axis; the grid "
                                 f"holds {_AXIS_CELLS - 6} (radius {self.radius} m)")
            # on the world lattice of cells (so one query order serves every index of this
            # radius), with two empty cells of margin below: neighbour cells are >= 0
            self._origin = (np.floor(lo * self._inv_cell) - 2.0) / self._inv_cell
            nx, ny, nz = (int(v) for v in np.floor((hi - self._origin) * self._inv_cell) + 3)
        else:
            self._origin = np.zeros(3)
            nx = ny = nz = 1
        self._shape = (nx, ny, nz)
        if nx * ny <= _DENSE_COLUMNS:
            self._col_keys = np.zeros(0, np.int64)
        else:
            ix = np.floor((pts[:, 0] - self._origin[0]) * self._inv_cell).astype(np.int64)
            iy = np.floor((pts[:, 1] - self._origin[1]) * self._inv_cell).astype(np.int64)
            self._col_keys = np.unique(ix * ny + iy)
        self._points = pts
        (self._start, self._perm, self._px, self._py, self._pz, self._layer, self._groups,
         self._group_start, self._group_pos) = _build_columns(pts, groups, self.n_groups, self._origin,
                                                              self._inv_cell, nx, ny, nz, self._col_keys)
        self._work_x = None  # see _x_for

    @classmethod
    def from_clouds(cls, clouds: list, radius: float) -> "RadiusIndex":
        """One index over several clouds (N_k, 3); the group of a point is its cloud's
        position in the list."""
        sizes = np.array([len(c) for c in clouds], np.int64)
        pts = np.empty((int(sizes.sum()), 3), np.float64)
        at = 0
        for c in clouds:
            pts[at:at + len(c)] = c
            at += len(c)
        return cls(pts, radius, _group_ids(sizes))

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
        if self._work_x is None:
            self._work_x = self._px.copy()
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
        px = self._px if group_mask is None else self._x_for(group_mask)
        if order is None:
            order = _query_order(q, self._origin, self._inv_cell)
        elif len(order) != len(q):
            raise ValueError(f"order has {len(order)} entries for {len(q)} queries")
        nx, ny, nz = self._shape
        _count_kernel(q, order, self._origin, self._inv_cell, nx, ny, nz, self._col_keys, self._start,
                      self._perm, self._points, px, self._py, self._pz, self._layer,
                      self.radius * self.radius, out)
        return out
