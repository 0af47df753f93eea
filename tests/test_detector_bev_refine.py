"""The bev detector's second stage (NumPy only): ground and inner points against brute
force, the ridge fit against NumPy's least squares, refinement on a hand-made scene."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modest_bench.detectors import bev_refine as br
from modest_bench.detectors.bev_data import size_group
from modest_bench.geometry import points_in_boxes


def _scene(rng, ground=-1.7, box=(12.0, 3.0, -0.95, 4.0, 1.8, 1.5, 0.4)):
    """Flat ground at ``ground`` with 2 cm noise, and a car whose returns fill its box."""
    g = rng.uniform([0, -20], [40, 20], size=(20000, 2))
    gz = ground + rng.normal(0, 0.02, len(g))
    b = np.array(box)
    local = rng.uniform(-0.5, 0.5, size=(800, 3)) * b[3:6]
    c, s = math.cos(b[6]), math.sin(b[6])
    car = np.column_stack([b[0] + local[:, 0] * c - local[:, 1] * s, b[1] + local[:, 0] * s + local[:, 1] * c,
                           b[2] + local[:, 2]])
    return np.vstack([np.column_stack([g, gz]), car]), b


def test_ground_and_inner_points_match_brute_force():
    rng = np.random.default_rng(0)
    pts, box = _scene(rng)
    pf = br.PointFrame(pts)
    g = pf.ground(box)
    assert abs(g - (-1.7)) < 0.05
    z = pf.inner_z(box, g)
    grown = box.copy()
    grown[3:5] += 2 * br.INNER_MARGIN
    grown[5] = 20.0  # no vertical limit: the band is checked below
    inside = points_in_boxes(pts, grown[None])[:, 0]
    band = (pts[:, 2] >= g + br.INNER_BAND[0]) & (pts[:, 2] <= g + br.INNER_BAND[1])
    assert np.array_equal(np.sort(z), np.sort(pts[inside & band, 2]))
    assert z.min() >= g + br.INNER_BAND[0] and len(z) > 600
    # far from any return, the frame's ground plane is extrapolated; an empty scan has none
    assert abs(pf.ground(np.array([90.0, 0.0, 0, 4, 2, 1.5, 0])) - (-1.7)) < 0.05
    assert math.isnan(br.PointFrame(np.zeros((0, 3))).ground(box))


def test_inner_points_reach_the_corners_of_the_grown_footprint():
    # returns just inside the margin at each corner of a square box lie farther from its
    # centre than half its diagonal plus the margin: they must count as inner returns
    rng = np.random.default_rng(1)
    pts, _ = _scene(rng)
    box = np.array([20.0, -5.0, -1.0, 2.0, 2.0, 1.4, 0.3])
    c, s = math.cos(box[6]), math.sin(box[6])
    reach = box[3] / 2 + 0.9 * br.INNER_MARGIN
    corners = np.array([(du * reach, dv * reach) for du in (-1, 1) for dv in (-1, 1)])
    xy = box[:2] + np.column_stack([corners[:, 0] * c - corners[:, 1] * s, corners[:, 0] * s + corners[:, 1] * c])
    far = np.hypot(*(xy - box[:2]).T)
    assert (far > 0.5 * math.hypot(box[3], box[4]) + br.INNER_MARGIN).all()  # the case at stake
    pf = br.PointFrame(np.vstack([pts, np.column_stack([xy, np.full(4, -1.0)])]))
    u, v, z = pf.inner(box, pf.ground(box))
    assert len(u) == 4 and np.allclose(np.sort(np.abs(u)), reach) and np.allclose(np.abs(v), reach)


def test_ground_plane_follows_a_slope_under_the_objects():
    """A 3 % slope with walls and cars on it: the plane is the road's, not the objects'."""
    rng = np.random.default_rng(3)
    xy = rng.uniform([0, -30], [60, 30], size=(30000, 2))
    road = -1.8 + 0.03 * xy[:, 0]
    pts = [np.column_stack([xy, road + rng.normal(0, 0.02, len(xy))])]
    for k in range(15):  # objects up to 3 m tall, covering a good part of the near cells
        c = rng.uniform([5, -25], [40, 25])
        blob = c + rng.uniform(-2, 2, size=(3000, 2))
        pts.append(np.column_stack([blob, -1.8 + 0.03 * blob[:, 0] + rng.uniform(0.3, 3.0, len(blob))]))
    pf = br.PointFrame(np.vstack(pts))
    # the cells' lowest returns sit ~1.5 sigma of the 2 cm noise below the road
    assert abs(pf.plane[0] - (-1.8)) < 0.05 and abs(pf.plane[1] - 0.03) < 0.002 and abs(pf.plane[2]) < 0.002
    for x in (10.0, 55.0, 75.0):  # 75 m: beyond the returns, extrapolated
        assert abs(pf.ground(np.array([x, 0.0, 0, 4, 2, 1.5, 0])) - (-1.8 + 0.03 * x)) < 0.05


def test_fit_matches_least_squares_and_recovers_a_linear_law():
    rng = np.random.default_rng(1)
    x = np.column_stack([np.ones(500), rng.normal(size=(500, len(br.FEATURES) - 1))])
    w = rng.normal(size=(len(br.FEATURES), 2))
    y = x @ w
    coef = np.array(br.fit(x, y)).T
    # the ridge solution, computed independently: augmented least squares
    pen = np.sqrt(np.r_[0.0, np.full(x.shape[1] - 1, br.RIDGE)])
    xa, ya = np.vstack([x, np.diag(pen)]), np.vstack([y, np.zeros((x.shape[1], 2))])
    np.testing.assert_allclose(coef, np.linalg.lstsq(xa, ya, rcond=None)[0], atol=1e-9)
    np.testing.assert_allclose(coef, w, atol=0.02)
    assert br.fit(x[:br.MIN_FIT - 1], y[:br.MIN_FIT - 1]) is None


def test_refine_puts_a_drifted_box_back_on_the_ground():
    rng = np.random.default_rng(2)
    pts, box = _scene(rng)
    pf = br.PointFrame(pts)
    drifted = box.copy()
    drifted[2] += 0.4  # floats 0.4 m up and is 0.5 m too short
    drifted[5] -= 0.5
    ground, f, _ = br.box_features(pf, drifted[None])
    # a law "bottom on the ground, top at the highest return": what fitted seed boxes obey
    coef = [[0.0] * len(br.FEATURES), [0.0] * len(br.FEATURES)]
    coef[1][br.FEATURES.index("points_top")] = 1.0
    out = br.refine(drifted[None], ground, f, coef)[0]
    assert abs((out[2] - out[5] / 2) - (-1.7)) < 0.05
    assert abs((out[2] + out[5] / 2) - (box[2] + box[5] / 2)) < 0.05
    np.testing.assert_array_equal(out[[0, 1, 3, 4, 6]], drifted[[0, 1, 3, 4, 6]])
    np.testing.assert_array_equal(br.refine(drifted[None], ground, f, None)[0], drifted)
    # labels whose bottoms float (fitted seeds at range): the fitted bottom follows them,
    # the ground rule does not
    coef[0][0] = 0.3
    up = br.refine(drifted[None], ground, f, coef, on_ground=False)[0]
    down = br.refine(drifted[None], ground, f, coef)[0]
    assert abs((up[2] - up[5] / 2) - (ground[0] + 0.3)) < 1e-9
    assert abs((down[2] - down[5] / 2) - ground[0]) < 1e-9
    assert abs((up[2] + up[5] / 2) - (down[2] + down[5] / 2)) < 1e-9


def test_extents_measure_the_returns_along_the_box_axes():
    rng = np.random.default_rng(4)
    pts, box = _scene(rng)
    pf = br.PointFrame(pts)
    grown = box.copy()
    grown[3] += 0.25  # 4.25 x 2.0 proposal around a 4.0 x 1.8 car, its heading kept
    grown[4] += 0.2
    ground, _, ext = br.box_features(pf, grown[None])
    # brute force: the car's returns above the ground band, in the car's own frame
    u, v, z = pf.inner(grown, ground[0])
    c, s = math.cos(box[6]), math.sin(box[6])
    keep = pts[:, 2] >= ground[0] + br.INNER_BAND[0]
    d = pts[keep, :2] - box[:2]
    uu, vv = d @ [c, s], d @ [-s, c]
    inside = (np.abs(uu) <= grown[3] / 2 + br.INNER_MARGIN) & (np.abs(vv) <= grown[4] / 2 + br.INNER_MARGIN)
    assert len(u) == inside.sum()
    np.testing.assert_allclose(ext[0, 0], [1.0, 4.25, np.ptp(uu[inside])])
    np.testing.assert_allclose(ext[0, 1], [1.0, 2.0, np.ptp(vv[inside])])
    assert abs(ext[0, 0, 2] - 4.0) < 0.05 and abs(ext[0, 1, 2] - 1.8) < 0.05
    # a law "size = extent of the returns" puts the proposal back to the car's size
    law = [[0.0, 0.0, 1.0]] * 2
    out = br.refine_extents(grown[None], ground, ext, [law])[0]
    assert abs(out[3] - 4.0) < 0.05 and abs(out[4] - 1.8) < 0.05
    np.testing.assert_array_equal(out[[0, 1, 2, 5, 6]], grown[[0, 1, 2, 5, 6]])
    np.testing.assert_array_equal(br.refine_extents(grown[None], ground, ext, None)[0], grown)
    # a box of the small group keeps its size where only the large group has a fit
    np.testing.assert_array_equal(br.refine_extents(grown[None], ground, ext, [law, None], [1])[0], grown)
    # a law that halves the box: the floor keeps it as long and wide as its returns reach
    half = [[0.0, 0.0, 0.5]] * 2
    floored = br.refine_extents(grown[None], ground, ext, [half])[0]
    np.testing.assert_allclose(floored[3:5], [np.ptp(uu[inside]), np.ptp(vv[inside])])
    np.testing.assert_allclose(br.refine_extents(grown[None], ground, ext, [half], floor=False)[0, 3:5],
                               0.5 * floored[3:5])
    # a box with fewer than two returns is not shrunk below its proposal
    lone = grown.copy()
    lone[0] += 15.0  # bare road: only ground returns, below the inner band
    g2, _, e2 = br.box_features(pf, lone[None])
    assert np.isfinite(g2[0]) and len(pf.inner(lone, g2[0])[0]) < 2
    np.testing.assert_allclose(br.refine_extents(lone[None], g2, e2, [half])[0, 3:5], lone[3:5])


def test_extent_fits_are_per_footprint_group():
    """Large and small footprints follow different laws; each group's fit recovers its own
    (a pooled fit would give the cyclists the cars' intercept), and a group with too few
    samples gets no fit."""
    rng = np.random.default_rng(7)
    n = 200
    boxes = np.zeros((2 * n, 7))
    boxes[:n, 3:5] = np.column_stack([4.0 + rng.normal(0, 0.3, n), 1.8 + rng.normal(0, 0.1, n)])
    boxes[n:, 3:5] = np.column_stack([1.7 + rng.normal(0, 0.1, n), 0.6 + rng.normal(0, 0.05, n)])
    groups = size_group(boxes, 1.5)
    np.testing.assert_array_equal(groups, np.r_[np.zeros(n), np.ones(n)])
    pred, extent = boxes[:, 3:5], boxes[:, 3:5] - rng.uniform(0, 0.8, (2 * n, 2))
    feats = np.stack([np.stack([np.ones(2 * n), pred[:, a], extent[:, a]], 1) for a in (0, 1)], 1)
    # large: size = 0.5 + 0.9 extent; small: size = 0.4 + 0.6 pred
    law = {0: (0.5, 0.0, 0.9), 1: (0.4, 0.6, 0.0)}
    sizes = np.stack([np.einsum("kf,kf->k", feats[:, a], np.array([law[g] for g in groups])) for a in (0, 1)], 1)
    coef = br.fit_extents(feats, sizes, groups)
    out = br.refine_extents(boxes, np.zeros(2 * n), feats, coef, groups, floor=False)
    err = np.abs(out[:, 3:5] - sizes)
    # with the floor (the default) the same sizes, none below its extent feature
    floored = br.refine_extents(boxes, np.zeros(2 * n), feats, coef, groups)[:, 3:5]
    np.testing.assert_allclose(floored, np.maximum(out[:, 3:5], extent))
    assert err.mean() < 0.02 and err.max() < 0.08, (err.mean(), err.max())
    # one pooled fit for both groups misses the small ones by far more
    pooled = br.fit_extents(feats, sizes, np.zeros(2 * n, np.int64))
    assert pooled[1] is None
    err_pooled = np.abs(br.refine_extents(boxes, np.zeros(2 * n), feats, pooled, floor=False)[:, 3:5] - sizes)
    assert err_pooled[n:].mean() > 3 * err[n:].mean() + 0.02, (err_pooled[n:].mean(), err[n:].mean())
    few = br.fit_extents(feats[: n + 5], sizes[: n + 5], groups[: n + 5])
    assert few[0] is not None and few[1] is None


def test_local_ground_ignores_a_kerb_and_a_slope():
    """A road on a 3 % slope with a sidewalk 14 cm up beside the box: the ground under the
    box is the road's (a low percentile of the cells, each against the plane at the cell)."""
    rng = np.random.default_rng(5)
    xy = rng.uniform([0, -20], [60, 20], size=(60000, 2))
    z = -1.8 + 0.03 * xy[:, 0] + np.where(xy[:, 1] > 3.5, 0.14, 0.0) + rng.normal(0, 0.01, len(xy))
    pf = br.PointFrame(np.column_stack([xy, z]))
    for x in (12.0, 30.0):
        g = pf.ground(np.array([x, 1.5, 0, 4.5, 1.9, 1.6, 0.0]))
        assert abs(g - (-1.8 + 0.03 * x)) < 0.03, (x, g)


def test_match_is_nearest_first_one_to_one():
    p = np.zeros((3, 7))
    q = np.zeros((2, 7))
    p[:, 0] = [0.0, 0.3, 5.0]
    q[:, 0] = [0.25, 0.9]
    m = br.match(p, q)
    # brute force: 0.3->0.25 is the nearest pair; 0.0 then takes 0.9 (0.9 m); 5.0 is too far
    assert m.tolist() == [1, 0, -1]
    assert br.match(p, q[:0]).tolist() == [-1, -1, -1]


def test_contain_moves_a_drifted_box_back_over_its_returns():
    # a car seen from its side: returns on its near side face and its roof only, as a LiDAR
    # sees it; the box keeps its size and heading but sits 0.12 m too far across its width
    rng = np.random.default_rng(7)
    pts, car = _scene(rng, box=(8.0, 6.0, -0.95, 4.0, 1.8, 1.5, 0.05))
    pts = pts[pts[:, 2] < -1.6]  # the ground only
    c, s = math.cos(car[6]), math.sin(car[6])
    u = rng.uniform(-2.0, 2.0, 400)
    side = np.column_stack([u, np.full(400, -0.9), rng.uniform(-1.6, -0.3, 400)])  # the face towards y < 6
    roof = np.column_stack([rng.uniform(-1.0, 1.0, 200), rng.uniform(-0.9, 0.9, 200), np.full(200, -0.25)])
    local = np.vstack([side, roof])
    xy = car[:2] + np.column_stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c])
    pts = np.vstack([pts, np.column_stack([xy, local[:, 2]])])
    pf = br.PointFrame(pts)
    away = np.array([-s, c])  # the box's width axis, pointing away from the sensor at y = 0
    drifted = car.copy()
    drifted[:2] += 0.12 * away
    g = np.array([pf.ground(drifted)])
    out = br.contain(pf, drifted[None], g)[0]
    # the least move that holds the returns: the near face back at the side's returns (the
    # roof's ends lie inside the box either way, so the length axis does not move)
    np.testing.assert_array_equal(out[2:], drifted[2:])
    lu, lv, _ = pf.inner(drifted, g[0])
    expect = drifted[:2] + (lv.min() + drifted[4] / 2) * away
    np.testing.assert_allclose(out[:2], expect, atol=1e-9)
    assert abs(np.dot(out[:2] - car[:2], away)) < 0.01
    # brute force: every inner return of the drifted box lies inside the moved one
    world = drifted[:2] + np.column_stack([lu * c - lv * s, lu * s + lv * c])
    inside = points_in_boxes(np.column_stack([world, np.full(len(world), out[2])]), out[None])[:, 0]
    assert inside.all()
    # a box that holds its returns already, and one the returns spread wider than (no floor),
    # are not moved; nor is a box without ground
    np.testing.assert_allclose(br.contain(pf, car[None], g)[0], car, atol=1e-12)  # its side face lies on it
    narrow = drifted.copy()
    narrow[4] = 1.0
    moved = br.contain(pf, narrow[None], g)[0]
    np.testing.assert_allclose(np.dot(moved[:2] - narrow[:2], away), 0.0, atol=1e-12)
    np.testing.assert_array_equal(br.contain(pf, drifted[None], np.array([np.nan]))[0], drifted)


