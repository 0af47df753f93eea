"""Pseudo-label filtering between self-training rounds (MODEST, Sec. 3.3).

A detector's predictions on the train split become the next round's training labels
after these filters, per frame:

0. (``min_height_small``, off by default) a box with a footprint under :data:`SMALL_AREA`
   and a height under ``min_height_small`` is dropped: the people and bicycles that move
   stand taller than the bins, cones and parked bicycles that are also gone the next day;
1. a box that holds no point of the frame's scan is dropped (nothing to learn from);
2. with the PP filter (MODEST), a box is dropped when the ``percentile``-th percentile
   (alpha = 20) of the PP scores of its points exceeds ``gamma`` (0.7): most of it is
   persistent background, not a mobile object;
3. greedy BEV NMS at IoU ``nms_iou`` (0.1), highest score first;
4. (``fov``, default) a box out of the frame's camera view is dropped -- after NMS, as
   the authors' ``combine_labels.py`` does with ``fov_only=True``, so that a detector
   trained on the whole scan hands on camera-view labels as the seeds are. Out of view is,
   by ``fov_rule``, the authors' test (``centre``: the box centre does not project into
   the image, in front of the camera) or the one the data's ``label_2`` was kept by
   (``label_2``), which also keeps the objects at the image's edge that the test set holds.
5. (``length_prior``, off by default; over the whole split) a car-wide box
   (:data:`LENGTH_PRIOR_MIN_WIDTH`) at camera depth :data:`LENGTH_PRIOR_FROM` or more that
   is shorter than the median length of the car-wide boxes nearer than that is given that
   length, its end nearer the camera kept (:func:`apply_length_prior`): a far car shows the
   LiDAR its near face only, so its box is fitted and learnt too short.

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
from modest_bench.converters.fov import VIEW_RULES, data_rule, label_2_mask
from modest_bench.geometry import labels_to_lidar, points_in_boxes
from modest_bench.io_utils import atomic_dir, check_replaceable
from modest_bench.iou import nms_bev
from modest_bench.kitti import DYNAMIC, SMALL_AREA, Labels, read_labels

from .pp_score import load_pp_score, read_manifest

__all__ = ["pseudo_label_keep_reference", "pseudo_label_keep", "filter_frame", "filter_pseudo_labels",
           "run_pseudo_label_filter", "quota_cells", "cell_floors_of", "quota_band_names", "label_quota", "quota_floors",
           "length_prior_length", "apply_length_prior"]

#: camera-depth bands (m) of the label quota: the evaluation's ranges, and what lies past them
QUOTA_BANDS = (30.0, 50.0, 80.0)


#: footprint width (m) from which the length prior takes a box for a car's
LENGTH_PRIOR_MIN_WIDTH = 1.5
#: camera depth (m) from which the length prior lengthens boxes; the nearer ones set the length
LENGTH_PRIOR_FROM = 30.0


#: what :func:`filter_frame` counts per frame (and the run totals per split)
STAT_KEYS = ("boxes", "low_score", "short_small", "empty_or_pp", "nms", "fov", "kept")


def is_small(labels: Labels) -> np.ndarray:
    """Whether each box's footprint is under :data:`SMALL_AREA` (people, bicycles)."""
    return labels.dims[:, 1] * labels.dims[:, 2] < SMALL_AREA


def quota_cells(labels: Labels) -> np.ndarray:
    """Each box's quota cell, ``2 * band + small``: its camera-depth band (:data:`QUOTA_BANDS`,
    0 nearest) and whether its footprint is under :data:`SMALL_AREA`."""
    band = np.searchsorted(np.asarray(QUOTA_BANDS), labels.loc[:, 2], side="right")
    return 2 * band + is_small(labels).astype(np.int64)


#: number of quota cells
N_CELLS = 2 * (len(QUOTA_BANDS) + 1)


def cell_floors_of(min_score: float, min_score_small: float | None = None) -> np.ndarray:
    """(:data:`N_CELLS`,) score floors: ``min_score`` in every cell, ``min_score_small`` (when
    given) in the cells of footprints under :data:`SMALL_AREA`."""
    floors = np.full(N_CELLS, float(min_score))
    if min_score_small is not None:
        floors[1::2] = float(min_score_small)
    return floors


