"""Hand-worked cases of the KITTI/MODEST protocol: the 41-GT cap, the strict IoU
threshold, range boundaries, hard vs soft ranges, empty frames, the two matching
rules, label quality and max recall."""

from __future__ import annotations

import numpy as np
import pytest

from modest_bench.evaluation import matching
from modest_bench.evaluation.protocol import get_protocol
from modest_bench.evaluation.scoring import build_split, score_split
from modest_bench.kitti import Labels


def boxes(rows, score=None, types="Car"):
    """Axis-aligned camera boxes from (x, z, l, w) rows; height 1.5, bottom at y = 1.6.
    With ry = 0 every coordinate is exact, so IoUs like 0.5 are exact too."""
    rows = np.asarray(rows, float).reshape(-1, 4)
    n = len(rows)
    loc = np.column_stack([rows[:, 0], np.full(n, 1.6), rows[:, 1]])
    dims = np.column_stack([np.full(n, 1.5), rows[:, 3], rows[:, 2]])  # h w l
    return Labels.from_boxes(loc, dims, np.zeros(n), type=types if isinstance(types, str) else list(types),
                             score=score)


def run(gt_frames, pred_frames, **proto):
    frames = [f"{i:06d}" for i in range(len(gt_frames))]
    protocol = get_protocol("modest-lyft", **proto)
    gt = dict(zip(frames, gt_frames))
    pred = dict(zip(frames, pred_frames))
    return score_split(build_split(frames, gt, pred, protocol.classes), protocol)


def perfect(n, z=10.0):
    """n GT spread along x at depth z, and identical detections (score 0.9)."""
    rows = [(5.0 * i, z, 4.0, 2.0) for i in range(n)]
    return boxes(rows), boxes(rows, score=np.full(n, 0.9))


@pytest.mark.parametrize("n, r40, r11", [(1, 0.0, 100 / 11), (10, 22.5, 300 / 11), (40, 97.5, 1000 / 11),
                                         (41, 100.0, 100.0), (80, 100.0, 100.0)])
def test_41_gt_cap(n, r40, r11):
    g, p = perfect(n)
    s, curves = run([g], [p])
    for m in ("bev", "3d"):
        assert s[f"ap_{m}_r40"]["0.25"]["0-30"] == pytest.approx(r40, abs=1e-9), (m, n)
        assert s[f"ap_{m}_r11"]["0.5"]["0-30"] == pytest.approx(r11, abs=1e-9), (m, n)
        assert s[f"ap_{m}_r40"]["0.25"]["30-50"] == 0.0  # no GT there
    assert len(curves["bev"]["0.25"]["0-30"]["thresholds"]) == min(n, 41)


def test_41_gt_cap_spread_over_frames():
    frames = [perfect(1) for _ in range(41)]
    s, _ = run([g for g, _ in frames], [p for _, p in frames])
    assert s["ap_bev_r40"]["0.25"]["0-80"] == pytest.approx(100.0)


def test_strict_iou_threshold():
    # a 4x2 GT and a 2x2 detection nested in it, same centre: IoU is exactly 0.5 (BEV and 3D)
    gts = boxes([(5.0 * i, 10, 4, 2) for i in range(41)])
    dets = boxes([(5.0 * i, 10, 2, 2) for i in range(41)], score=np.full(41, 0.8))
    s, _ = run([gts], [dets], iou=(0.25, 0.5))
    for m in ("bev", "3d"):
        assert s[f"ap_{m}_r40"]["0.25"]["0-30"] == pytest.approx(100.0)
        assert s[f"ap_{m}_r40"]["0.5"]["0-30"] == 0.0, "IoU == threshold must not match"
        assert s[f"max_recall_{m}"]["0.5"]["all"]["0-30"] == 0.0
    assert s["label_quality_bev"]["0.5"]["0-30"]["recall"] == 0.0
    assert s["label_quality_bev"]["0.25"]["0-30"]["recall"] == 100.0


def test_range_boundaries_are_lo_exclusive_hi_inclusive():
    g30, p30 = perfect(41, z=30.0)
    g50, p50 = perfect(41, z=50.0)
    s, _ = run([g30, g50], [p30, p50])
    ap = s["ap_bev_r40"]["0.25"]
    assert ap["0-30"] == pytest.approx(100.0)   # z = 30 is in 0-30 ...
    assert ap["30-50"] == pytest.approx(100.0)  # ... and z = 50 in 30-50 (not 50-80)
    assert ap["50-80"] == 0.0
    lq = s["label_quality_bev"]["0.25"]
    assert (lq["0-30"]["n_gt"], lq["30-50"]["n_gt"], lq["50-80"]["n_gt"], lq["0-80"]["n_gt"]) == (41, 41, 0, 82)
    g, p = perfect(41, z=-30.0)  # |z|: boxes behind the camera count by their distance
    s, _ = run([g], [p])
    assert s["ap_bev_r40"]["0.25"]["0-30"] == pytest.approx(100.0)


