"""An independent, deliberately plain implementation of the MODEST evaluation protocol:
per-frame Python loops in the shape of OpenPCDet's ``eval_class`` /
``compute_statistics_jit``, with IoU from shapely polygons. The fast evaluator is
tested against it (tests/test_eval_*.py) and timed against it (bench/eval_speed.py).

Input: ``gt`` / ``pred`` dicts frame id -> Labels, a frame list, a Protocol.
Output: the same summary structure as ``modest_bench.evaluation.scoring.score_split``.
"""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import Polygon


def footprint(box):
    """Shapely polygon of a camera box (x y z l h w ry) in the x-z plane, from KITTI's
    rotation matrix R_y(ry) applied to the local corners."""
    x, _, z, l, _, w, ry = box
    c, s = math.cos(ry), math.sin(ry)
    pts = []
    for dl, dw in ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2)):
        pts.append((x + c * dl + s * dw, z - s * dl + c * dw))
    return Polygon(pts)


def frame_ious(gt_boxes, dt_boxes):
    """(D, G) BEV and 3D IoU, detection-major like OpenPCDet's overlaps."""
    bev = np.zeros((len(dt_boxes), len(gt_boxes)))
    d3 = np.zeros_like(bev)
    gpolys = [footprint(b) for b in gt_boxes]
    for j, db in enumerate(dt_boxes):
        p = footprint(db)
        for i, gb in enumerate(gt_boxes):
            q = gpolys[i]
            if not p.intersects(q):
                continue
            inter = p.intersection(q).area
            if inter <= 0:
                continue
            bev[j, i] = inter / (p.area + q.area - inter)
            dy = min(db[1], gb[1]) - max(db[1] - db[4], gb[1] - gb[4])
            if dy > 0:
                vi = inter * dy
                d3[j, i] = vi / (p.area * db[4] + q.area * gb[4] - vi)
    return bev, d3


def statistics(overlaps, ignored_gt, ignored_det, scores, min_overlap, thresh, compute_fp):
    """compute_statistics_jit in plain Python. Returns tp, fp, fn, tp scores, tp gt idx."""
    n_det = len(scores)
    assigned = [False] * n_det
    below = [compute_fp and scores[j] < thresh for j in range(n_det)]
    tp = fp = fn = 0
    tp_scores, tp_gt = [], []
    for i in range(len(ignored_gt)):
        if ignored_gt[i] == -1:
            continue
        det_idx, found, best_score, max_ov, took_ignored = -1, False, -1e7, 0.0, False
        for j in range(n_det):
            if ignored_det[j] == -1 or assigned[j] or below[j]:
                continue
            ov = overlaps[j, i]
            if not ov > min_overlap:
                continue
            if not compute_fp:
                if scores[j] > best_score:
                    det_idx, found, best_score = j, True, scores[j]
            elif ignored_det[j] == 0 and (ov > max_ov or took_ignored):
                det_idx, found, max_ov, took_ignored = j, True, ov, False
            elif ignored_det[j] == 1 and not found:
                det_idx, found, took_ignored = j, True, True
        if not found:
            if ignored_gt[i] == 0:
                fn += 1
        elif ignored_gt[i] == 1 or ignored_det[det_idx] == 1:
            assigned[det_idx] = True
        else:
            tp += 1
            tp_scores.append(scores[det_idx])
            tp_gt.append(i)
            assigned[det_idx] = True
    if compute_fp:
        fp = sum(1 for j in range(n_det)
                 if ignored_det[j] == 0 and not assigned[j] and not below[j])
    return tp, fp, fn, tp_scores, tp_gt


def get_thresholds(scores, num_gt, num_pts=41):
    scores = sorted(scores, reverse=True)
    current, out = 0.0, []
    for i, s in enumerate(scores):
        l_r = (i + 1) / num_gt
        r_r = (i + 2) / num_gt if i < len(scores) - 1 else l_r
        if (r_r - current) < (current - l_r) and i < len(scores) - 1:
            continue
        out.append(s)
        current += 1 / (num_pts - 1.0)
    return out


def flags_for(z, lo, hi, mode):
    out = []
    for v in z:
        inside = lo < abs(v) <= hi
        out.append(0 if inside else (-1 if mode == "hard" else 1))
    return out


