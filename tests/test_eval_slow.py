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
                    # what the unmatched boxes lie on (any GT overlap), all / small ones
                    kinds = {"all": [0, 0, 0, 0], "small": [0, 0, 0, 0]}  # tp, n, on GT, on nothing
                    for (ov, ig, idt, sc, _), fr in zip(data, per_frame):
                        gm, dm = greedy_one_to_one(ov, ig, idt, thr)
                        tpg += sum(1 for i in gm if ig[i] == 0)
                        tpp += sum(1 for j in dm if idt[j] == 0)
                        ngt += sum(1 for v in ig if v == 0)
                        npred += sum(1 for v in idt if v == 0)
                        for j in range(len(idt)):
                            if idt[j] != 0:
                                continue
                            groups = ["all"] + (["small"] if fr["pb"][j, 3] * fr["pb"][j, 5] < 1.5 else [])
                            for gname in groups:
                                k = kinds[gname]
                                k[1] += 1
                                if j in dm:
                                    k[0] += 1
                                elif any(ov[j, i] > 0 for i in range(ov.shape[1])):
                                    k[2] += 1
                                else:
                                    k[3] += 1
                    sm = kinds["small"]
                    lq[rname] = {"precision": 100.0 * tpp / npred if npred else None,
                                 "recall": 100.0 * tpg / ngt if ngt else None,
                                 "false_on_gt": kinds["all"][2], "false_on_nothing": kinds["all"][3],
                                 "small": {"precision": 100.0 * sm[0] / sm[1] if sm[1] else None,
                                           "tp_pred": sm[0], "n_pred": sm[1],
                                           "false_on_gt": sm[2], "false_on_nothing": sm[3]}}
            out[f"max_recall_{metric}"][key] = rec
            if metric == "bev":
                out.setdefault("label_quality_bev", {})[key] = lq
    return out


# ----------------------------------------------------------------------------- random worlds
DIMS_HWL = {"Car": (1.6, 1.9, 4.5), "Truck": (3.0, 2.5, 8.0), "Pedestrian": (1.75, 0.7, 0.7),
            "Cyclist": (1.7, 0.7, 1.8)}


def random_world(seed, n_frames=30, max_gt=8, max_fp=5, score_decimals=1, with_score=True,
                 boundary=(30.0, 50.0, 80.0)):
    """Random GT and noisy predictions (matched copies, duplicates, false positives).

    Some frames have no GT, some no predictions; scores are rounded (ties); a share of
    GT sits exactly on range boundaries. Returns (gt, pred, frames).
    """
    from modest_bench.kitti import Labels

    rng = np.random.default_rng(seed)
    classes = list(DIMS_HWL)
    gt, pred = {}, {}
    frames = [f"{i:06d}" for i in range(n_frames)]
    for f in frames:
        ng = int(rng.integers(0, max_gt + 1)) if rng.random() > 0.1 else 0
        types = rng.choice(classes, ng, p=[0.6, 0.15, 0.15, 0.1])
        dims = np.array([DIMS_HWL[t] for t in types]).reshape(-1, 3) * rng.uniform(0.8, 1.2, (ng, 3))
        loc = np.column_stack([rng.uniform(-15, 15, ng), rng.uniform(1.5, 1.9, ng), rng.uniform(1, 85, ng)])
        if ng:
            on_edge = rng.random(ng) < 0.15
            loc[on_edge, 2] = rng.choice(boundary, int(on_edge.sum()))
        ry = rng.uniform(-np.pi, np.pi, ng)
        gt[f] = Labels.from_boxes(loc, dims, ry, type=list(types))
        keep = rng.random(ng) < 0.75
        k = int(keep.sum())
        pl = loc[keep] + rng.normal(0, 0.3, (k, 3))
        pd = dims[keep] * rng.uniform(0.8, 1.2, (k, 3))
        pr = ry[keep] + rng.normal(0, 0.2, k)
        nf = int(rng.integers(0, max_fp + 1))
        fl = np.column_stack([rng.uniform(-15, 15, nf), rng.uniform(1.5, 1.9, nf), rng.uniform(1, 85, nf)])
        fd = np.tile([1.6, 1.9, 4.5], (nf, 1))
        nd = min(2, k)
        loc_all = np.vstack([pl, fl, pl[:nd] + 0.1])
        dims_all = np.vstack([pd, fd, pd[:nd]])
        ry_all = np.concatenate([pr, rng.uniform(-3, 3, nf), pr[:nd]])
        sc = np.round(rng.uniform(0, 1, len(loc_all)), score_decimals)
        if rng.random() < 0.1:
            loc_all, dims_all, ry_all, sc = loc_all[:0], dims_all[:0], ry_all[:0], sc[:0]
        pred[f] = Labels.from_boxes(loc_all, dims_all, ry_all, score=sc if with_score else None)
    return gt, pred, frames


def assert_close(fast, slow, tol=0.01, path=""):
    """Every number of ``slow`` (nested dicts) matches ``fast`` to ``tol``."""
    if isinstance(slow, dict):
        for k in slow:
            assert k in fast, f"{path}/{k} missing"
            assert_close(fast[k], slow[k], tol, f"{path}/{k}")
    elif slow is None or fast is None:
        assert slow is None and fast is None, f"{path}: {fast} vs {slow}"
    else:
        assert abs(fast - slow) <= tol, f"{path}: fast {fast} vs slow {slow}"
