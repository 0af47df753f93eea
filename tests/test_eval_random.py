"""The fast evaluator against the independent slow implementation (plain Python loops +
shapely IoU, tests/test_eval_slow.py) on random inputs, to 0.01 AP."""

from __future__ import annotations

import pytest

from modest_bench.evaluation.protocol import get_protocol
from modest_bench.evaluation.scoring import build_split, score_split
from test_eval_slow import assert_close, random_world, slow_evaluate


@pytest.mark.parametrize("mode", ["hard", "soft"])
@pytest.mark.parametrize("seed", range(8))
def test_random_worlds_match_slow(seed, mode):
    gt, pred, frames = random_world(seed, n_frames=25)
    proto = get_protocol("modest-lyft", range_mode=mode)
    fast, _ = score_split(build_split(frames, gt, pred, proto.classes), proto)
    slow = slow_evaluate(gt, pred, frames, proto)
    assert_close(fast, slow, path=f"seed {seed} {mode}")


@pytest.mark.parametrize("seed", range(3))
def test_label_sets_without_scores_match_slow(seed):
    gt, pred, frames = random_world(100 + seed, n_frames=20, with_score=False)
    proto = get_protocol("modest-lyft")
    split = build_split(frames, gt, pred, proto.classes)
    assert not split.has_score
    fast, _ = score_split(split, proto)
    assert_close(fast, slow_evaluate(gt, pred, frames, proto), path=f"seed {seed} no score")


def test_dense_ties_and_other_ious():
    gt, pred, frames = random_world(7, n_frames=20, max_gt=12, max_fp=10, score_decimals=0)
    proto = get_protocol("modest-lyft", iou=(0.1, 0.3, 0.7), ranges=((0, 20), (20, 85)))
    fast, _ = score_split(build_split(frames, gt, pred, proto.classes), proto)
    assert_close(fast, slow_evaluate(gt, pred, frames, proto), path="ties")


def test_many_gt_frames_reach_forty_thresholds():
    """Enough GT that the 41-point threshold sampling is exercised fully."""
    gt, pred, frames = random_world(11, n_frames=40, max_gt=10, score_decimals=3)
    proto = get_protocol("modest-lyft", interp=("r40", "r11"))
    fast, curves = score_split(build_split(frames, gt, pred, proto.classes), proto)
    assert len(curves["bev"]["0.25"]["0-80"]["thresholds"]) > 20
    assert_close(fast, slow_evaluate(gt, pred, frames, proto), path="41 points")


def test_frame_blocks_equal_pairwise_ious():
    import numpy as np

    from modest_bench.iou import camera_ious
    from modest_bench.evaluation.scoring import build_split

    gt, pred, frames = random_world(5, n_frames=15)
    split = build_split(frames, gt, pred, ("Car", "Truck", "Pedestrian", "Cyclist"))
    for f, fid in enumerate(frames):
        bev, d3 = camera_ious(gt[fid].boxes_camera(), pred[fid].boxes_camera())
        lo, hi = split.blk_off[f], split.blk_off[f + 1]
        np.testing.assert_allclose(split.bev[lo:hi], bev.reshape(-1), rtol=0, atol=1e-12)
        np.testing.assert_allclose(split.d3[lo:hi], d3.reshape(-1), rtol=0, atol=1e-12)
