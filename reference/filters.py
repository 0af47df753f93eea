"""The filters between clusters and seeds: common sense, seed NMS, front-camera FOV.

All take the frame's one ground plane (through heights above it) rather than fitting
their own.
"""

from __future__ import annotations

import numpy as np

from modest_bench.errors import check_param
from modest_bench.converters.fov import label_2_mask
from modest_bench.iou import nms_bev

MIN_POINTS = 10
VOLUME_RANGE = (0.5, 120.0)  # m^3
MIN_MAX_HEIGHT = 0.5  # m: the top of an object stands at least this far above the road
MAX_MIN_HEIGHT = 1.0  # m: its bottom is lower than this (no floating clusters: trees, signs)
NMS_IOU = 0.1


def cluster_heights(heights, members):
    """Lowest and highest point of each cluster above the ground.

    Parameters
    ----------
    heights : ndarray of shape (N,), metres above the frame's ground plane
    members : list of C index arrays

    Returns
    -------
    (low, high) : two ndarrays of shape (C,), metres
    """
    heights = np.asarray(heights, np.float64)
    low = np.array([heights[m].min() for m in members], np.float64)
    high = np.array([heights[m].max() for m in members], np.float64)
    return low, high


def common_sense_mask(n_points, boxes, low, high, min_points: int = MIN_POINTS,
                      volume_range=VOLUME_RANGE, min_max_height: float = MIN_MAX_HEIGHT,
                      max_min_height: float = MAX_MIN_HEIGHT) -> np.ndarray:
    """MODEST's common-sense rules for a cluster to be an object.

    Parameters
    ----------
    n_points : ndarray of shape (C,), points in each cluster
    boxes : ndarray of shape (C, 7), fitted LiDAR boxes (volume = l w h)
    low, high : ndarray of shape (C,), lowest / highest point above the ground, metres
    min_points : int
        At least this many points (10).
    volume_range : (float, float)
        Box volume within [lo, hi] m^3, inclusive ([0.5, 120]).
    min_max_height : float
        Highest point above the ground must exceed this (0.5 m).
    max_min_height : float
        Lowest point above the ground must be below this (1.0 m).

    Returns
    -------
    ndarray of shape (C,), bool
    """
    lo, hi = volume_range
    check_param("volume_range", volume_range, 0 <= lo <= hi, "a pair lo <= hi of volumes >= 0",
                "common_sense_mask")
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    volume = boxes[:, 3] * boxes[:, 4] * boxes[:, 5]
    return ((np.asarray(n_points) >= min_points) & (volume >= lo) & (volume <= hi)
            & (np.asarray(high) > min_max_height) & (np.asarray(low) < max_min_height))


def seed_nms(boxes, n_points, threshold: float = NMS_IOU) -> np.ndarray:
    """Suppress overlapping seeds, keeping the better-supported one.

    Order key: the number of points of the cluster (more first; ties keep cluster
    order). Overlapping seeds are nearly always a fragment and a whole -- an object
    split by the graph, or a piece of a wall beside a car -- and the cluster with more
    LiDAR returns is the one whose box is measured best. (The peer code ranked by the
    diagonal of the IoU matrix, which is 1 for every box: no ranking at all.)

    Parameters
    ----------
    boxes : ndarray of shape (C, 7), LiDAR boxes
    n_points : ndarray of shape (C,)
    threshold : float
        BEV IoU above which the lower-ranked seed is dropped (0.1).

    Returns
    -------
    ndarray of shape (K,), int64: kept indices, ascending (cluster order)
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    if not len(boxes):
        return np.zeros(0, np.int64)
    keep = nms_bev(boxes[:, [0, 1, 3, 4, 6]], np.asarray(n_points, np.float64), threshold)
    return np.sort(keep)


def fov_mask(boxes, calib, image_size, rule: str = "centre") -> np.ndarray:
    """(C,) bool: the box is in the front camera image (w, h): its centre projects into it
    (``centre``, the authors'), or a ``label_2`` rule of :mod:`~modest_bench.converters.fov`."""
    return label_2_mask(boxes, calib, image_size, rule)