def quota_band_names() -> list[str]:
    """``"0-30"``, ..., ``"80+"``: the bands of :data:`QUOTA_BANDS`, nearest first."""
    edges = (0.0, *QUOTA_BANDS)
    return [f"{lo:g}-{hi:g}" for lo, hi in zip(edges, edges[1:])] + [f"{edges[-1]:g}+"]


# ----------------------------------------------------------------------------- length prior
def _car_wide(labels: Labels) -> np.ndarray:
    return labels.dims[:, 1] >= LENGTH_PRIOR_MIN_WIDTH


def length_prior_length(label_sets) -> float | None:
    """The median length of the car-wide boxes (:data:`LENGTH_PRIOR_MIN_WIDTH`) nearer than
    :data:`LENGTH_PRIOR_FROM` over ``label_sets`` (an iterable of :class:`Labels`); None
    when there are none."""
    lengths = [ls.dims[_car_wide(ls) & (ls.loc[:, 2] < LENGTH_PRIOR_FROM), 2] for ls in label_sets if len(ls)]
    lengths = np.concatenate(lengths) if lengths else np.zeros(0)
    return float(np.median(lengths)) if len(lengths) else None


def apply_length_prior(labels: Labels, length: float) -> tuple[Labels, int]:
    """Give every car-wide box at camera depth >= :data:`LENGTH_PRIOR_FROM` shorter than
    ``length`` that length, moving its centre along its length axis away from the camera so
    that its nearer end stays (the face a far car shows the LiDAR). Returns new labels (the
    input is not modified; 2D fields unchanged) and how many boxes were lengthened."""
    if not len(labels):
        return labels, 0
    grow = _car_wide(labels) & (labels.loc[:, 2] >= LENGTH_PRIOR_FROM) & (labels.dims[:, 2] < length)
    if not grow.any():
        return labels, 0
    loc, dims = labels.loc.copy(), labels.dims.copy()
    # the length axis of a KITTI box in the camera's x-z plane: (cos ry, -sin ry)
    ux, uz = np.cos(labels.ry[grow]), -np.sin(labels.ry[grow])
    away = np.where(ux * loc[grow, 0] + uz * loc[grow, 2] >= 0, 1.0, -1.0)
    half = (length - dims[grow, 2]) / 2
    loc[grow, 0] += away * half * ux
    loc[grow, 2] += away * half * uz
    dims[grow, 2] = length
    return dataclasses.replace(labels, loc=loc, dims=dims), int(grow.sum())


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
                 min_score_small: float | None = None, cell_floors=None, min_height_small: float | None = None,
                 fov_rule: str = "centre"):
    """Filter one frame's predictions.

    Parameters
    ----------
    labels : Labels
        Predictions, camera frame (scores optional: without, NMS keeps file order).
    points : ndarray of shape (M, 3+), the frame's scan, LiDAR frame
    calib : Calib
    pp : ndarray of shape (M,) or None (no PP filter)
    image_size : (width, height) or None
        The frame's image: boxes out of its view (``fov_rule``) are dropped after NMS (None:
        no FOV filter).
    min_score_small : float or None
        The score floor of boxes with a footprint under :data:`SMALL_AREA` (people,
        bicycles) instead of ``min_score`` (None: the same floor).
    cell_floors : ndarray of shape (:data:`N_CELLS`,) or None
        The score floor of each quota cell (:func:`quota_cells`), instead of ``min_score``
        and ``min_score_small``.
    min_height_small : float or None
        Drop boxes with a footprint under :data:`SMALL_AREA` lower than this (m), before
        NMS (None: no height prior).
    fov_rule : str
        Which boxes are in view, one of :data:`~modest_bench.converters.fov.RULES`:
        ``centre`` (the authors' ``is_within_fov``), or the rule a ``label_2`` was written
        by (``corners-all``, ``corners-front``).

    Returns
    -------
    kept : Labels
        Type ``Dynamic``, no score, input order.
    stats : dict
        ``boxes``, ``low_score``, ``short_small``, ``empty_or_pp`` (dropped by 1-2), ``nms``,
        ``fov``, ``kept``.
    """
    if cell_floors is None:
        cell_floors = cell_floors_of(min_score, min_score_small)
    idx, stats = _kept_index(labels, points, calib, pp, percentile, gamma, nms_iou, fast, image_size, cell_floors,
                             min_height_small, fov_rule)
    return _as_pseudo_labels(labels, idx), stats


