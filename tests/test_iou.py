"""Rotated IoU against shapely polygons (an independent computation), on random and
hand-built boxes: touching, nested, identical, degenerate angles."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from modest_bench.iou import bev_iou, bev_iou_camera, camera_ious, iou_3d, nms_bev


def _poly_bev(b):
    """Shapely polygon of a BEV box (cx, cy, l, w, angle), built from the definition."""
    cx, cy, l, w, a = b
    u = np.array([math.cos(a), math.sin(a)])
    v = np.array([-math.sin(a), math.cos(a)])
    c = np.array([cx, cy])
    pts = [c + sl * l / 2 * u + sw * w / 2 * v for sl, sw in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return Polygon(pts)


def _poly_camera(b):
    """Footprint of a KITTI camera box in the (x, z) plane via KITTI's R_y(ry)."""
    x, y, z, l, h, w, ry = b
    r = np.array([[math.cos(ry), math.sin(ry)], [-math.sin(ry), math.cos(ry)]])  # x-z rows of R_y
    local = np.array([[l / 2, w / 2], [-l / 2, w / 2], [-l / 2, -w / 2], [l / 2, -w / 2]])
    pts = local @ r.T + np.array([x, z])
    return Polygon(pts)


def shapely_bev(a, b):
    out = np.zeros((len(a), len(b)))
    for i, p in enumerate(map(_poly_bev, a)):
        for j, q in enumerate(map(_poly_bev, b)):
            u = p.union(q).area
            out[i, j] = p.intersection(q).area / u if u > 0 else 0.0
    return out


def shapely_camera(a, b):
    bev = np.zeros((len(a), len(b)))
    d3 = np.zeros((len(a), len(b)))
    for i, ba in enumerate(a):
        p = _poly_camera(ba)
        for j, bb in enumerate(b):
            q = _poly_camera(bb)
            inter = p.intersection(q).area
            bev[i, j] = inter / (p.area + q.area - inter) if inter > 0 else 0.0
            dy = min(ba[1], bb[1]) - max(ba[1] - ba[4], bb[1] - bb[4])
            vi = inter * max(dy, 0.0)
            va, vb = p.area * ba[4], q.area * bb[4]
            d3[i, j] = vi / (va + vb - vi) if vi > 0 else 0.0
    return bev, d3


def random_bev(rng, n, spread=6.0):
    return np.column_stack([
        rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n),
        rng.uniform(0.3, 6.0, n), rng.uniform(0.3, 3.0, n), rng.uniform(-np.pi, np.pi, n)])


def random_camera(rng, n, spread=5.0):
    return np.column_stack([
        rng.uniform(-spread, spread, n), rng.uniform(0.5, 2.5, n), rng.uniform(5, 5 + 2 * spread, n),
        rng.uniform(0.5, 6.0, n), rng.uniform(0.5, 3.0, n), rng.uniform(0.4, 2.5, n),
        rng.uniform(-np.pi, np.pi, n)])


@pytest.mark.parametrize("seed", range(6))
def test_bev_random_vs_shapely(seed):
    rng = np.random.default_rng(seed)
    a, b = random_bev(rng, 25), random_bev(rng, 30)
    got = bev_iou(a, b)
    want = shapely_bev(a, b)
    assert got.shape == (25, 30) and got.dtype == np.float64
    assert np.abs(got - want).max() < 1e-5, f"seed {seed}: max err {np.abs(got - want).max()}"
    assert (want > 0).sum() > 20, "too few overlapping pairs to test anything"


@pytest.mark.parametrize("seed", range(4))
def test_camera_random_vs_shapely(seed):
    rng = np.random.default_rng(100 + seed)
    a, b = random_camera(rng, 20), random_camera(rng, 25)
    bev, d3 = camera_ious(a, b)
    wbev, wd3 = shapely_camera(a, b)
    assert np.abs(bev - wbev).max() < 1e-5, f"seed {seed}: BEV"
    assert np.abs(d3 - wd3).max() < 1e-5, f"seed {seed}: 3D"
    np.testing.assert_array_equal(bev_iou_camera(a, b), bev)
    np.testing.assert_array_equal(iou_3d(a, b), d3)
    assert (wd3 > 0).sum() > 10


def test_perturbed_near_duplicates():
    """Boxes that are tiny perturbations of each other: near-collinear edges."""
    rng = np.random.default_rng(7)
    a = random_bev(rng, 40)
    b = a + rng.normal(0, 1e-4, a.shape) * np.array([1, 1, 1, 1, 0.01])
    got = bev_iou(a, b)
    want = shapely_bev(a, b)
    assert np.abs(got - want).max() < 1e-5


