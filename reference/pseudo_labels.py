"""Pseudo-label filtering between self-training rounds (MODEST, Sec. 3.3).

A detector's predictions on the train split become the next round's training labels
after three filters, per frame:

1. a box that holds no point of the frame's scan is dropped (nothing to learn from);
2. with the PP filter (MODEST), a box is dropped when the ``percentile``-th percentile
   (alpha = 20) of the PP scores of its points exceeds ``gamma`` (0.7): most of it is
   persistent background, not a mobile object;
3. greedy BEV NMS at IoU ``nms_iou`` (0.1), highest score first;
4. (``fov``, default) a box whose centre does not project into the frame's camera
   image, in front of the camera, is dropped -- after NMS, as the authors'
   ``combine_labels.py`` does with ``fov_only=True``, so that a detector trained on the
   whole scan hands on the same camera-view labels the seeds are.

The per-box decision of 1 and 2 is a pure function with a NumPy reference
(:func:`pseudo_label_keep_reference`: :func:`~modest_bench.geometry.points_in_boxes`
and ``np.percentile``) and a numba twin (:func:`pseudo_label_keep`) that reproduces
NumPy's linear-interpolation percentile operation for operation, so the two decide
identically even at ``percentile == gamma``.

Output: one ``ID.txt`` per frame of the split (an empty file means no objects), type
``Dynamic``, 15 fields (no score), camera frame; the kept boxes keep their input
order and their numbers bit-exact. The folder is built under a temporary name and
renamed into place. Frames that ``pp-score`` skipped (no traversals, recorded in
``pp_score/manifest.json``) get filters 1 and 3 only.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from pathlib import Path

import numpy as np
from numba import njit

from modest_bench.dataset import Dataset
from modest_bench.errors import ConfigError, ContractError, DataError, check_param
from modest_bench.executors import map_frames
from modest_bench.geometry import in_camera_fov, labels_to_lidar, points_in_boxes
from modest_bench.io_utils import atomic_dir
from modest_bench.iou import nms_bev
from modest_bench.kitti import DYNAMIC, Labels, read_labels

from .pp_score import load_pp_score, read_manifest

__all__ = ["pseudo_label_keep_reference", "pseudo_label_keep", "filter_frame", "filter_pseudo_labels",
           "run_pseudo_label_filter"]

#: footprint (m^2) under which ``min_score_small`` applies: people and bicycles, the boxes
#: the ``bev`` detector puts on its second heatmap (its ``small_area``)
SMALL_AREA = 1.5


# ----------------------------------------------------------------------------- decision
def pseudo_label_keep_reference(points, boxes, pp=None, percentile: float = 20.0,
                                gamma: float = 0.7) -> np.ndarray:
    """Which boxes survive the empty-box and PP filters (NumPy reference).

    Parameters
    ----------
    points : ndarray of shape (M, 3+), metres, LiDAR frame
    boxes : ndarray of shape (N, 7), LiDAR boxes ``x y z l w h yaw``
    pp : ndarray of shape (M,) or None
        PP score of each point; None skips the PP filter.
    percentile : float in [0, 100]
    gamma : float

    Returns
    -------
    ndarray of shape (N,), bool
        True where the box holds >= 1 point and (without ``pp``, or) the
        ``percentile``-th percentile of its points' PP scores is <= gamma.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    inside = points_in_boxes(np.asarray(points)[:, :3], boxes)
    keep = np.zeros(len(boxes), bool)
    for j in range(len(boxes)):
        sel = inside[:, j]
        if not sel.any():
            continue
        if pp is not None and np.percentile(np.asarray(pp, np.float64)[sel], percentile) > gamma:
            continue
        keep[j] = True
    return keep


@njit(cache=True)
def _percentile_linear(sorted_vals, n, q):
    """np.percentile(values, 100 q) with method 'linear', same float operations."""
    v = (n - 1) * q
    if v >= n - 1:
        return sorted_vals[n - 1]
    if v < 0:
        return sorted_vals[0]
    prev = np.floor(v)
    g = v - prev
    i = np.int64(prev)
    a = sorted_vals[i]
    b = sorted_vals[i + 1]
    d = b - a
    if g >= 0.5:
        return b - d * (1 - g)
    return a + d * g