def test_recentre_moves_a_small_box_onto_the_person_it_sees():
    # a person 10 m ahead and 2 m left, seen from the sensor: returns on the near half of a
    # 0.3 m cylinder from the knees up; the proposal sits 0.3 m off, beside them
    rng = np.random.default_rng(3)
    pts, _ = _scene(rng)
    pts = pts[pts[:, 2] < -1.6]  # the ground only
    axis = np.array([10.0, 2.0])
    ray = axis / np.hypot(*axis)
    facing = math.atan2(-ray[1], -ray[0])
    ang = facing + rng.uniform(-np.pi / 2, np.pi / 2, 300)
    body = np.column_stack([axis[0] + 0.3 * np.cos(ang), axis[1] + 0.3 * np.sin(ang), rng.uniform(-1.3, 0.0, 300)])
    pf = br.PointFrame(np.vstack([pts, body]))
    prop = np.array([10.25, 2.2, -0.85, 0.6, 0.6, 1.7, 0.3])
    car = np.array([20.0, -3.0, -0.95, 4.0, 1.8, 1.5, 0.0])
    boxes = np.array([prop, car, [30.0, 8.0, -0.85, 0.6, 0.6, 1.7, 0.0]])  # the last: nothing there
    g = np.array([pf.ground(b) for b in boxes])
    out = br.recentre(pf, boxes, g, small=np.array([True, False, True]))
    # hand-worked: the centroid of the body's returns (every one within reach after the first
    # step; the ground's lie under the band), then RECENTRE_BACK along the ray
    centroid = body[:, :2].mean(0)
    expect = centroid + br.RECENTRE_BACK * centroid / np.hypot(*centroid)
    np.testing.assert_allclose(out[0, :2], expect, atol=1e-9)
    np.testing.assert_array_equal(out[0, 2:], prop[2:])
    assert np.hypot(*(out[0, :2] - axis)) < 0.12 < np.hypot(*(prop[:2] - axis))
    # the centroid of a half ring of radius r lies 2 r / pi in front of its axis
    assert np.dot(axis - centroid, ray) == pytest.approx(2 * 0.3 / np.pi, abs=0.02)
    np.testing.assert_array_equal(out[1:], boxes[1:])  # not small; no returns within reach
    np.testing.assert_array_equal(br.recentre(pf, boxes, np.full(3, np.nan), np.ones(3, bool)), boxes)
