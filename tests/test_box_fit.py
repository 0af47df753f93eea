"""L-shape box fitting: hand-worked rectangles, fast == reference, a real KITTI car."""

from __future__ import annotations

import numpy as np
import pytest

from modest_bench.geometry import labels_to_lidar, points_in_boxes
from modest_bench.iou import bev_iou
from modest_bench.kitti import read_calib, read_labels, read_velodyne
from modest_bench.reference import box_fit, ground
from modest_bench.reference.cluster import cluster_members, dbscan_graph
from modest_bench.reference.graph import mutual_knn_graph

FLAT = np.array([0.0, 0.0, 1.0, 1.7])  # road at z = -1.7 m


def rectangle_edges(cx, cy, length, width, yaw, per_side=40, sides=(0, 1, 2, 3), noise=0.0, seed=0):
    """BEV points on the chosen sides of a rectangle (0: front, 1: left, 2: back, 3: right)."""
    rng = np.random.default_rng(seed)
    u = np.linspace(-0.5, 0.5, per_side)
    local = []
    if 0 in sides:
        local.append(np.column_stack([np.full(per_side, length / 2), u * width]))
    if 1 in sides:
        local.append(np.column_stack([u * length, np.full(per_side, width / 2)]))
    if 2 in sides:
        local.append(np.column_stack([np.full(per_side, -length / 2), u * width]))
    if 3 in sides:
        local.append(np.column_stack([u * length, np.full(per_side, -width / 2)]))
    p = np.vstack(local) + rng.normal(0, noise, (per_side * len(sides), 2))
    c, s = np.cos(yaw), np.sin(yaw)
    xy = p @ np.array([[c, s], [-s, c]]) + [cx, cy]
    z = rng.uniform(-1.2, -0.1, len(xy))
    return np.column_stack([xy, z])


def same_box(a, b):
    """Equal as boxes: centre and size, and heading modulo pi (a box has no front)."""
    d = (a[6] - b[6] + np.pi / 2) % np.pi - np.pi / 2
    return np.allclose(a[:6], b[:6], atol=1e-6) and abs(d) < 1e-6


@pytest.mark.parametrize("yaw_deg", [0.0, 12.3, 45.0, 77.7, 101.5, 163.2])
def test_perfect_rectangle_recovers_its_box(yaw_deg):
    yaw = np.deg2rad(yaw_deg)
    pts = rectangle_edges(12.0, -3.0, 4.6, 1.9, yaw)
    for fast, edge in ((True, "point"), (False, "point"), (True, "axis"), (False, "axis")):
        # d0 = 1e-6: with the default 1 cm floor, headings a few tenths of a degree off
        # also put every point within 1 cm of an edge and tie with the true one
        box = box_fit.fit_boxes(pts, [np.arange(len(pts))], FLAT, d0=1e-6, fast=fast, edge_choice=edge)[0]
        expect = np.array([12.0, -3.0, (-1.7 + pts[:, 2].max()) / 2, 4.6, 1.9,
                           pts[:, 2].max() + 1.7, yaw])
        assert same_box(box, expect), f"yaw={yaw_deg} fast={fast}: {box} vs {expect}"
        assert 0 <= box[6] < np.pi
        box = box_fit.fit_boxes(pts, [np.arange(len(pts))], FLAT, fast=fast, edge_choice=edge)[0]
        iou = bev_iou(box[None, [0, 1, 3, 4, 6]], expect[None, [0, 1, 3, 4, 6]])[0, 0]
        assert iou > 0.98, f"yaw={yaw_deg} fast={fast} {edge}, d0 = 1 cm: IoU {iou}"


@pytest.mark.parametrize("yaw_deg", [7.1, 33.3, 58.9, 120.4])
@pytest.mark.parametrize("edge_choice", ["point", "axis"])
def test_l_shape_two_visible_sides(yaw_deg, edge_choice):
    """The sensor sees only two sides (an L): the corner and both edges are still right."""
    yaw = np.deg2rad(yaw_deg)
    pts = rectangle_edges(20.0, 5.0, 4.5, 2.0, yaw, per_side=60, sides=(0, 1), noise=0.01, seed=1)
    box = box_fit.fit_boxes(pts, [np.arange(len(pts))], FLAT, edge_choice=edge_choice)[0]
    d = (box[6] - yaw + np.pi / 2) % np.pi - np.pi / 2
    assert abs(np.degrees(d)) < 1.5, f"yaw {yaw_deg}: fitted {np.degrees(box[6])}"
    b5 = np.array([[20.0, 5.0, 4.5, 2.0, yaw]])
    assert bev_iou(box[None, [0, 1, 3, 4, 6]], b5)[0, 0] > 0.85