@njit(cache=True)
def _keep_kernel(pts, boxes, pp, use_pp, q, gamma, keep):
    m = pts.shape[0]
    buf = np.empty(m, np.float64)
    for j in range(boxes.shape[0]):
        bx, by, bz = boxes[j, 0], boxes[j, 1], boxes[j, 2]
        hl, hw, hh = boxes[j, 3] / 2, boxes[j, 4] / 2, boxes[j, 5] / 2
        c = np.cos(boxes[j, 6])
        s = np.sin(boxes[j, 6])
        k = 0
        for i in range(m):
            # the arithmetic of geometry.points_in_boxes, so both agree on every face
            dx = pts[i, 0] - bx
            dy = pts[i, 1] - by
            dz = pts[i, 2] - bz
            if abs(dz) > hh:
                continue
            lx = dx * c + dy * s
            if abs(lx) > hl:
                continue
            ly = -dx * s + dy * c
            if abs(ly) > hw:
                continue
            if use_pp:
                buf[k] = pp[i]
            k += 1
        if k == 0:
            keep[j] = False
        elif use_pp:
            vals = np.sort(buf[:k])
            keep[j] = not (_percentile_linear(vals, k, q) > gamma)
        else:
            keep[j] = True


def pseudo_label_keep(points, boxes, pp=None, percentile: float = 20.0, gamma: float = 0.7) -> np.ndarray:
    """Numba twin of :func:`pseudo_label_keep_reference` (identical decisions)."""
    pts = np.ascontiguousarray(np.asarray(points, np.float64)[:, :3])
    boxes = np.ascontiguousarray(np.asarray(boxes, np.float64).reshape(-1, 7))
    keep = np.zeros(len(boxes), np.bool_)
    if not len(boxes) or not len(pts):
        return keep
    use_pp = pp is not None
    pp_arr = (np.ascontiguousarray(np.asarray(pp, np.float64).reshape(-1)) if use_pp
              else np.zeros(1, np.float64))
    if use_pp and len(pp_arr) != len(pts):
        raise ValueError(f"pp has {len(pp_arr)} entries for {len(pts)} points")
    # np.percentile divides by 100 first; so do we
    _keep_kernel(pts, boxes, pp_arr, use_pp, float(percentile) / 100, float(gamma), keep)
    return keep


# ----------------------------------------------------------------------------- per frame
def filter_frame(labels: Labels, points, calib, pp=None, percentile: float = 20.0, gamma: float = 0.7,
                 nms_iou: float = 0.1, min_score: float = 0.0, fast: bool = True, image_size=None,
                 min_score_small: float | None = None):
    """Filter one frame's predictions.

    Parameters
    ----------
    labels : Labels
        Predictions, camera frame (scores optional: without, NMS keeps file order).
    points : ndarray of shape (M, 3+), the frame's scan, LiDAR frame
    calib : Calib
    pp : ndarray of shape (M,) or None (no PP filter)
    image_size : (width, height) or None
        The frame's image: boxes whose centre projects outside it are dropped after NMS
        (None: no FOV filter).
    min_score_small : float or None
        The score floor of boxes with a footprint under :data:`SMALL_AREA` (people,
        bicycles) instead of ``min_score`` (None: the same floor).

    Returns
    -------
    kept : Labels
        Type ``Dynamic``, no score, input order.
    stats : dict
        ``boxes``, ``low_score``, ``empty_or_pp`` (dropped by 1-2), ``nms``, ``fov``, ``kept``.
    """
    n = len(labels)
    stats = {"boxes": n, "low_score": 0, "empty_or_pp": 0, "nms": 0, "fov": 0, "kept": 0}
    if n == 0:
        return Labels.empty(), stats
    if labels.score is None:  # unscored boxes: no score cut, NMS keeps file order
        scores, alive = np.zeros(n), np.ones(n, bool)
    else:
        floor = np.full(n, float(min_score))
        if min_score_small is not None:
            floor[labels.dims[:, 1] * labels.dims[:, 2] < SMALL_AREA] = min_score_small
        scores, alive = labels.score, labels.score >= floor
    stats["low_score"] = int((~alive).sum())
    boxes = labels_to_lidar(labels, calib)
    decide = pseudo_label_keep if fast else pseudo_label_keep_reference
    idx = np.flatnonzero(alive)
    ok = decide(points, boxes[idx], pp, percentile, gamma)
    stats["empty_or_pp"] = int((~ok).sum())
    idx = idx[ok]
    kept = nms_bev(boxes[idx][:, [0, 1, 3, 4, 6]], scores[idx], nms_iou)
    stats["nms"] = len(idx) - len(kept)
    idx = np.sort(idx[kept])
    if image_size is not None and len(idx):
        inside = in_camera_fov(boxes[idx], calib, image_size)
        stats["fov"] = int((~inside).sum())
        idx = idx[inside]
    stats["kept"] = len(idx)
    out = dataclasses.replace(labels.subset(idx), score=None).with_type(DYNAMIC)
    return out, stats


