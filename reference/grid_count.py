"""The count kernels of :class:`~modest_bench.reference.aggregate.RadiusIndex`: exact
fixed-radius neighbour counts over the sorted grid (:func:`_count_kernel`), with the
point runs counted 1, 2, 4 or 8 queries at a time by the lane kernels of
:mod:`.count_lanes` (generated from one template, :mod:`.lanes_template`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .count_lanes import _RANGE_MAX, _range_count, _range_count2, _range_count4, _range_count8
from .grid_build import _Y_BLOCK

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


#: queries of one column (x-y cell) and within this many cells (0.3 m) in z of the
#: first go through the points together, up to _BLOCK at a time (in a pass of 2, 4 or
#: 8 lanes): they share the look-ups and the runs, one distance each per point
_BLOCK_DZ = 2.0
_BLOCK = 8


@njit(cache=True)
def _count_kernel(queries, order, origin, inv_cell, inv_layer, nx, ny, nz, col_keys, start, pts, perm,
                  px, py, pz, pl, table_start, table_layer, table, r2, out):
    """``out[i]`` = the points of the index within r of ``queries[i]`` (distance <= r),
    exactly as ``cKDTree.query_ball_point(return_length=True)`` counts them.

    Arguments (all built by :meth:`RadiusIndex._build`; positional, because numba
    compiles a tuple of 21 arrays no faster and the call site is the only one):

    * ``queries`` (M, 3) float64 world points; ``order`` the visiting order
      (:func:`query_order`: by cell, so neighbouring queries share the column look-ups
      and consecutive queries of one column form a block);
    * the lattice: ``origin`` (3,) the grid corner (two empty cells of margin below
      every point), ``inv_cell`` = 1 / column width (r / 2, a hair enlarged),
      ``inv_layer`` = 1 / layer height (r / 4), ``nx, ny, nz`` the grid's cells;
      ``col_keys`` the sorted ``ix * ny + iy`` of the occupied columns when the grid
      is sparse (empty: dense, the key is the column);
    * the points, sorted by column then layer: column ``c`` holds
      ``[start[c], start[c + 1])``; ``pl`` their layer (non-decreasing within a
      column); ``px, py, pz`` float32 coordinates, x and y relative to the corner of
      the point's ``_Y_BLOCK``-column block of its row, z relative to ``origin`` (x is
      +inf for points of groups masked out, which no distance reaches); ``pts`` the
      float64 points and ``perm`` the row of ``pts`` of each sorted point, for the
      float64 re-check;
    * the layer tables: column ``c``'s entry ``table[table_start[c] + l - table_layer[c]]``
      is the first sorted position with layer >= l (clamped at both ends), so a run of
      layers is two look-ups (a column without a table is searched instead);
    * ``r2`` = r * r, float64.

    Invariants the count relies on: neighbours of a query lie in the 5 x 5 columns
    around its own (columns are r / 2 wide, enlarged so that rounding cannot move a
    point two columns further); a run never exceeds ``_RANGE_MAX`` points (the packed
    int32 counts); a run whose float32 counts within ``r2_lo`` and ``r2_hi``
    (:func:`_float32_band`) disagree is recounted in float64 (:func:`_recount`),
    every other point's float32 decision being provably the float64 one.
    """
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