def _as_pseudo_labels(labels: Labels, idx) -> Labels:
    """The kept boxes as pseudo-labels: type ``Dynamic``, no score, input order."""
    if not len(labels):
        return Labels.empty()
    return dataclasses.replace(labels.subset(idx), score=None).with_type(DYNAMIC)


def _kept_index(labels, points, calib, pp, percentile, gamma, nms_iou, fast, image_size, cell_floors,
                min_height_small=None, fov_rule="centre"):
    """:func:`filter_frame`'s decision, ``cell_floors`` a floor per quota cell: (sorted
    indices of the kept boxes, stats)."""
    n = len(labels)
    stats = {**dict.fromkeys(STAT_KEYS, 0), "boxes": n}
    if n == 0:
        return np.zeros(0, np.int64), stats
    if labels.score is None:  # unscored boxes: no score cut, NMS keeps file order
        scores, alive = np.zeros(n), np.ones(n, bool)
    else:
        floor = np.asarray(cell_floors, np.float64)[quota_cells(labels)]
        scores, alive = labels.score, labels.score >= floor
    stats["low_score"] = int((~alive).sum())
    if min_height_small is not None:
        short = is_small(labels) & (labels.dims[:, 0] < min_height_small)
        stats["short_small"] = int((alive & short).sum())
        alive = alive & ~short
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
        inside = label_2_mask(boxes[idx], calib, image_size, fov_rule)
        stats["fov"] = int((~inside).sum())
        idx = idx[inside]
    stats["kept"] = len(idx)
    return idx, stats


def _filter_one(root: str, pred_dir: str, use_pp: bool, no_pp: frozenset, percentile: float,
                gamma: float, nms_iou: float, fast: bool, fov: bool, fov_rule: str, min_height_small,
                cell_floors: tuple, fid: str):
    """Worker: (frame, kept labels, stats, (scores, quota cells) of the kept boxes or None)."""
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
    idx, stats = _kept_index(labels, pts, data.calib(fid), pp, percentile, gamma, nms_iou, fast, image_size,
                             cell_floors, min_height_small, fov_rule)
    stats["pp_filtered"] = pp is not None
    kept = _as_pseudo_labels(labels, idx)
    scored = None if labels.score is None else (labels.score[idx], quota_cells(labels.subset(idx)))
    return fid, kept, stats, scored


def label_quota(label_dir, frames=None, scale: float = 1.0) -> np.ndarray:
    """How many boxes a label folder holds in each quota cell (:func:`quota_cells`), times
    ``scale`` (rounded): the counts :func:`run_pseudo_label_filter`'s ``quota`` keeps at least.

    ``frames``: the frames to count (default: every ``ID.txt`` in the folder)."""
    label_dir = Path(label_dir)
    if not label_dir.is_dir():
        raise ContractError("label folder is missing", label_dir)
    paths = (sorted(label_dir.glob("*.txt")) if frames is None
             else [label_dir / f"{f}.txt" for f in frames])
    counts = np.zeros(N_CELLS, np.int64)
    for path in paths:
        labels = read_labels(path)
        labels = labels.subset(labels.type != "DontCare")  # KITTI GT's unlabelled regions
        if len(labels):
            counts += np.bincount(quota_cells(labels), minlength=N_CELLS)
    return np.rint(counts * float(scale)).astype(np.int64)


