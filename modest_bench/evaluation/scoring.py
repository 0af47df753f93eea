"""The data side of the evaluation: boxes of a split concatenated once, GT x detection
IoU matrices (BEV and 3D) computed once per frame, then every metric of the protocol
read off them through :mod:`.matching`.

Nothing here reads files; :mod:`.loading` does, :mod:`.api` ties both together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..iou import camera_iou_pair
from ..kitti import Labels
from . import matching
from .protocol import Protocol, iou_label, range_label

METRICS = ("bev", "3d")


@njit(cache=True)
def frame_iou_blocks(gt, gt_off, dt, dt_off):
    """Per-frame GT x detection IoU blocks of camera boxes (OpenPCDet annos layout).

    gt : (G, 7), dt : (D, 7) float64 ``x y z l h w ry``; gt_off, dt_off (F + 1,) int64.
    Returns (blk_off (F + 1,) int64, bev (B,) float64, d3 (B,) float64), frame f's
    block GT-major at ``blk_off[f]``.
    """
    n_frames = gt_off.shape[0] - 1
    blk_off = np.zeros(n_frames + 1, np.int64)
    for f in range(n_frames):
        blk_off[f + 1] = blk_off[f] + (gt_off[f + 1] - gt_off[f]) * (dt_off[f + 1] - dt_off[f])
    bev = np.zeros(blk_off[n_frames])
    d3 = np.zeros(blk_off[n_frames])
    ba = np.empty(5)
    bb = np.empty(5)
    ca = np.empty((4, 2))
    cb = np.empty((4, 2))
    buf_a = np.empty((16, 2))
    buf_b = np.empty((16, 2))
    for f in range(n_frames):
        nd = dt_off[f + 1] - dt_off[f]
        for gi in range(gt_off[f + 1] - gt_off[f]):
            g = gt_off[f] + gi
            for dj in range(nd):
                k = blk_off[f] + gi * nd + dj
                bev[k], d3[k] = camera_iou_pair(gt[g], dt[dt_off[f] + dj], ba, bb, ca, cb, buf_a, buf_b)
    return blk_off, bev, d3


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


def score_split(split: SplitBoxes, protocol: Protocol) -> tuple[dict, dict]:
    """Every metric of the protocol for one method.

    Returns (summary, curves): summary has ``ap_{bev,3d}_{r40,r11}[iou][range]``
    (percent), ``max_recall_{bev,3d}[iou][class|"all"][range]`` (percent or None when
    there is no GT of that class in range) and ``label_quality_bev[iou][range]``
    ``{"precision", "recall", "tp", "n_pred", "n_gt"}`` (percent or None); curves has
    ``[metric][iou][range] = {"precision": [41], "recall": [41], "thresholds": [...]}``.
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
                    n_pred = int((dflag == 0).sum())
                    n_gt = int(valid.sum())
                    lq[rname] = {"precision": _pct(int(dm[dflag == 0].sum()), n_pred),
                                 "recall": _pct(int(gm[valid].sum()), n_gt),
                                 "tp_pred": int(dm[dflag == 0].sum()),
                                 "tp_gt": int(gm[valid].sum()),
                                 "n_pred": n_pred, "n_gt": n_gt}
            summary[f"max_recall_{m}"][key] = recall
            if m == "bev":
                summary["label_quality_bev"][key] = lq
    return summary, curves


def empty_labels_like(with_score: bool) -> Labels:
    return Labels.empty(with_score=with_score)
