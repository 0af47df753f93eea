"""PP score on the embedded synthetic world (Lyft format, tiny preset): fast path ==
reference, movers far below background, persistent parked cars high."""

from __future__ import annotations

import numpy as np

from modest_bench.dataset import Dataset
from modest_bench.geometry import labels_to_lidar, points_in_boxes
from modest_bench.reference import pp_score as pp
from modest_bench.reference.aggregate import aggregate_traversal


def test_fast_equals_reference_on_tiny_lyft(tiny_lyft_pp):
    ds = Dataset(tiny_lyft_pp)
    frames = list(ds.traversals)[:2]
    assert frames, "the tiny world must have frames with traversals"
    for f in frames:
        travs = ds.traversals[f]
        xyz = ds.points(f)[:, :3].astype(np.float64)
        clouds = [aggregate_traversal(ds, f, t) for t in travs]
        ref_counts = pp.radius_counts_reference(xyz, clouds, 0.3)
        ref = pp.pp_score_reference(ref_counts).astype(np.float32)
        np.testing.assert_allclose(pp.load_pp_score(tiny_lyft_pp, f), ref, atol=1e-6, rtol=0, err_msg=f)
        np.testing.assert_array_equal(pp.radius_counts(xyz, clouds, 0.3), ref_counts, err_msg=f)


def test_movers_low_background_high_persistent_cars_high(tiny_lyft_pp):
    ds = Dataset(tiny_lyft_pp)
    in_boxes, background, box_means = [], [], []
    for f in ds.traversals:
        tau = pp.load_pp_score(tiny_lyft_pp, f)
        pts = ds.points(f)
        boxes = labels_to_lidar(ds.labels(f, "label_full"), ds.calib(f))
        inside = points_in_boxes(pts, boxes)
        background.append(tau[~inside.any(1)])
        for j in range(len(boxes)):
            if inside[:, j].sum() >= 20:
                in_boxes.append(tau[inside[:, j]])
                box_means.append(tau[inside[:, j]].mean())
    box_means = np.array(box_means)
    bg = np.concatenate(background).mean()
    # most GT objects move (or are parked only that day): their points score low ...
    low = box_means < 0.3
    assert low.mean() > 0.5, box_means
    assert np.concatenate([v for v, m in zip(in_boxes, low) if m]).mean() < bg / 3
    assert bg > 0.6
    # ... while the district's persistent parked cars look like background (paper's failure case)
    assert (box_means > 0.6).sum() >= 1, box_means
