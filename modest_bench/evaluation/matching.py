"""Matching, accumulation and AP: pure functions over IoU matrices and flags.

This is OpenPCDet's KITTI evaluation (``kitti_object_eval_python/eval.py``) restated
over a whole split at once, in the variant the MODEST authors use (one class, no
difficulty filter, ranges by camera z). Written from its documented behaviour:

1. **First pass** (one per metric, IoU threshold and range). GT boxes are visited in
   frame order; each takes, among the unassigned, not-dropped detections with
   IoU > threshold (strict), the one of *highest score* (first in file order on ties).
   The pair is a true positive when neither is ignored; its score is recorded.
2. **Score thresholds**: OpenPCDet's ``get_thresholds`` over the recorded scores with
   41 sample points (:func:`score_thresholds`).
3. **Threshold passes**, one per score threshold ``t``: detections scoring below ``t``
   are ignored; each GT takes the unassigned detection of *highest IoU* > threshold
   among the non-ignored ones (first on ties), or else the first ignored one that
   overlaps. A GT matched to an ignored detection, or an ignored GT matched to any,
   is neither TP nor FN, and that detection is not an FP. Unassigned non-ignored
   detections scoring ``>= t`` are FPs; unmatched non-ignored GT are FNs.
4. **Precision envelope** ``p[i] = max(p[i:])`` over 41 points (zero where there are
   fewer thresholds); AP_R40 = mean of points 1..40, AP_R11 = mean of points 0, 4, ..., 40,
   both x 100.

Flags: GT ``gt_flag`` and detection ``dt_flag`` are int8 per box: 0 valid, 1 ignored,
-1 dropped (as if absent). Hard range mode drops, soft mode ignores.

Data layout (the data side builds it once per split): boxes of all frames are
concatenated; ``cand_ptr`` (G + 1,), ``cand_det`` (K,), ``cand_iou`` (K,) list, for each
GT in global order, the detections *of its frame* whose IoU exceeds the threshold, in
detection order (CSR). Detections of different frames never share a candidate list,
so one global "assigned" array replaces OpenPCDet's per-frame bookkeeping.

The one deliberate difference: where OpenPCDet divides 0 by 0 (possible only with
ignored boxes, i.e. soft mode) precision and recall are 0 here instead of NaN.
"""

from __future__ import annotations

import numpy as np
from numba import njit

N_SAMPLE_PTS = 41
NO_DETECTION = -10000000.0


# ----------------------------------------------------------------------------- candidates
@njit(cache=True)
def candidates_from_blocks(iou_flat, blk_off, gt_off, dt_off, threshold):
    """CSR lists of (GT -> detections with IoU > threshold) from per-frame IoU blocks.

    iou_flat : (sum_f G_f * D_f,) float64, frame f's block at ``blk_off[f]``, GT-major.
    gt_off, dt_off : (F + 1,) int64 offsets of each frame's GT / detections.
    Returns cand_ptr (G + 1,) int64, cand_det (K,) int64 global detection indices,
    cand_iou (K,) float64.
    """
    n_frames = gt_off.shape[0] - 1
    n_gt = gt_off[n_frames]
    count = 0
    for k in range(iou_flat.shape[0]):
        if iou_flat[k] > threshold:
            count += 1
    cand_ptr = np.zeros(n_gt + 1, np.int64)
    cand_det = np.empty(count, np.int64)
    cand_iou = np.empty(count)
    c = 0
    for f in range(n_frames):
        nd = dt_off[f + 1] - dt_off[f]
        base = blk_off[f]
        for gi in range(gt_off[f + 1] - gt_off[f]):
            g = gt_off[f] + gi
            for dj in range(nd):
                v = iou_flat[base + gi * nd + dj]
                if v > threshold:
                    cand_det[c] = dt_off[f] + dj
                    cand_iou[c] = v
                    c += 1
            cand_ptr[g + 1] = c
    return cand_ptr, cand_det, cand_iou


