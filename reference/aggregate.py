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
  hashed uniform voxel grid (half-radius cells) over the union of every scan a run of
  consecutive origin frames needs from one sequence, every point tagged with the scan
  it came from; a query counts only the scans of its frame's traversal
  (``group_mask``). Neighbouring origin frames of a sequence select mostly the same scans, so
  one index is built for a run of them instead of one per frame and traversal.

The count is exact: ``|p - q|^2 <= r^2`` computed in float64 in the order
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

__all__ = ["load_scan", "scan_to_world", "aggregate_traversal", "ScanCache", "RadiusIndex"]

#: bits per axis of a packed cell key; a grid spans at most 2**21 - 3 cells an axis
_BITS = 21
_AXIS_CELLS = (1 << _BITS) - 3
#: the cell is this much larger than r / 2, so that float rounding of the cell
#: coordinates can never put two points within ``r`` more than two cells apart
_CELL_MARGIN = 1.0 + 1e-7
_EMPTY = -1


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
    xyz = pts[:, :3]
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise DataError(f"{what}: point {bad} has NaN coordinates")
    return np.ascontiguousarray(xyz), pose


def scan_to_world(xyz: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) LiDAR-frame points -> (N, 3) float64 world points through a 4x4 pose."""
    xyz = np.asarray(xyz, np.float64)
    return xyz @ pose[:3, :3].T + pose[:3, 3]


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
def _cell_coords(x, y, z, origin, inv_cell):
    return (np.int64(np.floor((x - origin[0]) * inv_cell)),
            np.int64(np.floor((y - origin[1]) * inv_cell)),
            np.int64(np.floor((z - origin[2]) * inv_cell)))


@njit(cache=True)
def _pack(ix, iy, iz):
    return (ix << 42) | (iy << 21) | iz


@njit(cache=True)
def _slot(key, shift):
    # Fibonacci hashing on the packed key; uint64 throughout so numba never mixes in floats
    return np.int64((np.uint64(key) * np.uint64(11400714819323198485)) >> np.uint64(shift))


@njit(cache=True)
def _lookup(table_keys, table_cells, shift, key):
    mask = table_keys.shape[0] - 1
    s = _slot(key, shift)
    while True:
        k = table_keys[s]
        if k == key:
            return table_cells[s]
        if k == _EMPTY:
            return -1
        s = (s + 1) & mask


@njit(cache=True)
def _build_grid(xyz, groups, origin, inv_cell):
    """Bucket points by cell. Returns (table_keys, table_cells, shift, start, sx, sy, sz,
    sgroup): open-addressing hash of cell key -> cell number, the CSR offsets of the
    cells (ncells + 1,), and the coordinates (one array an axis, for vector loads) and
    groups of the points in cell order (stable within a cell)."""
    n = xyz.shape[0]
    keys = np.empty(n, np.int64)
    for i in range(n):
        ix, iy, iz = _cell_coords(xyz[i, 0], xyz[i, 1], xyz[i, 2], origin, inv_cell)
        keys[i] = _pack(ix, iy, iz)
    bits = 10
    while (1 << bits) < 2 * max(n // 4, 1):
        bits += 1
    table_keys = np.full(1 << bits, _EMPTY, np.int64)
    table_cells = np.empty(1 << bits, np.int64)
    cell_of = np.empty(n, np.int64)
    ncells = 0
    for i in range(n):
        key = keys[i]
        mask = table_keys.shape[0] - 1
        s = _slot(key, 64 - bits)
        while table_keys[s] != _EMPTY and table_keys[s] != key:
            s = (s + 1) & mask
        if table_keys[s] == key:
            cell_of[i] = table_cells[s]
            continue
        table_keys[s] = key
        table_cells[s] = ncells
        cell_of[i] = ncells
        ncells += 1
        if 2 * ncells > table_keys.shape[0]:
            # grow: rehash every cell into a table twice the size
            bits += 1
            new_keys = np.full(1 << bits, _EMPTY, np.int64)
            new_cells = np.empty(1 << bits, np.int64)
            nmask = new_keys.shape[0] - 1
            for t in range(table_keys.shape[0]):
                k = table_keys[t]
                if k == _EMPTY:
                    continue
                u = _slot(k, 64 - bits)
                while new_keys[u] != _EMPTY:
                    u = (u + 1) & nmask
                new_keys[u] = k
                new_cells[u] = table_cells[t]
            table_keys = new_keys
            table_cells = new_cells
    start = np.zeros(ncells + 1, np.int64)
    for i in range(n):
        start[cell_of[i] + 1] += 1
    for c in range(ncells):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    sx = np.empty(n, np.float64)
    sy = np.empty(n, np.float64)
    sz = np.empty(n, np.float64)
    sgroup = np.empty(n, np.int64)
    for i in range(n):
        c = cell_of[i]
        k = fill[c]
        sx[k] = xyz[i, 0]
        sy[k] = xyz[i, 1]
        sz[k] = xyz[i, 2]
        sgroup[k] = groups[i]
        fill[c] = k + 1
    return table_keys, table_cells, 64 - bits, start, sx, sy, sz, sgroup


@njit(cache=True)
def _query_order(queries, origin, inv_cell):
    """Queries sorted by cell, so consecutive queries share their neighbour lookups."""
    n = queries.shape[0]
    keys = np.empty(n, np.int64)
    for i in range(n):
        keys[i] = (np.int64(np.floor((queries[i, 0] - origin[0]) * inv_cell)) * 4194304
                   + np.int64(np.floor((queries[i, 1] - origin[1]) * inv_cell))) * 4194304 \
            + np.int64(np.floor((queries[i, 2] - origin[2]) * inv_cell))
    return np.argsort(keys, kind="mergesort")


@njit(cache=True)
def _masked_counts(start, sgroup, group_mask):
    """(points of the masked groups in each cell (ncells,), a 0/1 weight a point (N,))."""
    ncells = start.shape[0] - 1
    out = np.zeros(ncells, np.int64)
    weight = np.zeros(sgroup.shape[0], np.uint8)
    for c in range(ncells):
        k = 0
        for j in range(start[c], start[c + 1]):
            if group_mask[sgroup[j]]:
                weight[j] = 1
                k += 1
        out[c] = k
    return out, weight


@njit(cache=True)
def _count_kernel(queries, order, origin, inv_cell, table_keys, table_cells, shift, start, cell_counts,
                  sx, sy, sz, weight, r2, out):
    lim = np.int64(1) << 21
    a = 1.0 / inv_cell
    # cells are widened by this much when deciding "wholly outside" / "wholly inside",
    # far above the rounding of a point's cell assignment, so both decisions are safe
    eps = 1e-7
    span = 2  # a cell is half the radius: neighbours within two cells
    width = 2 * span + 1
    nb = np.full(width * width * width, -1, np.int64)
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
        if not (-4.0 <= fx <= lim + 3.0 and -4.0 <= fy <= lim + 3.0 and -4.0 <= fz <= lim + 3.0):
            out[i] = 0
            continue
        cx = np.int64(fx)
        cy = np.int64(fy)
        cz = np.int64(fz)
        if cx != prev_x or cy != prev_y or cz != prev_z:
            k = 0
            for ix in range(cx - span, cx + span + 1):
                for iy in range(cy - span, cy + span + 1):
                    for iz in range(cz - span, cz + span + 1):
                        if ix < 0 or ix >= lim or iy < 0 or iy >= lim or iz < 0 or iz >= lim:
                            nb[k] = -1
                        else:
                            nb[k] = _lookup(table_keys, table_cells, shift, _pack(ix, iy, iz))
                        k += 1
            prev_x = cx
            prev_y = cy
            prev_z = cz
        cnt = 0
        k = -1
        for ix in range(cx - span, cx + span + 1):
            lx = origin[0] + ix * a - eps
            hx = lx + a + 2 * eps
            dminx = max(lx - qx, 0.0, qx - hx)
            dmaxx = max(qx - lx, hx - qx)
            for iy in range(cy - span, cy + span + 1):
                ly = origin[1] + iy * a - eps
                hy = ly + a + 2 * eps
                dminy = max(ly - qy, 0.0, qy - hy)
                dmaxy = max(qy - ly, hy - qy)
                for iz in range(cz - span, cz + span + 1):
                    k += 1
                    c = nb[k]
                    if c < 0:
                        continue
                    lz = origin[2] + iz * a - eps
                    hz = lz + a + 2 * eps
                    dminz = max(lz - qz, 0.0, qz - hz)
                    if dminx * dminx + dminy * dminy + dminz * dminz > r2:
                        continue
                    dmaxz = max(qz - lz, hz - qz)
                    if dmaxx * dmaxx + dmaxy * dmaxy + dmaxz * dmaxz < r2:
                        cnt += cell_counts[c]  # the whole cell is within r
                        continue
                    # branch-free, so LLVM can vectorise it; weight 0 = not in the traversal
                    for j in range(start[c], start[c + 1]):
                        # scipy's order: point minus query, summed x, y, z
                        d = sx[j] - qx
                        s = d * d
                        d = sy[j] - qy
                        s += d * d
                        d = sz[j] - qz
                        s += d * d
                        cnt += weight[j] * (s <= r2)
        out[i] = cnt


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
    out = np.empty(sizes.sum(), np.int64)
    at = 0
    for g in range(sizes.shape[0]):
        out[at:at + sizes[g]] = g
        at += sizes[g]
    return out


class RadiusIndex:
    """Hashed uniform voxel grid for exact fixed-radius neighbour counts.

    Parameters
    ----------
    points : ndarray of shape (N, 3), metres
        Any common frame (world, for reuse across origin frames).
    radius : float
        The query radius r (metres); the cell is r / 2 a hair enlarged.
    groups : ndarray of shape (N,) of int, optional
        A tag per point (the scan it came from); :meth:`count` can restrict to a
        subset of tags. Default: all 0.

    Notes
    -----
    Building is O(N). A query looks at the 5 x 5 x 5 half-radius cells around it
    (queries are visited in cell order, so neighbours share the hash lookups): a cell
    wholly beyond r is skipped, a cell wholly within r adds its count at once (as a
    k-d tree adds a whole node), and only the cells the sphere cuts are checked point
    by point, exactly; so counts equal ``cKDTree(points).query_ball_point(q, r,
    return_length=True)``.
    """

    def __init__(self, points: np.ndarray, radius: float, groups: np.ndarray | None = None):
        pts = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
        self.radius = float(radius)
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be a finite float > 0, got {radius!r}")
        self.n = len(pts)
        groups = np.zeros(self.n, np.int64) if groups is None else np.asarray(groups, np.int64)
        if groups.shape != (self.n,):
            raise ValueError(f"groups must have shape ({self.n},), got {groups.shape}")
        self.n_groups = int(groups.max()) + 1 if self.n else 1
        # half-radius cells: dense neighbourhoods are mostly whole cells, counted at once
        self._inv_cell = 2.0 / (self.radius * _CELL_MARGIN)
        if self.n:
            lo, hi = _bounds(pts)
            span = (hi - lo) * self._inv_cell
            if np.any(span > _AXIS_CELLS - 3):
                raise ValueError(f"cloud spans {np.max(span):.0f} cells an axis; the grid "
                                 f"holds {_AXIS_CELLS - 3} (radius {self.radius} m)")
            # two empty cells of margin below, so every neighbour cell of a point is >= 0
            self._origin = lo - 2.0 / self._inv_cell
        else:
            self._origin = np.zeros(3)
        (self._keys, self._cells, self._shift, self._start, self._sx, self._sy, self._sz,
         self._sgroup) = _build_grid(pts, np.ascontiguousarray(groups), self._origin, self._inv_cell)
        self._all_counts = (np.diff(self._start), np.ones(self.n, np.uint8))
        self._mask_counts: dict = {}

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

    def count(self, queries: np.ndarray, group_mask: np.ndarray | None = None) -> np.ndarray:
        """Points within ``radius`` of each query (distance <= r counts).

        Parameters
        ----------
        queries : ndarray of shape (M, 3), same frame as the points
        group_mask : ndarray of shape (n_groups,) of bool, optional
            Count only points whose group is True. Default: every point.

        Returns
        -------
        ndarray of shape (M,), int64
        """
        q = np.ascontiguousarray(np.asarray(queries, np.float64).reshape(-1, 3))
        out = np.zeros(len(q), np.int64)
        if not len(q) or not self.n:
            return out
        use_mask = group_mask is not None
        if use_mask:
            mask = np.zeros(max(self.n_groups, 1), np.bool_)
            gm = np.asarray(group_mask, np.bool_).reshape(-1)
            mask[:min(len(gm), len(mask))] = gm[:len(mask)]
            key = mask.tobytes()
            if key not in self._mask_counts:
                # a handful of masks per index (one per traversal of each origin frame)
                if len(self._mask_counts) >= 4:
                    self._mask_counts.clear()
                self._mask_counts[key] = _masked_counts(self._start, self._sgroup, mask)
            cell_counts, weight = self._mask_counts[key]
        else:
            cell_counts, weight = self._all_counts
        order = _query_order(q, self._origin, self._inv_cell)
        _count_kernel(q, order, self._origin, self._inv_cell, self._keys, self._cells, self._shift,
                      self._start, cell_counts, self._sx, self._sy, self._sz, weight,
                      self.radius * self.radius, out)
        return out