def quota_floors(scores, cells, quota, floors, lowest: float) -> np.ndarray:
    """The score floor of each cell that keeps at least ``quota[c]`` of the scored survivors
    ``(scores, cells)``: the cell's own floor ``floors[c]``, lowered to its ``quota[c]``-th
    best score when that is lower, but not below ``lowest`` (a quota only lowers a floor:
    one already under ``lowest`` stays)."""
    out = np.asarray(floors, np.float64).copy()
    scores, cells = np.asarray(scores, np.float64), np.asarray(cells, np.int64)
    for c in range(N_CELLS):
        if quota[c] <= 0:
            continue
        mine = np.sort(scores[cells == c])[::-1]
        need = mine[quota[c] - 1] if len(mine) >= quota[c] else lowest
        out[c] = min(out[c], max(need, lowest))
    return out


def run_pseudo_label_filter(data, pred_dir, out_dir, split: str = "train", use_pp: bool = True,
                            percentile: float = 20.0, gamma: float = 0.7, nms_iou: float = 0.1,
                            min_score: float = 0.0, workers: int | None = None, executor: str = "local",
                            ray_address: str | None = None, overwrite: bool = False, fast: bool = True,
                            progress: bool = True, fov: bool = True, min_score_small: float | None = None,
                            quota=None, quota_min_score: float = 0.1, min_height_small: float | None = None,
                            length_prior: bool = False, fov_rule: str = "centre") -> dict:
    """:func:`filter_pseudo_labels`, returning ``{"out": Path, "frames": n, "totals": {...},
    "without_pp": [frames that had no PP score], "cell_floors": [...] or None,
    "length_prior": {"length": m or None, "lengthened": n} or None}`` for reports."""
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
    if quota is not None:
        q = np.asarray(quota)
        check_param("quota", quota, q.shape == (N_CELLS,) and np.issubdtype(q.dtype, np.integer) and (q >= 0).all(),
                    f"None or {N_CELLS} counts >= 0 (label_quota)", owner)
        quota = q.astype(np.int64)
    check_param("quota_min_score", quota_min_score,
                isinstance(quota_min_score, num) and math.isfinite(quota_min_score), "a finite float", owner)
    check_param("min_height_small", min_height_small,
                min_height_small is None or (isinstance(min_height_small, num) and math.isfinite(min_height_small)
                                             and min_height_small >= 0), "None or a float >= 0", owner)
    check_param("length_prior", length_prior, isinstance(length_prior, bool), "True or False", owner)
    check_param("fov_rule", fov_rule, fov_rule in VIEW_RULES, " or ".join(VIEW_RULES), owner)
    ds = Dataset(data)
    fov_rule = data_rule(fov_rule, ds)
    pred_dir, out_dir = Path(pred_dir), Path(out_dir)
    if not pred_dir.is_dir():
        raise ContractError("prediction folder is missing", pred_dir)
    if out_dir.resolve() == pred_dir.resolve():
        raise ConfigError(f"--out must differ from --pred (inputs are never modified): {out_dir}")
    if out_dir.exists() and not overwrite:
        raise ConfigError(f"{out_dir} exists; pass overwrite=True (--overwrite) to replace it")
    check_replaceable(out_dir, "output")  # before the work, not after it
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
    run = partial(_filter_one, str(ds.root), str(pred_dir), bool(use_pp), no_pp, float(percentile),
                  float(gamma), float(nms_iou), bool(fast), bool(fov), fov_rule,
                  None if min_height_small is None else float(min_height_small))
    floors = cell_floors_of(min_score, min_score_small)
    reported = None
    if quota is not None:
        # greedy NMS keeps a box iff no kept higher-scored box overlaps it, so the survivors
        # at the lowest floor, cut at a cell's floor, are (up to boxes of other cells) the
        # survivors at that floor: one pass finds the floors, the second applies them
        first = map_frames(partial(run, (float(quota_min_score),) * N_CELLS), ids, workers=workers,
                           executor=executor, ray_address=ray_address, desc="pseudo-label quota",
                           progress=progress)
        scored = [r[3] for r in first if r[3] is not None]
        scores = np.concatenate([s for s, _ in scored]) if scored else np.zeros(0)
        cells = np.concatenate([c for _, c in scored]) if scored else np.zeros(0, np.int64)
        floors = reported = quota_floors(scores, cells, quota, floors, float(quota_min_score))
    results = map_frames(partial(run, tuple(float(f) for f in floors)), ids, workers=workers,
                         executor=executor, ray_address=ray_address, desc="pseudo-labels", progress=progress)
    kept = {fid: labels for fid, labels, _, _ in results}
    prior = None
    if length_prior:
        # one length for the split: the near boxes of every frame set it
        length, n = length_prior_length(kept.values()), 0
        if length is not None:
            for fid, labels in kept.items():
                kept[fid], k = apply_length_prior(labels, length)
                n += k
        prior = {"length": None if length is None else round(length, 6), "lengthened": n}
    totals = dict.fromkeys(STAT_KEYS, 0)
    without = []
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        for fid, _, stats, _ in results:
            (tmp / f"{fid}.txt").write_text("".join(line + "\n" for line in kept[fid].to_lines()))
            for k in totals:
                totals[k] += stats[k]
            if use_pp and not stats["pp_filtered"] and stats["boxes"]:
                without.append(fid)
    return {"out": out_dir, "frames": len(ids), "totals": totals, "without_pp": without,
            "cell_floors": None if reported is None else [round(float(f), 6) for f in reported],
            "length_prior": prior}


