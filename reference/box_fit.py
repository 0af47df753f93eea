"""L-shape box fitting with the closeness criterion (Zhang et al., IV 2017).

For each heading ``theta`` in 0, 0.1, ..., 89.9 degrees the BEV points are projected
on ``e1 = (cos, sin)`` and ``e2 = (-sin, cos)``: ``C1 = X e1``, ``C2 = X e2``. Each axis
has two candidate edges (its min and max), and ``D1_i`` is point ``i``'s distance to
the nearer of them, ``min(c1_max - C1_i, C1_i - c1_min)``, likewise ``D2``. The
closeness score is

    beta(theta) = sum_i 1 / max(min(D1_i, D2_i), d0),   d0 = 0.01 m,

which rewards points lying on one of the rectangle's sides.

Edge choice: Zhang's Algorithm 4 picks the nearer edge per *axis* (the whole vector
``c1_max - C1`` or ``C1 - c1_min`` with the smaller 2-norm); the MODEST authors' code
picks it per *point*, as above, which is the default here (``edge_choice="point"``).
On a real KITTI car seen from behind at 13 m (realdata 000003) the per-axis rule
tilts the box by 18 deg, the per-point rule is within 3 deg of the label: the per-axis
rule assumes only two sides are visible, while the rounded rear and the inset cabin
put points near all four edges. ``edge_choice="axis"`` keeps the paper's rule. The heading with the
highest score (the first one on ties) gives the rectangle ``[c1_min, c1_max] x
[c2_min, c2_max]`` in the rotated frame. The box height spans from the ground plane
below the box centre (MODEST extends every seed down to the road) to the highest
point. The longer side is ``l``; ``yaw`` is its heading.

Seed bottoms: the fitter's bottom is ``min(plane below the centre, lowest cluster
point)``. The authors' code instead takes the lowest point of the *whole scan*
(ground included) strictly inside the box's footprint; :func:`footprint_bottoms` and
:func:`with_bottoms` do that, and the seeds use it by default (``box_bottom="scan"``).

Both paths perform the same floating-point operations in the same order (sums run
sequentially, as a loop does), so they choose the same angle even on exact ties --
e.g. the perfectly symmetric point sets of hand-made tests -- and return identical
boxes.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from modest_bench.errors import check_param

D0 = 0.01
ANGLE_STEP_DEG = 0.1
EDGE_CHOICES = ("point", "axis")


def heading_grid(step_deg: float = ANGLE_STEP_DEG):
    """Angles 0 <= theta < 90 deg in ``step_deg`` steps: (theta, cos, sin), radians."""
    n = int(round(90.0 / step_deg))
    theta = np.deg2rad(np.arange(n) * step_deg)
    return theta, np.cos(theta), np.sin(theta)


def _seq_sum(v):
    # sequential left-to-right sum (np.sum is pairwise): the numba loop's order
    return np.cumsum(v)[-1]


def closeness_scores_reference(xy, cos_t, sin_t, d0: float = D0, edge_choice: str = "point") -> np.ndarray:
    """Closeness score of every heading, NumPy, one heading at a time.

    Parameters
    ----------
    xy : ndarray of shape (M, 2), BEV points, metres
    cos_t, sin_t : ndarray of shape (T,), the headings
    d0 : float, metres
    edge_choice : {"point", "axis"}, see the module docstring

    Returns
    -------
    ndarray of shape (T,), float64
    """
    x, y = xy[:, 0], xy[:, 1]
    scores = np.empty(len(cos_t))
    for t in range(len(cos_t)):
        c, s = cos_t[t], sin_t[t]
        c1 = x * c + y * s
        c2 = y * c - x * s
        d1_max, d1_min = c1.max() - c1, c1 - c1.min()
        d2_max, d2_min = c2.max() - c2, c2 - c2.min()
        if edge_choice == "point":
            d1, d2 = np.minimum(d1_max, d1_min), np.minimum(d2_max, d2_min)
        else:
            d1 = d1_max if _seq_sum(d1_max * d1_max) < _seq_sum(d1_min * d1_min) else d1_min
            d2 = d2_max if _seq_sum(d2_max * d2_max) < _seq_sum(d2_min * d2_min) else d2_min
        scores[t] = _seq_sum(1.0 / np.maximum(np.minimum(d1, d2), d0))
    return scores


def _rectangle(xy, z, theta, c, s, ground):
    """Box (7,) from the chosen heading: extents in the rotated frame, z to the ground."""
    x, y = xy[:, 0], xy[:, 1]
    c1 = x * c + y * s
    c2 = y * c - x * s
    lo1, hi1, lo2, hi2 = c1.min(), c1.max(), c2.min(), c2.max()
    m1, m2 = (lo1 + hi1) * 0.5, (lo2 + hi2) * 0.5
    cx, cy = c * m1 - s * m2, s * m1 + c * m2
    length, width, yaw = hi1 - lo1, hi2 - lo2, theta
    if width > length:
        length, width, yaw = width, length, theta + np.pi / 2
    top = z.max()
    a, b, cc, d = ground
    bottom = min(-(a * cx + b * cy + d) / cc, z.min())
    return np.array([cx, cy, (top + bottom) * 0.5, length, width, top - bottom, yaw])


def fit_box_reference(points, plane, d0: float = D0, step_deg: float = ANGLE_STEP_DEG,
                      edge_choice: str = "point") -> np.ndarray:
    """One cluster's box, pure NumPy.

    Parameters
    ----------
    points : ndarray of shape (M, 3+), metres, LiDAR frame, M >= 1
    plane : array-like of shape (4,), the frame's ground plane (unit normal up)

    Returns
    -------
    ndarray of shape (7,): ``x y z l w h yaw`` (centre), ``l >= w``, yaw in [0, pi)
    """
    pts = np.asarray(points, np.float64)
    theta, cos_t, sin_t = heading_grid(step_deg)
    scores = closeness_scores_reference(pts[:, :2], cos_t, sin_t, d0, edge_choice)
    t = int(np.argmax(scores))
    return _rectangle(pts[:, :2], pts[:, 2], theta[t], cos_t[t], sin_t[t],
                      np.asarray(plane, np.float64))


@njit(cache=True)
def _fit_boxes_numba(pts, order, offsets, theta, cos_t, sin_t, d0, ground, per_point):
    n_boxes = offsets.shape[0] - 1
    out = np.empty((n_boxes, 7))
    a, b, cc, d = ground[0], ground[1], ground[2], ground[3]
    for k in range(n_boxes):
        lo, hi = offsets[k], offsets[k + 1]
        m = hi - lo
        x = np.empty(m)
        y = np.empty(m)
        z = np.empty(m)
        for i in range(m):
            x[i] = pts[order[lo + i], 0]
            y[i] = pts[order[lo + i], 1]
            z[i] = pts[order[lo + i], 2]
        c1 = np.empty(m)
        c2 = np.empty(m)
        best_t = 0
        best = -np.inf
        for t in range(theta.shape[0]):
            c, s = cos_t[t], sin_t[t]
            lo1, hi1, lo2, hi2 = np.inf, -np.inf, np.inf, -np.inf
            for i in range(m):
                c1[i] = x[i] * c + y[i] * s
                c2[i] = y[i] * c - x[i] * s
                lo1 = min(lo1, c1[i])
                hi1 = max(hi1, c1[i])
                lo2 = min(lo2, c2[i])
                hi2 = max(hi2, c2[i])
            s1max, s1min, s2max, s2min = 0.0, 0.0, 0.0, 0.0
            for i in range(m if not per_point else 0):
                u = hi1 - c1[i]
                s1max += u * u
                u = c1[i] - lo1
                s1min += u * u
                u = hi2 - c2[i]
                s2max += u * u
                u = c2[i] - lo2
                s2min += u * u
            use1max = s1max < s1min
            use2max = s2max < s2min
            score = 0.0
            for i in range(m):
                if per_point:
                    e1 = min(hi1 - c1[i], c1[i] - lo1)
                    e2 = min(hi2 - c2[i], c2[i] - lo2)
                else:
                    e1 = hi1 - c1[i] if use1max else c1[i] - lo1
                    e2 = hi2 - c2[i] if use2max else c2[i] - lo2
                score += 1.0 / max(min(e1, e2), d0)
            if score > best:
                best = score
                best_t = t
        c, s = cos_t[best_t], sin_t[best_t]
        lo1, hi1, lo2, hi2 = np.inf, -np.inf, np.inf, -np.inf
        top, zmin = -np.inf, np.inf
        for i in range(m):
            u = x[i] * c + y[i] * s
            v = y[i] * c - x[i] * s
            lo1 = min(lo1, u)
            hi1 = max(hi1, u)
            lo2 = min(lo2, v)
            hi2 = max(hi2, v)
            top = max(top, z[i])
            zmin = min(zmin, z[i])
        m1 = (lo1 + hi1) * 0.5
        m2 = (lo2 + hi2) * 0.5
        cx = c * m1 - s * m2
        cy = s * m1 + c * m2
        length, width, yaw = hi1 - lo1, hi2 - lo2, theta[best_t]
        if width > length:
            length, width, yaw = width, length, theta[best_t] + np.pi / 2
        bottom = min(-(a * cx + b * cy + d) / cc, zmin)
        out[k, 0] = cx
        out[k, 1] = cy
        out[k, 2] = (top + bottom) * 0.5
        out[k, 3] = length
        out[k, 4] = width
        out[k, 5] = top - bottom
        out[k, 6] = yaw
    return out


def fit_boxes(points, members, plane, d0: float = D0, step_deg: float = ANGLE_STEP_DEG,
              edge_choice: str = "point", fast: bool = True) -> np.ndarray:
    """Boxes of several clusters of one frame.

    Parameters
    ----------
    points : ndarray of shape (N, 3+), metres, LiDAR frame
    members : list of C int arrays, the point indices of each cluster (each non-empty)
    plane : array-like of shape (4,), the frame's ground plane
    d0 : float
        Closeness floor, metres (0.01).
    step_deg : float
        Heading step, degrees (0.1).
    edge_choice : {"point", "axis"}
        Nearer edge per point (MODEST's code, default) or per axis (Zhang's Algorithm 4).
    fast : bool
        numba (True) or a Python loop over clusters of :func:`fit_box_reference`.

    Returns
    -------
    ndarray of shape (C, 7): LiDAR boxes ``x y z l w h yaw`` (centre), ``l >= w``
    """
    check_param("d0", d0, d0 > 0, "a float in (0, inf)", "fit_boxes")
    check_param("step_deg", step_deg, 0 < step_deg <= 90, "a float in (0, 90]", "fit_boxes")
    check_param("edge_choice", edge_choice, edge_choice in EDGE_CHOICES, f"one of {EDGE_CHOICES}",
                "fit_boxes")
    pts = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    plane = np.asarray(plane, np.float64)
    if any(len(m) == 0 for m in members):
        raise ValueError("fit_boxes: every cluster needs at least one point")
    if not fast:
        return np.array([fit_box_reference(pts[m], plane, d0, step_deg, edge_choice)
                         for m in members]).reshape(-1, 7)
    if not members:
        return np.zeros((0, 7))
    order = np.concatenate([np.asarray(m, np.int64) for m in members])
    offsets = np.concatenate([[0], np.cumsum([len(m) for m in members])]).astype(np.int64)
    theta, cos_t, sin_t = heading_grid(step_deg)
    return _fit_boxes_numba(pts, order, offsets, theta, cos_t, sin_t, float(d0), plane,
                            edge_choice == "point")


# ----------------------------------------------------------------------------- bottoms
def footprint_bottoms_reference(points, boxes) -> np.ndarray:
    """Lowest z of the scan points strictly inside each box's BEV footprint (NumPy).

    Parameters
    ----------
    points : ndarray of shape (N, 3+), the whole scan (ground included), LiDAR frame
    boxes : ndarray of shape (K, 7), LiDAR boxes ``x y z l w h yaw``

    Returns
    -------
    ndarray of shape (K,), float64: the lowest z, NaN where no point is inside
    """
    pts = np.asarray(points, np.float64)[:, :3]
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    out = np.full(len(boxes), np.nan)
    for k, (x, y, _, l, w, _, yaw) in enumerate(boxes):
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = pts[:, 0] - x, pts[:, 1] - y
        u, v = dx * c + dy * s, -dx * s + dy * c
        inside = (np.abs(u) < l / 2) & (np.abs(v) < w / 2)
        if inside.any():
            out[k] = pts[inside, 2].min()
    return out


@njit(cache=True)
def _footprint_bottoms_numba(pts, boxes, out):
    for k in range(boxes.shape[0]):
        x, y, hl, hw = boxes[k, 0], boxes[k, 1], boxes[k, 3] / 2, boxes[k, 4] / 2
        c, s = np.cos(boxes[k, 6]), np.sin(boxes[k, 6])
        low = np.inf
        for i in range(pts.shape[0]):
            dx = pts[i, 0] - x
            dy = pts[i, 1] - y
            if abs(dx * c + dy * s) < hl and abs(-dx * s + dy * c) < hw:
                low = min(low, pts[i, 2])
        out[k] = low if low < np.inf else np.nan


def footprint_bottoms(points, boxes, fast: bool = True) -> np.ndarray:
    """Numba twin of :func:`footprint_bottoms_reference` (same decisions, same values)."""
    if not fast:
        return footprint_bottoms_reference(points, boxes)
    pts = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    boxes = np.ascontiguousarray(np.asarray(boxes, np.float64).reshape(-1, 7))
    out = np.full(len(boxes), np.nan)
    if len(boxes) and len(pts):
        _footprint_bottoms_numba(pts, boxes, out)
    return out


def with_bottoms(boxes, bottoms) -> np.ndarray:
    """Boxes moved down (or up) to ``bottoms`` with their tops kept; NaN keeps a box."""
    boxes = np.array(boxes, np.float64).reshape(-1, 7)
    bottoms = np.asarray(bottoms, np.float64)
    ok = np.isfinite(bottoms)
    top = boxes[ok, 2] + boxes[ok, 5] / 2
    boxes[ok, 2] = (top + bottoms[ok]) * 0.5
    boxes[ok, 5] = top - bottoms[ok]
    return boxes