# ----------------------------------------------------------------------------- passes
@njit(cache=True)
def first_pass(cand_ptr, cand_det, dt_score, gt_flag, dt_flag):
    """Scores of the true positives of the first (highest-score) matching pass.

    Returns (tp_scores (T,) float64, n_valid_gt int).
    """
    n_gt = gt_flag.shape[0]
    assigned = np.zeros(dt_flag.shape[0], np.bool_)
    scores = np.empty(n_gt)
    t = 0
    n_valid = 0
    for g in range(n_gt):
        if gt_flag[g] == -1:
            continue
        if gt_flag[g] == 0:
            n_valid += 1
        best = -1
        best_score = NO_DETECTION
        for c in range(cand_ptr[g], cand_ptr[g + 1]):
            d = cand_det[c]
            if dt_flag[d] == -1 or assigned[d]:
                continue
            if dt_score[d] > best_score:
                best = d
                best_score = dt_score[d]
        if best < 0:
            continue
        assigned[best] = True
        if gt_flag[g] == 0 and dt_flag[best] == 0:
            scores[t] = dt_score[best]
            t += 1
    return scores[:t], n_valid


@njit(cache=True)
def score_thresholds(scores, n_gt, n_sample_pts=41):
    """OpenPCDet's ``get_thresholds``: from the TP scores (any order), the descending
    scores whose recall ``(i + 1) / n_gt`` best approaches each of the sample recalls
    0, 1/40, 2/40, ... The float accumulation of the sample recall is kept as is."""
    s = np.sort(scores)[::-1]
    out = np.empty(s.shape[0])
    k = 0
    current = 0.0
    n = s.shape[0]
    for i in range(n):
        l_recall = (i + 1) / n_gt
        if i < n - 1:
            r_recall = (i + 2) / n_gt
        else:
            r_recall = l_recall
        if (r_recall - current) < (current - l_recall) and i < n - 1:
            continue
        out[k] = s[i]
        k += 1
        current += 1.0 / (n_sample_pts - 1.0)
    return out[:k]


@njit(cache=True)
def match_at_threshold(thresh, cand_ptr, cand_det, cand_iou, dt_score, gt_flag, dt_flag,
                       assigned, stamp, gt_tp, n_active_valid):
    """One threshold pass (highest IoU). ``assigned`` (D,) int64 holds the stamp of the
    pass that assigned a detection (no reset between passes); ``gt_tp`` (G,) bool is
    written: GT g is a true positive. ``n_active_valid``: number of non-ignored
    detections scoring >= thresh. Returns (tp, fp, fn)."""
    tp = 0
    fn = 0
    taken_valid = 0
    n_gt = gt_flag.shape[0]
    for g in range(n_gt):
        gt_tp[g] = False
        if gt_flag[g] == -1:
            continue
        best = -1
        max_overlap = 0.0
        assigned_ignored = False
        for c in range(cand_ptr[g], cand_ptr[g + 1]):
            d = cand_det[c]
            if dt_flag[d] == -1 or assigned[d] == stamp or dt_score[d] < thresh:
                continue
            ov = cand_iou[c]
            if (ov > max_overlap or assigned_ignored) and dt_flag[d] == 0:
                max_overlap = ov
                best = d
                assigned_ignored = False
            elif best < 0 and dt_flag[d] == 1:
                best = d
                assigned_ignored = True
        if best < 0:
            if gt_flag[g] == 0:
                fn += 1
            continue
        assigned[best] = stamp
        if dt_flag[best] == 0:
            taken_valid += 1
            if gt_flag[g] == 0:
                tp += 1
                gt_tp[g] = True
    # false positives: active valid detections left unassigned
    return tp, n_active_valid - taken_valid, fn


@njit(cache=True)
def pr_counts(thresholds, cand_ptr, cand_det, cand_iou, dt_score, gt_flag, dt_flag):
    """(T, 3) int64 tp, fp, fn at each score threshold."""
    out = np.zeros((thresholds.shape[0], 3), np.int64)
    assigned = np.full(dt_flag.shape[0], -1, np.int64)
    gt_tp = np.zeros(gt_flag.shape[0], np.bool_)
    valid_scores = np.sort(dt_score[dt_flag == 0])
    for k in range(thresholds.shape[0]):
        n_active = valid_scores.shape[0] - np.searchsorted(valid_scores, thresholds[k], side="left")
        tp, fp, fn = match_at_threshold(thresholds[k], cand_ptr, cand_det, cand_iou, dt_score,
                                        gt_flag, dt_flag, assigned, k, gt_tp, n_active)
        out[k, 0] = tp
        out[k, 1] = fp
        out[k, 2] = fn
    return out