def test_hard_vs_soft_at_a_boundary():
    """A high-scoring detection just inside 0-30 whose GT lies just outside: hard mode
    drops the GT, so the detection is a false positive; soft mode ignores the GT, so
    its match is neither TP nor FP."""
    g, p = perfect(41)
    g_edge = boxes([(-20, 30.01, 4, 2)])
    p_edge = boxes([(-20, 29.99, 4, 2)], score=[0.95])
    gts = [g, g_edge]
    dets = [p, p_edge]
    hard, _ = run(gts, dets, range_mode="hard")
    soft, _ = run(gts, dets, range_mode="soft")
    assert hard["ap_bev_r40"]["0.25"]["0-30"] == pytest.approx(100 * 41 / 42)
    assert soft["ap_bev_r40"]["0.25"]["0-30"] == pytest.approx(100.0)
    assert hard["ap_bev_r40"]["0.25"]["0-80"] == pytest.approx(100.0)
    # label quality: hard counts the detection unmatched; soft counts it matched
    assert hard["label_quality_bev"]["0.25"]["0-30"]["precision"] == pytest.approx(100 * 41 / 42)
    assert soft["label_quality_bev"]["0.25"]["0-30"]["precision"] == pytest.approx(100.0)


def test_empty_frames_and_files():
    g, p = perfect(41)
    empty = Labels.empty()
    empty_scored = Labels.empty(with_score=True)
    # frames without GT and without predictions change nothing
    s, _ = run([g, empty, empty], [p, empty_scored, empty])
    assert s["ap_bev_r40"]["0.25"]["0-30"] == pytest.approx(100.0)
    # a frame with predictions but no GT adds false positives
    fp = boxes([(0, 20, 4, 2)], score=[0.99])
    s, _ = run([g, empty], [p, fp])
    assert s["ap_bev_r40"]["0.25"]["0-30"] == pytest.approx(100 * 41 / 42)
    # all prediction files empty: AP 0, recall 0, precision undefined
    s, _ = run([g, empty], [empty, empty])
    assert s["ap_bev_r40"]["0.25"]["0-80"] == 0.0
    assert s["max_recall_bev"]["0.25"]["all"]["0-80"] == 0.0
    assert s["label_quality_bev"]["0.25"]["0-80"]["precision"] is None
    # nothing at all
    s, _ = run([empty], [empty])
    assert s["ap_3d_r11"]["0.5"]["0-80"] == 0.0
    assert s["max_recall_bev"]["0.5"]["Car"]["0-80"] is None


def test_first_pass_takes_highest_score_threshold_pass_highest_iou():
    """OpenPCDet: the first pass (which fixes the score thresholds) gives a GT the
    overlapping detection of highest *score*; the threshold passes give it the one of
    highest *IoU*."""
    g = boxes([(0, 10, 4, 2), (3.0, 10, 4, 2)])
    # d0 (score 0.9) overlaps g0 with IoU 0.6 and g1 with IoU 1/3; d1 (0.8) is g0 exactly
    d = boxes([(1.0, 10, 4, 2), (0, 10, 4, 2)], score=[0.9, 0.8])
    frames = ["a"]
    proto = get_protocol("modest-lyft", iou=(0.25,))
    split = build_split(frames, {"a": g}, {"a": d}, proto.classes)
    cand = matching.candidates_from_blocks(split.bev, split.blk_off, split.gt_off, split.dt_off, 0.25)
    flags_g = np.zeros(2, np.int8)
    flags_d = np.zeros(2, np.int8)
    scores, n_valid = matching.first_pass(*cand[:2], split.dt_score, flags_g, flags_d)
    assert n_valid == 2 and scores.tolist() == [0.9]  # g0 took d0 (score), g1 got nothing left
    counts = matching.pr_counts(np.array([0.8]), *cand, split.dt_score, flags_g, flags_d)
    assert counts.tolist() == [[2, 0, 0]]  # by IoU: g0 -> d1, g1 -> d0


def test_label_quality_and_max_recall_by_class():
    g = boxes([(0, 10, 4, 2), (10, 10, 4, 2), (20, 60, 0.7, 0.7)], types=["Car", "Car", "Pedestrian"])
    d = boxes([(0, 10, 4, 2), (20, 60, 0.7, 0.7), (-10, 10, 4, 2), (0.2, 10, 4, 2)],
              score=[0.5, 0.6, 0.9, 0.7])
    s, _ = run([g], [d])
    rec = s["max_recall_bev"]["0.25"]
    assert rec["Car"]["0-80"] == pytest.approx(50.0)
    assert rec["Pedestrian"]["0-80"] == pytest.approx(100.0)
    assert rec["Truck"]["0-80"] is None and rec["Cyclist"]["0-30"] is None
    assert rec["all"]["0-80"] == pytest.approx(200 / 3)
    assert rec["Pedestrian"]["0-30"] is None and rec["Car"]["0-30"] == pytest.approx(50.0)
    lq = s["label_quality_bev"]["0.25"]["0-80"]
    # one-to-one: g0 <-> d0 (IoU 1), the duplicate d3 stays unmatched; g2 <-> d1
    assert lq["precision"] == pytest.approx(50.0) and lq["recall"] == pytest.approx(200 / 3)
    assert (lq["tp_pred"], lq["n_pred"], lq["tp_gt"], lq["n_gt"]) == (2, 4, 2, 3)


