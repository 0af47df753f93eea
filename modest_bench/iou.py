"""Rotated-box overlap on the CPU: BEV IoU, 3D IoU and BEV NMS.

The intersection of two rotated rectangles is found by clipping one against the
other (Sutherland-Hodgman; both are convex) and taking the shoelace area. Kernels
are module-level ``@njit(cache=True)`` functions over contiguous float64 arrays; the
public functions below convert their inputs once, handle empty inputs and own the
docstrings.

Conventions
-----------
* BEV box, ndarray (N, 5): ``cx cy length width angle`` in a right-handed plane,
  metres and radians; ``length`` lies along ``(cos angle, sin angle)``.
* Camera box, ndarray (N, 7): ``x y z l h w ry`` (OpenPCDet's annos layout,
  :meth:`modest_bench.kitti.Labels.boxes_camera`): ``(x, y, z)`` is the bottom centre in
  the KITTI camera frame (y points down, so the box spans ``[y - h, y]`` vertically);
  in the x-z ground plane KITTI's rotation ``R_y(ry)`` turns the length axis by
  ``-ry``, so the BEV box is ``(x, z, l, w, -ry)``. This matches OpenPCDet's
  ``rotate_iou_gpu_eval`` corner layout exactly.

IoU is 0 when the union is empty (degenerate boxes).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["bev_iou", "bev_iou_camera", "iou_3d", "nms_bev", "camera_to_bev"]


# ----------------------------------------------------------------------------- kernels
@njit(cache=True)
def _corners(cx, cy, length, width, angle, ox, oy, out):
    """Write the 4 corners (counter-clockwise) of a box, shifted by -(ox, oy), to out."""
    c = np.cos(angle)
    s = np.sin(angle)
    hl = 0.5 * length
    hw = 0.5 * width
    lx = (hl, -hl, -hl, hl)
    ly = (hw, hw, -hw, -hw)
    for k in range(4):
        out[k, 0] = cx - ox + lx[k] * c - ly[k] * s
        out[k, 1] = cy - oy + lx[k] * s + ly[k] * c


@njit(cache=True)
def _clip_area(subject, clip, buf_a, buf_b):
    """Area of the convex polygon ``subject`` (4, 2) clipped by the convex CCW ``clip``
    (4, 2). buf_a, buf_b: scratch (16, 2). Returns the intersection area (>= 0)."""
    n = 4
    for k in range(4):
        buf_a[k, 0] = subject[k, 0]
        buf_a[k, 1] = subject[k, 1]
    src = buf_a
    dst = buf_b
    for e in range(4):
        ex0 = clip[e, 0]
        ey0 = clip[e, 1]
        ex = clip[(e + 1) % 4, 0] - ex0
        ey = clip[(e + 1) % 4, 1] - ey0
        m = 0
        if n == 0:
            break
        px = src[n - 1, 0]
        py = src[n - 1, 1]
        dp = ex * (py - ey0) - ey * (px - ex0)
        for k in range(n):
            qx = src[k, 0]
            qy = src[k, 1]
            dq = ex * (qy - ey0) - ey * (qx - ex0)
            # inside = left of the CCW edge, edge itself included; d_p - d_q is nonzero
            # whenever the two ends fall on different sides, so the division is safe
            if dq >= 0.0:
                if dp < 0.0:
                    t = dp / (dp - dq)
                    dst[m, 0] = px + t * (qx - px)
                    dst[m, 1] = py + t * (qy - py)
                    m += 1
                dst[m, 0] = qx
                dst[m, 1] = qy
                m += 1
            elif dp >= 0.0:
                t = dp / (dp - dq)
                dst[m, 0] = px + t * (qx - px)
                dst[m, 1] = py + t * (qy - py)
                m += 1
            px = qx
            py = qy
            dp = dq
        n = m
        tmp = src
        src = dst
        dst = tmp
    if n < 3:
        return 0.0
    area = 0.0
    for k in range(n):
        j = (k + 1) % n
        area += src[k, 0] * src[j, 1] - src[j, 0] * src[k, 1]
    return max(0.5 * area, 0.0)


@njit(cache=True)
def _bev_inter(a, b, ca, cb, buf_a, buf_b):
    """Intersection area of BEV boxes a, b (5,). ca, cb: scratch (4, 2)."""
    # bounding-circle rejection: most pairs in a frame are far apart
    dx = a[0] - b[0]
    dy = a[1] - b[1]
    ra = 0.5 * np.sqrt(a[2] * a[2] + a[3] * a[3])
    rb = 0.5 * np.sqrt(b[2] * b[2] + b[3] * b[3])
    if dx * dx + dy * dy > (ra + rb) * (ra + rb):
        return 0.0
    if a[2] <= 0.0 or a[3] <= 0.0 or b[2] <= 0.0 or b[3] <= 0.0:
        return 0.0
    # work relative to a's centre: keeps far-from-origin boxes accurate
    _corners(a[0], a[1], a[2], a[3], a[4], a[0], a[1], ca)
    _corners(b[0], b[1], b[2], b[3], b[4], a[0], a[1], cb)
    return _clip_area(ca, cb, buf_a, buf_b)


@njit(cache=True)
def bev_inter_matrix(a, b):
    """(N, M) BEV intersection areas of boxes a (N, 5) and b (M, 5), float64."""
    n = a.shape[0]
    m = b.shape[0]
    out = np.zeros((n, m))
    ca = np.empty((4, 2))
    cb = np.empty((4, 2))
    buf_a = np.empty((16, 2))
    buf_b = np.empty((16, 2))
    for i in range(n):
        for j in range(m):
            out[i, j] = _bev_inter(a[i], b[j], ca, cb, buf_a, buf_b)
    return out


@njit(cache=True)
def _iou_from_inter(inter, area_a, area_b):
    union = area_a + area_b - inter
    if union <= 0.0 or inter <= 0.0:
        return 0.0
    return inter / union


@njit(cache=True)
def bev_iou_matrix(a, b):
    """(N, M) BEV IoU of boxes a (N, 5) and b (M, 5)."""
    out = bev_inter_matrix(a, b)
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            out[i, j] = _iou_from_inter(out[i, j], a[i, 2] * a[i, 3], b[j, 2] * b[j, 3])
    return out


@njit(cache=True)
def _to_bev(cam, out):
    """Camera box (7,) x y z l h w ry -> BEV (5,) x z l w -ry."""
    out[0] = cam[0]
    out[1] = cam[2]
    out[2] = cam[3]
    out[3] = cam[5]
    out[4] = -cam[6]


@njit(cache=True)
def camera_iou_pair(a, b, ba, bb, ca, cb, buf_a, buf_b):
    """(BEV IoU, 3D IoU) of camera boxes a, b (7,). ba, bb (5,), ca, cb (4, 2),
    buf_a, buf_b (16, 2) are scratch."""
    _to_bev(a, ba)
    _to_bev(b, bb)
    inter = _bev_inter(ba, bb, ca, cb, buf_a, buf_b)
    if inter <= 0.0:
        return 0.0, 0.0
    area_a = a[3] * a[5]
    area_b = b[3] * b[5]
    bev = _iou_from_inter(inter, area_a, area_b)
    # camera y points down and y is the bottom: the box spans [y - h, y]
    dy = min(a[1], b[1]) - max(a[1] - a[4], b[1] - b[4])
    if dy <= 0.0:
        return bev, 0.0
    return bev, _iou_from_inter(inter * dy, area_a * a[4], area_b * b[4])


@njit(cache=True)
def camera_iou_matrices(a, b):
    """(BEV IoU (N, M), 3D IoU (N, M)) of camera boxes a (N, 7), b (M, 7)."""
    n = a.shape[0]
    m = b.shape[0]
    bev = np.zeros((n, m))
    d3 = np.zeros((n, m))
    ba = np.empty(5)
    bb = np.empty(5)
    ca = np.empty((4, 2))
    cb = np.empty((4, 2))
    buf_a = np.empty((16, 2))
    buf_b = np.empty((16, 2))
    for i in range(n):
        for j in range(m):
            bev[i, j], d3[i, j] = camera_iou_pair(a[i], b[j], ba, bb, ca, cb, buf_a, buf_b)
    return bev, d3


@njit(cache=True)
def _nms_kernel(boxes, order, threshold):
    n = order.shape[0]
    suppressed = np.zeros(n, np.bool_)
    keep = np.empty(n, np.int64)
    k = 0
    ca = np.empty((4, 2))
    cb = np.empty((4, 2))
    buf_a = np.empty((16, 2))
    buf_b = np.empty((16, 2))
    for ii in range(n):
        if suppressed[ii]:
            continue
        i = order[ii]
        keep[k] = i
        k += 1
        area_i = boxes[i, 2] * boxes[i, 3]
        for jj in range(ii + 1, n):
            if suppressed[jj]:
                continue
            j = order[jj]
            inter = _bev_inter(boxes[i], boxes[j], ca, cb, buf_a, buf_b)
            if _iou_from_inter(inter, area_i, boxes[j, 2] * boxes[j, 3]) > threshold:
                suppressed[jj] = True
    return keep[:k]


# ----------------------------------------------------------------------------- wrappers
def _as_boxes(x, width: int, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, width))
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}), got {arr.shape}")
    return np.ascontiguousarray(arr)


def camera_to_bev(boxes) -> np.ndarray:
    """Camera boxes (N, 7) ``x y z l h w ry`` -> BEV boxes (N, 5) ``x z l w -ry``."""
    c = _as_boxes(boxes, 7, "boxes")
    return np.column_stack([c[:, 0], c[:, 2], c[:, 3], c[:, 5], -c[:, 6]]) if len(c) else np.zeros((0, 5))


def bev_iou(a, b) -> np.ndarray:
    """Rotated IoU of BEV boxes.

    Parameters
    ----------
    a : array_like of shape (N, 5)
        ``cx cy length width angle``, metres and radians (length along
        ``(cos angle, sin angle)``).
    b : array_like of shape (M, 5)

    Returns
    -------
    ndarray of shape (N, M), float64 in [0, 1]
    """
    a = _as_boxes(a, 5, "a")
    b = _as_boxes(b, 5, "b")
    if not len(a) or not len(b):
        return np.zeros((len(a), len(b)))
    return bev_iou_matrix(a, b)


def bev_iou_camera(a, b) -> np.ndarray:
    """BEV IoU (x-z ground plane) of KITTI camera boxes.

    Parameters
    ----------
    a : array_like of shape (N, 7)
        ``x y z l h w ry`` (bottom centre, metres; ``ry`` radians).
    b : array_like of shape (M, 7)

    Returns
    -------
    ndarray of shape (N, M), float64
    """
    return bev_iou(camera_to_bev(a), camera_to_bev(b))


def iou_3d(a, b) -> np.ndarray:
    """3D IoU of KITTI camera boxes: BEV intersection times vertical overlap, where a
    box spans ``[y - h, y]`` (camera y points down, y is the bottom).

    Parameters
    ----------
    a : array_like of shape (N, 7)
        ``x y z l h w ry``.
    b : array_like of shape (M, 7)

    Returns
    -------
    ndarray of shape (N, M), float64
    """
    return camera_ious(a, b)[1]


def camera_ious(a, b) -> tuple[np.ndarray, np.ndarray]:
    """Both (BEV IoU, 3D IoU), each (N, M), of camera boxes a (N, 7), b (M, 7), sharing
    one polygon intersection per pair."""
    a = _as_boxes(a, 7, "a")
    b = _as_boxes(b, 7, "b")
    if not len(a) or not len(b):
        z = np.zeros((len(a), len(b)))
        return z, z.copy()
    return camera_iou_matrices(a, b)


def nms_bev(boxes5, scores, threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression in BEV.

    Boxes are visited by descending score (stable: equal scores keep input order);
    a box is dropped when its IoU with an already kept box is ``> threshold``.

    Parameters
    ----------
    boxes5 : array_like of shape (N, 5)
        BEV boxes ``cx cy length width angle``.
    scores : array_like of shape (N,)
    threshold : float
        IoU above which the lower-scored box is suppressed.

    Returns
    -------
    ndarray of shape (K,), int64
        Indices of the kept boxes, highest score first.
    """
    boxes = _as_boxes(boxes5, 5, "boxes5")
    scores = np.asarray(scores, np.float64).reshape(-1)
    if len(scores) != len(boxes):
        raise ValueError(f"scores has {len(scores)} entries for {len(boxes)} boxes")
    if not len(boxes):
        return np.zeros(0, np.int64)
    order = np.argsort(-scores, kind="mergesort").astype(np.int64)
    return _nms_kernel(boxes, order, float(threshold))