CASES = {
    # name: (box a, box b, expected IoU)
    "identical": ([0, 0, 4, 2, 0.3], [0, 0, 4, 2, 0.3], 1.0),
    "identical_far": ([1234.5, -987.25, 4.6, 1.9, 1.1], [1234.5, -987.25, 4.6, 1.9, 1.1], 1.0),
    "flipped_180": ([0, 0, 4, 2, 0.0], [0, 0, 4, 2, np.pi], 1.0),
    "rotated_90_square": ([0, 0, 2, 2, 0.0], [0, 0, 2, 2, np.pi / 2], 1.0),
    "nested": ([0, 0, 4, 4, 0.2], [0.3, -0.2, 1, 1, 1.0], 1.0 / 16),
    "touching_edge": ([0, 0, 2, 2, 0.0], [2, 0, 2, 2, 0.0], 0.0),
    "touching_corner": ([0, 0, 2, 2, 0.0], [2, 2, 2, 2, 0.0], 0.0),
    "touching_rotated": ([0, 0, 2, 2, np.pi / 4], [2 * math.sqrt(2), 0, 2, 2, np.pi / 4], 0.0),
    "half_overlap": ([0, 0, 2, 2, 0.0], [1, 0, 2, 2, 0.0], 1.0 / 3),
    "apart": ([0, 0, 2, 2, 0.0], [10, 0, 2, 2, 0.0], 0.0),
    "cross": ([0, 0, 4, 1, 0.0], [0, 0, 4, 1, np.pi / 2], 1.0 / 7),
    "angle_2pi": ([0, 0, 4, 2, 2 * np.pi], [0.5, 0.1, 4, 2, 0.0], None),
    "angle_neg": ([0, 0, 4, 2, -np.pi / 2], [0, 0, 2, 4, 0.0], 1.0),
    "degenerate_zero_width": ([0, 0, 4, 0.0, 0.0], [0, 0, 4, 2, 0.0], 0.0),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_hand_cases(name):
    a, b, expected = CASES[name]
    got = bev_iou([a], [b])[0, 0]
    got_t = bev_iou([b], [a])[0, 0]
    want = shapely_bev([a], [b])[0, 0] if expected is None else expected
    assert abs(got - want) < 1e-9, f"{name}: {got} vs {want}"
    assert abs(got_t - want) < 1e-9, f"{name} (swapped): {got_t} vs {want}"


def test_3d_vertical_extent_is_y_minus_h_to_y():
    # same footprint; a spans y in [0, 2], b in [1, 3] -> overlap 1 of union 3
    a = [[0, 2.0, 10, 4, 2.0, 2, 0.1]]
    b = [[0, 3.0, 10, 4, 2.0, 2, 0.1]]
    assert abs(iou_3d(a, b)[0, 0] - 1 / 3) < 1e-12
    assert abs(bev_iou_camera(a, b)[0, 0] - 1.0) < 1e-12
    c = [[0, 5.0, 10, 4, 2.0, 2, 0.1]]  # [3, 5]: touches nothing of a
    assert iou_3d(a, c)[0, 0] == 0.0


def test_camera_ry_sign_matches_kitti():
    """A long box rotated by ry, against the same box shifted along KITTI's heading
    (cos ry, -sin ry) in x-z: the overlap only survives if the sign is right."""
    ry = 0.6
    a = np.array([[0, 1.5, 20, 6, 1.5, 1, ry]])
    d = np.array([math.cos(ry), 0, -math.sin(ry)]) * 2.0
    b = a.copy()
    b[0, :3] += d
    assert abs(bev_iou_camera(a, b)[0, 0] - 4 / 8) < 1e-9


def test_empty_and_dtypes():
    assert bev_iou(np.zeros((0, 5)), np.zeros((3, 5))).shape == (0, 3)
    assert bev_iou([], []).shape == (0, 0)
    assert iou_3d(np.zeros((2, 7), np.float32), []).shape == (2, 0)
    a = np.array([[0, 0, 4, 2, 0.3]], np.float32)
    assert bev_iou(a, a)[0, 0] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        bev_iou(np.zeros((2, 4)), np.zeros((2, 5)))


def test_inputs_not_modified():
    rng = np.random.default_rng(3)
    a = random_camera(rng, 5)
    keep = a.copy()
    camera_ious(a, a)
    np.testing.assert_array_equal(a, keep)


def brute_nms(boxes, scores, thr):
    order = sorted(range(len(scores)), key=lambda i: -scores[i])  # Python sort is stable
    keep = []
    iou = shapely_bev(boxes, boxes)
    for i in order:
        if all(iou[i, k] <= thr for k in keep):
            keep.append(i)
    return keep


@pytest.mark.parametrize("seed", range(4))
def test_nms_vs_brute(seed):
    rng = np.random.default_rng(seed)
    boxes = random_bev(rng, 40, spread=4.0)
    scores = rng.choice([0.1, 0.5, 0.9], 40)  # many ties
    for thr in (0.0, 0.1, 0.5):
        got = nms_bev(boxes, scores, thr).tolist()
        assert got == brute_nms(boxes, scores, thr), f"seed {seed} thr {thr}"


def test_nms_edge_cases():
    assert nms_bev(np.zeros((0, 5)), [], 0.1).tolist() == []
    same = np.array([[0, 0, 4, 2, 0]] * 3, float)
    assert nms_bev(same, [0.5, 0.5, 0.5], 0.1).tolist() == [0]
    assert nms_bev(same, [0.1, 0.9, 0.5], 0.1).tolist() == [1]
    # IoU exactly 1/3 is not above 1/3: both kept
    pair = np.array([[0, 0, 2, 2, 0], [1, 0, 2, 2, 0]], float)
    assert nms_bev(pair, [1, 0.5], 1 / 3 + 1e-12).tolist() == [0, 1]
    assert nms_bev(pair, [1, 0.5], 0.3).tolist() == [0]