def filter_pseudo_labels(data, pred_dir, out_dir, split: str = "train", use_pp: bool = True,
                         percentile: float = 20.0, gamma: float = 0.7, nms_iou: float = 0.1,
                         min_score: float = 0.0, workers: int | None = None, executor: str = "local",
                         ray_address: str | None = None, overwrite: bool = False, fast: bool = True,
                         progress: bool = True, fov: bool = True, min_score_small: float | None = None,
                         quota=None, quota_min_score: float = 0.1, min_height_small: float | None = None,
                         length_prior: bool = False, fov_rule: str = "centre") -> Path:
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
    fov_rule : str
        Which boxes are in view: ``centre`` (default, the authors' ``is_within_fov``: the
        box centre projects into the image), ``label_2`` (the rule the data's ``label_2``
        kept its boxes by, ``label_2_rule`` in ``meta.json``: the benchmark's objects), or
        one of :data:`~modest_bench.converters.fov.RULES`. With ``centre`` the objects at
        the image's edge whose centre lies outside it are never labelled, so the next
        detector learns them as background although the test set holds them.
    min_score_small : float or None
        The floor for footprints under :data:`SMALL_AREA` m^2 instead of ``min_score``: a
        detector whose small objects peak on their own heatmap (``bev``) scores them on
        their own scale.
    quota : ndarray of shape (:data:`N_CELLS`,) of int, or None
        Keep at least this many boxes in each quota cell (camera-depth band x footprint
        group, :func:`quota_cells`; :func:`label_quota` counts a folder's, e.g. the seeds'):
        a cell's floor falls below ``min_score`` / ``min_score_small`` until it holds its
        quota, to no lower than ``quota_min_score``. Without it a detector trained on a
        round's labels, which scores what they missed as background, hands on fewer labels
        each round, far ones first.
    quota_min_score : float
        The lowest floor a quota may bring a cell to.
    min_height_small : float or None
        Drop boxes with a footprint under :data:`SMALL_AREA` lower than this (m) before NMS:
        a prior the paper does not use (None, the default). The PP score cannot reject the
        clutter of the day (bins, cones, barriers, parked bicycles: gone on the next drive
        like a pedestrian), and small labels on it breed more of it each round; the mobile
        objects of that footprint stand taller.
    length_prior : bool
        After the filters, give the far car-wide boxes shorter than the near ones' median
        length that length, their nearer end kept (:func:`apply_length_prior`): a prior the paper
        does not use (it notes its boxes come out small). A far car shows the LiDAR its near
        face, so its seed is fitted short, the detector learns short far boxes and hands them
        on, and they miss IoU 0.5.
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
                                   progress, fov, min_score_small, quota, quota_min_score,
                                   min_height_small, length_prior, fov_rule)["out"]