def _filter_one(root: str, pred_dir: str, use_pp: bool, no_pp: frozenset, percentile: float,
                gamma: float, nms_iou: float, min_score: float, fast: bool, fov: bool,
                min_score_small: float | None, fid: str):
    """Worker: (frame, label text, stats) of one frame."""
    data = Dataset(root)
    labels = read_labels(Path(pred_dir) / f"{fid}.txt")
    pts = data.points(fid)
    if len(pts) and not np.isfinite(pts[:, :3]).all():
        bad = int(np.flatnonzero(~np.isfinite(pts[:, :3]).all(1))[0])
        raise DataError(f"frame {fid}: point {bad} has NaN coordinates")
    pp = None
    if use_pp and fid not in no_pp and len(labels):
        pp = load_pp_score(root, fid)
    image_size = data.image_size(fid) if fov else None
    kept, stats = filter_frame(labels, pts, data.calib(fid), pp, percentile, gamma, nms_iou, min_score, fast,
                               image_size, min_score_small)
    stats["pp_filtered"] = pp is not None
    return fid, "".join(line + "\n" for line in kept.to_lines()), stats


def run_pseudo_label_filter(data, pred_dir, out_dir, split: str = "train", use_pp: bool = True,
                            percentile: float = 20.0, gamma: float = 0.7, nms_iou: float = 0.1,
                            min_score: float = 0.0, workers: int | None = None, executor: str = "local",
                            ray_address: str | None = None, overwrite: bool = False, fast: bool = True,
                            progress: bool = True, fov: bool = True, min_score_small: float | None = None) -> dict:
    """:func:`filter_pseudo_labels`, returning ``{"out": Path, "frames": n, "totals": {...},
    "without_pp": [frames that had no PP score]}`` for reports."""
    owner = "filter_pseudo_labels"
    num = (int, float)
    check_param("percentile", percentile, isinstance(percentile, num) and 0 <= percentile <= 100,
                "a float in [0, 100]", owner)
    check_param("gamma", gamma, isinstance(gamma, num) and math.isfinite(gamma), "a finite float", owner)
    check_param("nms_iou", nms_iou, isinstance(nms_iou, num) and 0 <= nms_iou <= 1, "a float in [0, 1]", owner)
    check_param("min_score", min_score, isinstance(min_score, num) and math.isfinite(min_score),
                "a finite float", owner)
    check_param("min_score_small", min_score_small,
                min_score_small is None or (isinstance(min_score_small, num) and math.isfinite(min_score_small)),
                "None or a finite float", owner)
    ds = Dataset(data)
    pred_dir, out_dir = Path(pred_dir), Path(out_dir)
    if not pred_dir.is_dir():
        raise ContractError("prediction folder is missing", pred_dir)
    if out_dir.resolve() == pred_dir.resolve():
        raise ConfigError(f"--out must differ from --pred (inputs are never modified): {out_dir}")
    if out_dir.exists() and not overwrite:
        raise ConfigError(f"{out_dir} exists; pass overwrite=True (--overwrite) to replace it")
    ids = ds.split(split)
    known = set(ids)
    for p in sorted(pred_dir.glob("*.txt")):
        if p.stem not in known:
            raise ContractError(f"frame {p.stem!r} is not in split '{split}'", p)
    for fid in ids:
        if not (pred_dir / f"{fid}.txt").is_file():
            raise ContractError(f"frame {fid}: prediction file is missing", pred_dir / f"{fid}.txt")
    no_pp = frozenset()
    if use_pp:
        manifest = read_manifest(ds.root)
        if manifest is None:
            raise DataError(f"no PP scores in {ds.root / 'pp_score'} (run modest-bench pp-score "
                            f"--data {ds.root}, or disable the PP filter)")
        no_pp = frozenset(manifest.get("skipped", {}))
    fn = partial(_filter_one, str(ds.root), str(pred_dir), bool(use_pp), no_pp, float(percentile),
                 float(gamma), float(nms_iou), float(min_score), bool(fast), bool(fov),
                 None if min_score_small is None else float(min_score_small))
    results = map_frames(fn, ids, workers=workers, executor=executor, ray_address=ray_address,
                         desc="pseudo-labels", progress=progress)
    totals = {"boxes": 0, "low_score": 0, "empty_or_pp": 0, "nms": 0, "fov": 0, "kept": 0}
    without = []
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        for fid, text, stats in results:
            (tmp / f"{fid}.txt").write_text(text)
            for k in totals:
                totals[k] += stats[k]
            if use_pp and not stats["pp_filtered"] and stats["boxes"]:
                without.append(fid)
    return {"out": out_dir, "frames": len(ids), "totals": totals, "without_pp": without}


