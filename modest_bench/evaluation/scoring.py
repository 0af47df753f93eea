"""The data side of the evaluation: boxes of a split concatenated once, GT x detection
IoU matrices (BEV and 3D) computed once per frame, then every metric of the protocol
read off them through :mod:`.matching`.

Nothing here reads files; :mod:`.loading` does, :mod:`.api` ties both together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..iou import _bev_inter, _iou_from_inter, camera_to_bev
from ..kitti import SMALL_AREA
from . import matching
from .protocol import Protocol, iou_label, range_label

METRICS = ("bev", "3d")


@njit(cache=True)
def _frame_iou_kernel(gt, gt_bev, gt_rad, gt_off, dt, dt_bev, dt_rad, dt_off):
    n_frames = gt_off.shape[0] - 1
    blk_off = np.zeros(n_frames + 1, np.int64)
    for f in range(n_frames):
        blk_off[f + 1] = blk_off[f] + (gt_off[f + 1] - gt_off[f]) * (dt_off[f + 1] - dt_off[f])
    bev = np.zeros(blk_off[n_frames])
    d3 = np.zeros(blk_off[n_frames])
    ca = np.empty((4, 2))
    cb = np.empty((4, 2))
    buf_a = np.empty((16, 2))
    buf_b = np.empty((16, 2))
    for f in range(n_frames):
        nd = dt_off[f + 1] - dt_off[f]
        for gi in range(gt_off[f + 1] - gt_off[f]):
            g = gt_off[f] + gi
            for dj in range(nd):
                d = dt_off[f] + dj
                # most pairs of a frame are far apart: reject them before any polygon work
                dx = gt_bev[g, 0] - dt_bev[d, 0]
                dz = gt_bev[g, 1] - dt_bev[d, 1]
                r = gt_rad[g] + dt_rad[d]
                if dx * dx + dz * dz > r * r:
                    continue
                inter = _bev_inter(gt_bev[g], dt_bev[d], ca, cb, buf_a, buf_b)
                if inter <= 0.0:
                    continue
                k = blk_off[f] + gi * nd + dj
                area_g = gt_bev[g, 2] * gt_bev[g, 3]
                area_d = dt_bev[d, 2] * dt_bev[d, 3]
                bev[k] = _iou_from_inter(inter, area_g, area_d)
                # camera y points down and y is the bottom: a box spans [y - h, y]
                dy = min(gt[g, 1], dt[d, 1]) - max(gt[g, 1] - gt[g, 4], dt[d, 1] - dt[d, 4])
                if dy > 0.0:
                    d3[k] = _iou_from_inter(inter * dy, area_g * gt[g, 4], area_d * dt[d, 4])
    return blk_off, bev, d3


def frame_iou_blocks(gt, gt_off, dt, dt_off):
    """Per-frame GT x detection IoU blocks of camera boxes (OpenPCDet annos layout).

    gt : (G, 7), dt : (D, 7) float64 ``x y z l h w ry``; gt_off, dt_off (F + 1,) int64.
    Returns (blk_off (F + 1,) int64, bev (B,) float64, d3 (B,) float64), frame f's
    block GT-major at ``blk_off[f]``. Same numbers as :func:`modest_bench.iou.camera_ious`
    frame by frame.
    """
    gt = np.ascontiguousarray(gt, np.float64).reshape(-1, 7)
    dt = np.ascontiguousarray(dt, np.float64).reshape(-1, 7)
    gt_bev = np.ascontiguousarray(camera_to_bev(gt))
    dt_bev = np.ascontiguousarray(camera_to_bev(dt))
    gt_rad = 0.5 * np.hypot(gt_bev[:, 2], gt_bev[:, 3])
    dt_rad = 0.5 * np.hypot(dt_bev[:, 2], dt_bev[:, 3])
    return _frame_iou_kernel(gt, gt_bev, gt_rad, np.asarray(gt_off, np.int64), dt, dt_bev, dt_rad,
                             np.asarray(dt_off, np.int64))


@dataclass
class SplitBoxes:
    """GT and one method's detections over a split, concatenated in frame order.

    gt_boxes (G, 7), dt_boxes (D, 7): camera boxes ``x y z l h w ry``;
    gt_class (G,) int index into ``classes``; dt_score (D,) float64;
    gt_off, dt_off (F + 1,) int64; blk_off (F + 1,), bev, d3: IoU blocks.
    """

    frames: list
    classes: tuple
    gt_boxes: np.ndarray
    gt_class: np.ndarray
    gt_off: np.ndarray
    dt_boxes: np.ndarray
    dt_score: np.ndarray
    dt_off: np.ndarray
    blk_off: np.ndarray
    bev: np.ndarray
    d3: np.ndarray
    has_score: bool

    @property
    def n_gt(self) -> int:
        return int(self.gt_off[-1])

    @property
    def n_dt(self) -> int:
        return int(self.dt_off[-1])


def _concat(labels_list):
    boxes = [lab.boxes_camera() for lab in labels_list]
    off = np.zeros(len(boxes) + 1, np.int64)
    off[1:] = np.cumsum([len(b) for b in boxes])
    cat = np.ascontiguousarray(np.concatenate(boxes, 0)) if boxes else np.zeros((0, 7))
    return cat.reshape(-1, 7).astype(np.float64), off


def build_split(frames, gt: dict, pred: dict, classes) -> SplitBoxes:
    """Concatenate GT and predictions of ``frames`` and compute the IoU blocks.

    gt, pred : dict frame id -> :class:`~modest_bench.kitti.Labels`. GT types must be in
    ``classes``; a prediction set without scores gets score 1 everywhere (all equal).
    """
    frames = list(frames)
    classes = tuple(classes)
    gt_list = [gt[f] for f in frames]
    dt_list = [pred[f] for f in frames]
    gt_boxes, gt_off = _concat(gt_list)
    dt_boxes, dt_off = _concat(dt_list)
    index = {c: i for i, c in enumerate(classes)}
    gt_class = np.array([index[t] for lab in gt_list for t in lab.type], np.int64)
    with_score = [lab.score is not None for lab in dt_list if len(lab)]
    has_score = bool(with_score) and all(with_score)
    if has_score:
        dt_score = np.concatenate([lab.score for lab in dt_list if len(lab)]).astype(np.float64)
    else:
        dt_score = np.ones(len(dt_boxes))
    blk_off, bev, d3 = frame_iou_blocks(gt_boxes, gt_off, dt_boxes, dt_off)
    return SplitBoxes(frames, classes, gt_boxes, gt_class, gt_off, dt_boxes, dt_score, dt_off,
                      blk_off, bev, d3, has_score)


def range_flags(z: np.ndarray, lo: float, hi: float, mode: str) -> np.ndarray:
    """int8 flags of boxes at camera depth z: 0 inside ``lo < |z| <= hi``; outside -1
    (hard: dropped) or 1 (soft: ignored)."""
    az = np.abs(np.asarray(z, np.float64))
    inside = (az > lo) & (az <= hi)
    return np.where(inside, 0, -1 if mode == "hard" else 1).astype(np.int8)


def _pct(num, den):
    return None if den == 0 else float(100.0 * num / den)


def _pred_quality(matched, on_gt, sel) -> dict:
    """Precision of the boxes ``sel`` and what the unmatched ones lie on."""
    tp, n = int((matched & sel).sum()), int(sel.sum())
    fp = sel & ~matched
    return {"precision": _pct(tp, n), "tp_pred": tp, "n_pred": n,
            "false_on_gt": int((fp & on_gt).sum()), "false_on_nothing": int((fp & ~on_gt).sum())}


def score_split(split: SplitBoxes, protocol: Protocol) -> tuple[dict, dict]:
    """Every metric of the protocol for one method.

    Returns (summary, curves).

    summary
        ``ap_{bev,3d}_{r40,r11}[iou][range]``: KITTI AP in percent (0 without GT).
        ``max_recall_{bev,3d}[iou][class | "all"][range]``: percent of the valid GT of
        that class that are true positives of a threshold pass with every detection
        active (one pooled "Dynamic" matching, split by GT type afterwards); None
        when there is no GT of that class in the range.
        ``label_quality_bev[iou][range]``: ``precision`` and ``recall`` (percent, None
        on an empty denominator) of a greedy one-to-one matching by descending BEV
        IoU > iou, scores ignored (every box counts, as for seeds and pseudo-labels),
        with the counts ``tp_pred, n_pred, tp_gt, n_gt``. In soft mode a box in range
        that matches one just outside counts as matched. What the unmatched boxes lie on:
        ``false_on_gt`` overlap a GT box (BEV IoU > 0: misplaced, a duplicate or a piece
        of an object), ``false_on_nothing`` overlap none. ``small``: the same
        (``precision, tp_pred, n_pred, false_on_gt, false_on_nothing``) for the boxes with a
        footprint under :data:`~modest_bench.kitti.SMALL_AREA`, the people a detector's labels teach it.
    curves
        ``[metric][iou][range] = {"precision": [41], "recall": [41], "thresholds": [T]}``:
        the precision envelope and recall at the score thresholds (zero past T).
    """
    gt_z = split.gt_boxes[:, 2]
    dt_z = split.dt_boxes[:, 2]
    flags = [(range_label(lo, hi), range_flags(gt_z, lo, hi, protocol.range_mode),
              range_flags(dt_z, lo, hi, protocol.range_mode)) for lo, hi in protocol.ranges]
    summary: dict = {}
    curves: dict = {m: {} for m in METRICS}
    for m in METRICS:
        for interp in protocol.interp:
            summary[f"ap_{m}_{interp}"] = {}
        summary[f"max_recall_{m}"] = {}
    summary["label_quality_bev"] = {}
    dt_small = split.dt_boxes[:, 3] * split.dt_boxes[:, 5] < SMALL_AREA
    on_gt = np.zeros(split.n_dt, bool)
    on_gt[matching.candidates_from_blocks(split.bev, split.blk_off, split.gt_off, split.dt_off, 0.0)[1]] = True
    for m in METRICS:
        iou_flat = split.bev if m == "bev" else split.d3
        for thr in protocol.iou:
            key = iou_label(thr)
            cand = matching.candidates_from_blocks(iou_flat, split.blk_off, split.gt_off,
                                                   split.dt_off, float(thr))
            curves[m][key] = {}
            for interp in protocol.interp:
                summary[f"ap_{m}_{interp}"][key] = {}
            recall: dict = {c: {} for c in (*split.classes, "all")}
            lq: dict = {}
            for rname, gflag, dflag in flags:
                curve = matching.evaluate_curve(*cand, split.dt_score, gflag, dflag)
                curves[m][key][rname] = {"precision": curve["precision"].tolist(),
                                         "recall": curve["recall"].tolist(),
                                         "thresholds": curve["thresholds"].tolist()}
                for interp in protocol.interp:
                    summary[f"ap_{m}_{interp}"][key][rname] = matching.average_precision(
                        curve["precision"], interp)
                tp = matching.matched_at_lowest_score(*cand, split.dt_score, gflag, dflag)
                valid = gflag == 0
                for ci, c in enumerate(split.classes):
                    sel = valid & (split.gt_class == ci)
                    recall[c][rname] = _pct(int(tp[sel].sum()), int(sel.sum()))
                recall["all"][rname] = _pct(int(tp[valid].sum()), int(valid.sum()))
                if m == "bev":
                    gm, dm = matching.one_to_one(*cand, split.gt_off, gflag, dflag, split.n_dt)
                    n_gt = int(valid.sum())
                    lq[rname] = {**_pred_quality(dm, on_gt, dflag == 0),
                                 "recall": _pct(int(gm[valid].sum()), n_gt),
                                 "tp_gt": int(gm[valid].sum()), "n_gt": n_gt,
                                 "small": _pred_quality(dm, on_gt, (dflag == 0) & dt_small)}
            summary[f"max_recall_{m}"][key] = recall
            if m == "bev":
                summary["label_quality_bev"][key] = lq
    return summary, curves
