"""The build of :class:`~modest_bench.reference.aggregate.RadiusIndex`: points sorted
into r / 2 x-y columns, then r / 4 z layers, in strips of columns, transformed to world
while they are sorted in, and (with known queries) only the columns the queries can
reach. Also the query order (by cell) every index of one radius shares.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .scans import _to_world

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