def filter_pseudo_labels(data, pred_dir, out_dir, split: str = "train", use_pp: bool = True,
                         percentile: float = 20.0, gamma: float = 0.7, nms_iou: float = 0.1,
                         min_score: float = 0.0, workers: int | None = None, executor: str = "local",
                         ray_address: str | None = None, overwrite: bool = False, fast: bool = True,
                         progress: bool = True, fov: bool = True, min_score_small: float | None = None) -> Path:
    """Turn a prediction folder into the next round's pseudo-labels.

    Parameters
    ----------
    data : path
        Converted dataset (scans, calib; ``pp_score/`` when ``use_pp``).
    pred_dir : path
        One ``ID.txt`` per frame of ``split`` (prediction contract; scores optional).
    out_dir : path
        Written atomically; must not exist unless ``overwrite``; never ``pred_dir``.
    use_pp : bool
        Apply the PP-percentile filter (MODEST); False for MODEST-PP.
    percentile, gamma : float
        Drop a box whose points' ``percentile``-th PP percentile is > ``gamma``.
    nms_iou : float
        BEV NMS threshold.
    min_score : float
        Drop predictions scoring below this first (0 keeps all; not applied to
        prediction files without scores).
    fov : bool
        Keep only boxes whose centre projects into the frame's own camera image (the
        authors' ``fov_only=True``; they used one fixed image size per dataset).
    min_score_small : float or None
        The floor for footprints under :data:`SMALL_AREA` m^2 instead of ``min_score``: a
        detector whose small objects peak on their own heatmap (``bev``) scores them on
        their own scale.

    Returns
    -------
    Path
        ``out_dir``.

    Raises
    ------
    ContractError
        A missing or malformed prediction file (file and line named), or a file for a
        frame outside the split.
    DataError
        PP scores not computed (or stale) while ``use_pp``; bad scans.
    """
    return run_pseudo_label_filter(data, pred_dir, out_dir, split, use_pp, percentile, gamma, nms_iou,
                                   min_score, workers, executor, ray_address, overwrite, fast,
                                   progress, fov, min_score_small)["out"]