def greedy_one_to_one(ov, ig, idt, thr):
    """Label quality matching: pairs by descending IoU, ties by (gt, det) order."""
    pairs = [(-ov[j, i], i, j) for i in range(ov.shape[1]) for j in range(ov.shape[0])
             if ov[j, i] > thr and ig[i] != -1 and idt[j] != -1]
    pairs.sort()
    gm, dm = set(), set()
    for _, i, j in pairs:
        if i in gm or j in dm:
            continue
        gm.add(i)
        dm.add(j)
    return gm, dm


def slow_evaluate(gt, pred, frames, protocol, classes=None):
    classes = list(protocol.classes if classes is None else classes)
    per_frame = []
    for f in frames:
        g, p = gt[f], pred[f]
        gb, pb = g.boxes_camera(), p.boxes_camera()
        scores = list(p.score) if p.score is not None else [1.0] * len(p)
        bev, d3 = frame_ious(gb, pb)
        per_frame.append({"gb": gb, "pb": pb, "scores": scores, "bev": bev, "3d": d3, "types": list(g.type)})
    out = {}
    for metric in ("bev", "3d"):
        for interp in protocol.interp:
            out[f"ap_{metric}_{interp}"] = {}
        out[f"max_recall_{metric}"] = {}
        for thr in protocol.iou:
            key = repr(float(thr))
            for interp in protocol.interp:
                out[f"ap_{metric}_{interp}"][key] = {}
            rec = {c: {} for c in classes + ["all"]}
            lq = {}
            for lo, hi in protocol.ranges:
                rname = f"{lo:g}-{hi:g}"
                data = []
                n_valid = 0
                first = []
                for fr in per_frame:
                    ig = flags_for(fr["gb"][:, 2], lo, hi, protocol.range_mode)
                    idt = flags_for(fr["pb"][:, 2], lo, hi, protocol.range_mode)
                    n_valid += sum(1 for v in ig if v == 0)
                    ov = fr[metric]
                    data.append((ov, ig, idt, fr["scores"], fr["types"]))
                    first += statistics(ov, ig, idt, fr["scores"], thr, 0.0, False)[3]
                ths = get_thresholds(first, n_valid) if n_valid else []
                prec = [0.0] * 41
                for k, t in enumerate(ths[:41]):
                    tp = fp = fn = 0
                    for ov, ig, idt, sc, _ in data:
                        a, b, c, _, _ = statistics(ov, ig, idt, sc, thr, t, True)
                        tp, fp, fn = tp + a, fp + b, fn + c
                    prec[k] = tp / (tp + fp) if tp + fp else 0.0
                env = [max(prec[i:]) for i in range(41)]
                if "r40" in protocol.interp:
                    out[f"ap_{metric}_r40"][key][rname] = sum(env[1:]) / 40 * 100
                if "r11" in protocol.interp:
                    out[f"ap_{metric}_r11"][key][rname] = sum(env[0::4]) / 11 * 100
                # max recall: a threshold pass with every detection active
                hit = {c: [0, 0] for c in classes}
                for ov, ig, idt, sc, types in data:
                    _, _, _, _, tp_gt = statistics(ov, ig, idt, sc, thr, -math.inf, True)
                    for i, t in enumerate(types):
                        if ig[i] == 0:
                            hit[t][1] += 1
                            hit[t][0] += i in tp_gt
                for c in classes:
                    rec[c][rname] = 100.0 * hit[c][0] / hit[c][1] if hit[c][1] else None
                tot = [sum(hit[c][0] for c in classes), sum(hit[c][1] for c in classes)]
                rec["all"][rname] = 100.0 * tot[0] / tot[1] if tot[1] else None
                if metric == "bev":
                    tpp = tpg = npred = ngt = 0
                    for ov, ig, idt, sc, _ in data:
                        gm, dm = greedy_one_to_one(ov, ig, idt, thr)
                        tpg += sum(1 for i in gm if ig[i] == 0)
                        tpp += sum(1 for j in dm if idt[j] == 0)
                        ngt += sum(1 for v in ig if v == 0)
                        npred += sum(1 for v in idt if v == 0)
                    lq[rname] = {"precision": 100.0 * tpp / npred if npred else None,
                                 "recall": 100.0 * tpg / ngt if ngt else None}
            out[f"max_recall_{metric}"][key] = rec
            if metric == "bev":
                out.setdefault("label_quality_bev", {})[key] = lq
    return out
