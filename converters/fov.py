"""Which ground-truth boxes ``label_2`` keeps: the test set's "visible in the front camera".

The authors' rule (``project_to_2d`` in ``lyft2kitti.py`` and ``nusc2kitti_boston.py``;
docs/PROTOCOL.md) projects the 8 corners of the box with P2, takes the 2D box of the
projections, and keeps the box when that 2D box overlaps the image in x *and* in y,
written as ``(0 <= y1 < H or 0 < y2 <= H) and (0 <= x1 < W or 0 < x2 <= W)``. Quirks kept,
because the test set is the benchmark:

* a box whose 2D box spans the whole width (``x1 < 0`` and ``x2 > W``, a big truck right
  in front) or the whole height fails the test and stays out;
* Lyft (``corners-all``) projects all 8 corners, those behind the camera too (their
  projection flips through the focal point), and asks that some corner be in front;
* nuScenes (``corners-front``) projects only the corners in front of the camera.

``centre`` is modest-bench's former rule: the box centre projects inside the image, in
front of the camera.
"""

from __future__ import annotations

import numpy as np

from modest_bench.errors import DataError
from modest_bench.geometry import corners_lidar, in_camera_fov
from modest_bench.kitti import Calib

RULES = ("corners-all", "corners-front", "centre")
#: what a user may ask for: a rule, or ``label_2`` (the one the data's label_2 was kept by)
VIEW_RULES = ("label_2", *RULES)


def data_rule(rule: str, ds) -> str:
    """``rule`` with ``label_2`` resolved to the data's ``label_2_rule`` (``meta.json``;
    ``centre`` where it names none) of the :class:`~modest_bench.dataset.Dataset` ``ds``."""
    if rule != "label_2":
        return rule
    rule = ds.meta.get("label_2_rule", "centre")
    if rule not in RULES:
        raise DataError(f"{ds.root / 'meta.json'}: unknown label_2_rule {rule!r}; one of {', '.join(RULES)}")
    return rule


def label_2_mask(boxes, calib: Calib, image_size, rule: str = "corners-all") -> np.ndarray:
    """(N,) bool: LiDAR boxes (N, 7) that ``label_2`` keeps under ``rule`` (see module)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    if rule not in RULES:
        raise ValueError(f"unknown label_2 rule {rule!r}; one of {RULES}")
    if not len(boxes):
        return np.zeros(0, bool)
    if rule == "centre":
        return in_camera_fov(boxes, calib, image_size)
    w, h = image_size
    rect = calib.lidar_to_rect(corners_lidar(boxes).reshape(-1, 3))
    uv, depth = calib.rect_to_image(rect)  # depth: the real camera's z (P2's last row)
    uv, depth = uv.reshape(-1, 8, 2), depth.reshape(-1, 8)
    front = depth > 0
    if rule == "corners-front":
        # only the corners in front are projected (none in front: no box)
        x1, x2 = np.where(front, uv[..., 0], np.inf).min(1), np.where(front, uv[..., 0], -np.inf).max(1)
        y1, y2 = np.where(front, uv[..., 1], np.inf).min(1), np.where(front, uv[..., 1], -np.inf).max(1)
    else:
        # np.min propagates NaN (a corner at depth 0), which then fails every comparison
        x1, x2 = uv[..., 0].min(1), uv[..., 0].max(1)
        y1, y2 = uv[..., 1].min(1), uv[..., 1].max(1)
    with np.errstate(invalid="ignore"):
        overlap_y = ((0 <= y1) & (y1 < h)) | ((0 < y2) & (y2 <= h))
        overlap_x = ((0 <= x1) & (x1 < w)) | ((0 < x2) & (x2 <= w))
    return overlap_x & overlap_y & front.any(1)