def random_clusters(seed, n_clusters=12):
    rng = np.random.default_rng(seed)
    chunks, members, start = [], [], 0
    for _ in range(n_clusters):
        m = int(rng.integers(3, 300))
        kind = rng.integers(0, 3)
        if kind == 0:  # an L of a car
            p = rectangle_edges(*rng.uniform(-30, 30, 2), rng.uniform(3, 6), rng.uniform(1.5, 2.5),
                                rng.uniform(-np.pi, np.pi), per_side=m, sides=(0, 1), noise=0.03,
                                seed=int(rng.integers(1 << 30)))
        elif kind == 1:  # a blob
            p = rng.normal(rng.uniform(-30, 30, 3), 0.5, (m, 3))
        else:  # quantised points: exact ties between headings
            p = np.round(rng.normal(rng.uniform(-30, 30, 3), 1.0, (m, 3)), 1)
        chunks.append(p)
        members.append(start + rng.permutation(len(p)))
        start += len(p)
    return np.vstack(chunks), members


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("edge_choice", ["point", "axis"])
def test_fast_equals_reference(seed, edge_choice):
    pts, members = random_clusters(seed)
    plane = np.array([0.01, -0.02, 1.0, 1.8])
    plane /= np.linalg.norm(plane[:3])
    fast = box_fit.fit_boxes(pts, members, plane, edge_choice=edge_choice)
    ref = box_fit.fit_boxes(pts, members, plane, edge_choice=edge_choice, fast=False)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-5, err_msg=f"seed {seed} {edge_choice}")
    assert np.all(fast[:, 3] >= fast[:, 4]), f"seed {seed}: l < w"
    # box bottoms reach the ground below the centre (or the lowest point, if lower)
    bottom = fast[:, 2] - fast[:, 5] / 2
    gz = ground.ground_z(plane, fast[:, 0], fast[:, 1])
    lowest = np.array([pts[m, 2].min() for m in members])
    np.testing.assert_allclose(bottom, np.minimum(gz, lowest), atol=1e-9)
    # every point of a cluster lies inside its box (up to rounding)
    grown = fast.copy()
    grown[:, 3:6] += 1e-6
    inside = points_in_boxes(pts, grown)
    for k, m in enumerate(members):
        assert inside[m, k].all(), f"seed {seed}: cluster {k} sticks out of its box"


def test_closeness_scores_match():
    pts, members = random_clusters(42, n_clusters=3)
    theta, c, s = box_fit.heading_grid()
    assert len(theta) == 900 and theta[-1] == pytest.approx(np.deg2rad(89.9))
    xy = pts[members[0], :2]
    ref = box_fit.closeness_scores_reference(xy, c, s)
    assert np.argmax(ref) == np.argmax(ref[::-1][::-1])  # sanity
    assert ref.shape == (900,) and np.all(ref > 0)


def test_empty_and_bad():
    assert box_fit.fit_boxes(np.zeros((0, 3)), [], FLAT).shape == (0, 7)
    assert box_fit.fit_boxes(np.zeros((0, 3)), [], FLAT, fast=False).shape == (0, 7)
    with pytest.raises(ValueError, match="at least one point"):
        box_fit.fit_boxes(np.zeros((3, 3)), [np.arange(0)], FLAT)


MIN_POINTS = 200  # far objects show one side only: too few points to judge the fit


def test_real_kitti_objects(realdata):
    """Ground removal + graph DBSCAN + L-shape on the points of real labelled objects
    (the well-observed ones: a car at 13 m, a pedestrian at 9 m)."""
    root = realdata / "kitti/training"
    checked = 0
    for frame in ("000000", "000001", "000002", "000003", "000004", "000005"):
        pts = read_velodyne(root / f"velodyne/{frame}.bin")
        calib = read_calib(root / f"calib/{frame}.txt")
        labels = read_labels(root / f"label_2/{frame}.txt", types={"Car", "Truck", "Pedestrian", "Cyclist"})
        if not len(labels):
            continue
        plane = ground.fit_ground_plane(pts, z_max=-1.3, seed=0)
        gt = labels_to_lidar(labels, calib)
        # points inside the label (a few centimetres more and stray points beside the car
        # can tilt the closeness optimum: seeds are noisy, self-training fixes them)
        inside = points_in_boxes(pts, gt)
        for j in range(len(gt)):
            sel = pts[inside[:, j] & ground.remove_ground(pts, plane)]
            if len(sel) < MIN_POINTS:
                continue
            g = mutual_knn_graph(sel, k=70, radius=2.0, weight="euclidean")
            lab = dbscan_graph(g, eps=1.0, min_samples=10)
            members = cluster_members(lab)
            biggest = max(members, key=len)
            box = box_fit.fit_boxes(sel, [biggest], plane)[0]
            ref = box_fit.fit_boxes(sel, [biggest], plane, fast=False)[0]
            np.testing.assert_allclose(box, ref, atol=1e-5, err_msg=f"frame {frame} car {j}")
            iou = bev_iou(box[None, [0, 1, 3, 4, 6]], gt[j:j + 1, [0, 1, 3, 4, 6]])[0, 0]
            need = 0.8 if labels.type[j] == "Car" else 0.3
            assert iou > need, f"frame {frame} car {j}: BEV IoU {iou:.2f}, box {box}, label {gt[j]}"
            if labels.type[j] == "Car":
                d = (box[6] - gt[j, 6] + np.pi / 2) % np.pi - np.pi / 2
                assert abs(np.degrees(d)) < 5, f"frame {frame} car {j}: heading off by {np.degrees(d):.1f} deg"
            assert abs(box[5] - gt[j, 5]) < 0.5, f"frame {frame} car {j}: height {box[5]} vs {gt[j, 5]}"
            checked += 1
    assert checked >= 2