def test_label_quality_says_what_the_false_boxes_lie_on():
    """Hand-worked: the unmatched boxes split into those overlapping a GT box (a piece of a
    car, a person's box placed 0.5 m off) and those on nothing, overall and for the small
    boxes (footprint under 1.5 m^2), per range."""
    g = boxes([(0, 10, 4, 2), (20, 20, 0.7, 0.7)], types=["Car", "Pedestrian"])
    d = boxes([(0, 10, 4, 2),          # the car: matched
               (1.5, 10, 0.6, 0.6),    # small, on the car: false, on a GT
               (20, 20, 0.6, 0.6),     # the pedestrian: matched
               (30, 40, 0.6, 0.6),     # small, on nothing, at 30-50 m
               (-10, 10, 4, 2),        # a car on nothing
               (20.5, 20, 0.6, 0.6)])  # small, overlapping the pedestrian by too little
    lq = run([g], [d])[0]["label_quality_bev"]["0.25"]
    a = lq["0-80"]
    assert (a["tp_pred"], a["n_pred"], a["false_on_gt"], a["false_on_nothing"]) == (2, 6, 2, 2)
    assert a["small"] == {"precision": 25.0, "tp_pred": 1, "n_pred": 4, "false_on_gt": 2, "false_on_nothing": 1}
    near, mid = lq["0-30"], lq["30-50"]
    assert (near["false_on_gt"], near["false_on_nothing"]) == (2, 1)
    assert near["small"] == {"precision": 100 / 3, "tp_pred": 1, "n_pred": 3, "false_on_gt": 2, "false_on_nothing": 0}
    assert mid["small"] == {"precision": 0.0, "tp_pred": 0, "n_pred": 1, "false_on_gt": 0, "false_on_nothing": 1}
    assert lq["50-80"]["small"] == {"precision": None, "tp_pred": 0, "n_pred": 0, "false_on_gt": 0,
                                    "false_on_nothing": 0}


def test_all_equal_scores_for_label_sets():
    """Without scores every box scores 1: every threshold is 1, so precision is the
    same at every sample point up to the recall reached."""
    g, _ = perfect(41)
    d = boxes([(5.0 * i, 10, 4, 2) for i in range(41)] + [(300, 10, 4, 2)])
    s, curves = run([g], [d])
    assert curves["bev"]["0.25"]["0-30"]["thresholds"] == [1.0] * 41
    assert s["ap_bev_r40"]["0.25"]["0-30"] == pytest.approx(100 * 41 / 42)
    assert s["ap_bev_r11"]["0.25"]["0-30"] == pytest.approx(100 * 41 / 42)
    assert s["label_quality_bev"]["0.25"]["0-30"]["precision"] == pytest.approx(100 * 41 / 42)
    # half the GT found: the envelope stops near recall 1/2
    d_half = boxes([(5.0 * i, 10, 4, 2) for i in range(0, 41, 2)])
    s, curves = run([g], [d_half])
    n_thr = len(curves["bev"]["0.25"]["0-30"]["thresholds"])
    assert 20 <= n_thr <= 22
    assert s["ap_bev_r40"]["0.25"]["0-30"] == pytest.approx(100 * (n_thr - 1) / 40)


def test_score_thresholds_sampling():
    # 41 TP of 41 GT -> every score is a threshold; of 82 GT -> roughly every other one
    s = np.linspace(1, 0.01, 41)
    assert len(matching.score_thresholds(s, 41)) == 41
    t = matching.score_thresholds(s, 82)
    assert 20 <= len(t) <= 22 and t[0] == 1.0 and t[-1] == s[-1]
    assert len(matching.score_thresholds(np.zeros(0), 5)) == 0


def test_precision_envelope():
    counts = np.array([[1, 1, 3], [3, 1, 1], [4, 4, 0]])
    p, r = matching.precision_recall(counts)
    assert p[:3].tolist() == [0.75, 0.75, 0.5] and p[3:].sum() == 0
    assert r[:3].tolist() == [0.25, 0.75, 1.0]
    assert matching.average_precision(p, "r40") == pytest.approx((0.75 + 0.5) / 40 * 100)
    assert matching.average_precision(p, "r11") == pytest.approx(0.75 / 11 * 100)