def matched_at_lowest_score(cand_ptr, cand_det, cand_iou, dt_score, gt_flag, dt_flag) -> np.ndarray:
    """(G,) bool: GT matched (true positive) in a threshold pass with every detection
    active -- the basis of max recall."""
    assigned = np.full(len(dt_flag), -1, np.int64)
    gt_tp = np.zeros(len(gt_flag), np.bool_)
    match_at_threshold(-np.inf, cand_ptr, cand_det, cand_iou, dt_score, gt_flag, dt_flag,
                       assigned, 0, gt_tp, int((dt_flag == 0).sum()))
    return gt_tp


# ----------------------------------------------------------------------------- summarise
def precision_recall(counts: np.ndarray, n_points: int = N_SAMPLE_PTS):
    """Precision (with the KITTI envelope) and recall at the sample points.

    counts : (T, 3) tp, fp, fn from :func:`pr_counts`, T <= n_points.
    Returns precision (n_points,), recall (n_points,), both in [0, 1]; zero past T.
    """
    counts = np.asarray(counts, np.float64)[:n_points]
    prec = np.zeros(n_points)
    rec = np.zeros(n_points)
    if len(counts):
        tp, fp, fn = counts[:, 0], counts[:, 1], counts[:, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            p = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
            r = np.where(tp + fn > 0, tp / (tp + fn), 0.0)
        prec[:len(p)] = p
        rec[:len(r)] = r
    prec = np.maximum.accumulate(prec[::-1])[::-1]  # p[i] = max(p[i:])
    return prec, rec


def average_precision(precision: np.ndarray, interp: str) -> float:
    """KITTI AP in percent from the 41-point precision envelope."""
    p = np.asarray(precision, np.float64)
    if interp == "r40":
        return float(p[1:].sum() / 40.0 * 100.0)
    if interp == "r11":
        return float(p[::4].sum() / 11.0 * 100.0)
    raise ValueError(f"unknown interpolation {interp!r}")


def evaluate_curve(cand_ptr, cand_det, cand_iou, dt_score, gt_flag, dt_flag) -> dict:
    """All three phases for one (metric, IoU threshold, range): returns
    ``{"precision": (41,), "recall": (41,), "thresholds": (T,), "n_gt": int}``."""
    scores, n_valid = first_pass(cand_ptr, cand_det, dt_score, gt_flag, dt_flag)
    if n_valid == 0 or len(scores) == 0:
        thresholds = np.zeros(0)
    else:
        thresholds = score_thresholds(scores, n_valid)[:N_SAMPLE_PTS]
    counts = pr_counts(thresholds, cand_ptr, cand_det, cand_iou, dt_score, gt_flag, dt_flag)
    prec, rec = precision_recall(counts)
    return {"precision": prec, "recall": rec, "thresholds": thresholds, "n_gt": int(n_valid)}


# ----------------------------------------------------------------------------- label quality
@njit(cache=True)
def one_to_one(cand_ptr, cand_det, cand_iou, gt_off, gt_flag, dt_flag, n_dt):
    """Greedy one-to-one matching per frame by descending IoU (ties: GT order, then
    detection order), over pairs whose boxes are not dropped. Scores play no part.
    Returns (gt_matched (G,) bool, dt_matched (D,) bool)."""
    n_gt = gt_flag.shape[0]
    gt_m = np.zeros(n_gt, np.bool_)
    dt_m = np.zeros(n_dt, np.bool_)
    for f in range(gt_off.shape[0] - 1):
        lo = cand_ptr[gt_off[f]]
        hi = cand_ptr[gt_off[f + 1]]
        if hi == lo:
            continue
        pair_g = np.empty(hi - lo, np.int64)
        for g in range(gt_off[f], gt_off[f + 1]):
            for c in range(cand_ptr[g], cand_ptr[g + 1]):
                pair_g[c - lo] = g
        order = np.argsort(-cand_iou[lo:hi], kind="mergesort")
        for k in order:
            g = pair_g[k]
            d = cand_det[lo + k]
            if gt_flag[g] == -1 or dt_flag[d] == -1 or gt_m[g] or dt_m[d]:
                continue
            gt_m[g] = True
            dt_m[d] = True
    return gt_m, dt_m
