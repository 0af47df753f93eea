"""PP score: fast path == cKDTree reference, hand-worked values, the synthetic world's
physics (movers low, persistent things high), the cache and its manifest, bad input.

``build_world`` writes a small converted dataset by hand with the foundation writers
(other test modules import it): a straight road, off the world origin and turned, with
walls, ground and one car parked in every traversal, plus in each sequence a car that
drives by only then. Sequence s0 is the origin; s1..s4 are its traversals.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from modest_bench.dataset import Dataset, Traversal
from modest_bench.errors import ConfigError, DataError
from modest_bench.geometry import labels_to_lidar, lidar_to_labels, points_in_boxes
from modest_bench.io_utils import write_json, write_jsonl
from modest_bench.kitti import Calib, write_calib, write_labels, write_pose, write_velodyne
from modest_bench.reference import pp_score as pp
from modest_bench.reference.aggregate import (RadiusIndex, Scan, ScanCache, _world_bounds, aggregate_traversal,
                                              query_order)

ROAD_YAW = math.radians(30.0)
ROAD_ORIGIN = np.array([1200.0, 640.0])
PARKED = np.array([14.0, -4.0, 0.85, 4.6, 1.9, 1.7, 0.0])  # road frame, centre, l w h yaw
WINDOW = 20.0


def _road_to_world(xy):
    c, s = math.cos(ROAD_YAW), math.sin(ROAD_YAW)
    xy = np.asarray(xy, float)
    return ROAD_ORIGIN + np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def _box_surface(box, step, rng):
    """Points on the sides and top of a road-frame box (x y z l w h yaw)."""
    x, y, z, l, w, h, yaw = box
    pts = []
    for u in np.arange(-l / 2, l / 2 + 1e-9, step):
        for v in np.arange(-h / 2, h / 2 + 1e-9, step):
            pts += [(u, -w / 2, v), (u, w / 2, v)]
        for v in np.arange(-w / 2, w / 2 + 1e-9, step):
            pts.append((u, v, h / 2))
    for u in np.arange(-w / 2, w / 2 + 1e-9, step):
        for v in np.arange(-h / 2, h / 2 + 1e-9, step):
            pts += [(-l / 2, u, v), (l / 2, u, v)]
    p = np.array(pts) + rng.normal(0, 0.01, (len(pts), 3))
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1], z + p[:, 2]])


def _static_scene(rng):
    """Road-frame static points (N, 3): ground, two walls, the parked car."""
    gx, gy = np.meshgrid(np.arange(-10, 60, 0.25), np.arange(-8, 8, 0.25))
    ground = np.column_stack([gx.ravel(), gy.ravel(), rng.normal(0, 0.01, gx.size)])
    wx, wz = np.meshgrid(np.arange(-10, 60, 0.25), np.arange(0, 4, 0.25))
    walls = [np.column_stack([wx.ravel(), np.full(wx.size, side), wz.ravel()]) for side in (-8.0, 8.0)]
    return np.concatenate([ground, *walls, _box_surface(PARKED, 0.2, rng)])


def calib_for_world() -> Calib:
    perm = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)
    tr = np.column_stack([perm, [0.0, -0.1, -0.3]])
    k = np.array([[700.0, 0, 640, 0], [0, 700.0, 360, 0], [0, 0, 1, 0]])
    return Calib(k, k, k, k, np.eye(3), tr, np.eye(4)[:3])


def build_world(root, seed: int = 0, n_traversals: int = 4, n_origin: int = 6) -> Path:
    """Write a converted dataset; returns its root. GT of each origin frame (label_full):
    the passing car of s0 (Car) and the parked car (Car); meta.json records which
    objects persist (``persistent``)."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    static = _static_scene(rng)
    calib = calib_for_world()
    frames, split_train, next_id = [], [], 0
    seq_frames: dict = {}
    origin_gt: dict = {}
    for si in range(n_traversals + 1):
        seq = f"s{si}"
        lateral = [0.0, 0.6, -0.5, 1.0, -0.9, 0.3, -0.2][si % 7]
        positions = np.arange(0.0, 42.0, 2.0) + (0.0 if si == 0 else rng.uniform(-0.6, 0.6))
        if si == 0:
            positions = np.arange(0.0, 2.0 * (n_origin + 1), 2.0)
        for k, x in enumerate(positions):
            fid = f"{next_id:06d}"
            next_id += 1
            yaw = ROAD_YAW + rng.normal(0, 0.01)
            pose = np.eye(4)
            pose[:2, 3] = _road_to_world([x, lateral])
            pose[2, 3] = 1.8
            c, s = math.cos(yaw), math.sin(yaw)
            pose[:2, :2] = [[c, -s], [s, c]]
            # this sequence's passing car (only here, only now); the origin's in its own lane
            mover = np.array([x + 12.0 - 1.5 * k, 2.5 if si == 0 else -2.5, 0.85, 4.4, 1.8, 1.6, math.pi])
            road = np.concatenate([static, _box_surface(mover, 0.15, rng)])
            near = np.hypot(road[:, 0] - x, road[:, 1] - lateral) < 30.0
            keep = near & (rng.random(len(road)) < 0.35)
            world = np.column_stack([_road_to_world(road[keep, :2]), road[keep, 2]])
            local = (world - pose[:3, 3]) @ pose[:3, :3]
            pts = np.column_stack([local, rng.uniform(0, 1, len(local))]).astype(np.float32)
            d = root / "training"
            write_velodyne(d / "velodyne" / f"{fid}.bin", pts)
            write_pose(d / "pose" / f"{fid}.txt", pose)
            write_calib(d / "calib" / f"{fid}.txt", calib)
            frames.append({"id": fid, "sequence": seq, "timestamp": float(si * 1000 + k), "tokens": {},
                           "xy": [float(pose[0, 3]), float(pose[1, 3])], "yaw": yaw, "split": "train",
                           "image_size": [1280, 720], "keyframe": True})
            seq_frames.setdefault(seq, []).append((fid, x))
            if si == 0:
                split_train.append(fid)
                # GT boxes in this scan's LiDAR frame
                boxes = []
                for b in (mover, PARKED):
                    centre = np.array([*_road_to_world(b[:2]), b[2]])
                    lc = (centre - pose[:3, 3]) @ pose[:3, :3]
                    boxes.append([*lc, b[3], b[4], b[5], b[6] + ROAD_YAW - yaw])
                labels = lidar_to_labels(np.array(boxes), calib, type=["Car", "Car"])
                write_labels(d / "label_full" / f"{fid}.txt", labels)
                write_labels(d / "label_2" / f"{fid}.txt", labels)
                origin_gt[fid] = {"moving": [0], "persistent": [1]}
    trav_rows = []
    for fid, x0 in seq_frames["s0"][:-1]:  # the last origin frame gets no traversals
        travs = []
        for si in range(1, n_traversals + 1):
            chosen = [f for f, x in seq_frames[f"s{si}"] if x0 - 1.0 <= x <= x0 + WINDOW]
            travs.append({"sequence": f"s{si}", "frames": chosen})
        trav_rows.append({"frame": fid, "traversals": travs})
    write_jsonl(root / "frames.jsonl", frames)
    write_jsonl(root / "traversals.jsonl", trav_rows)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    (root / "ImageSets" / "train.txt").write_text("".join(f + "\n" for f in split_train))
    (root / "ImageSets" / "test.txt").write_text("")
    write_json(root / "meta.json", {"source": "handmade", "window": [0.0, WINDOW], "persistent": origin_gt})
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return build_world(tmp_path_factory.mktemp("ppworld") / "data")


def copy_world(world, dest) -> Path:
    shutil.copytree(world, dest, ignore=shutil.ignore_patterns("pp_score"))
    return Path(dest)


# ----------------------------------------------------------------------------- kernels
def _clouds_cases():
    rng = np.random.default_rng(7)
    cases = {}
    q = rng.uniform(-3, 3, (800, 3))
    cases["uniform"] = (q, [rng.uniform(-3, 3, (n, 3)) for n in (2000, 500, 3000)])
    # points exactly at distance r along the axes of a query (0.3 * 0.3 == r * r exactly)
    q0 = np.array([[0.0, 0.0, 0.0], [10.0, 10.0, 10.0]])
    on = np.array([[0.3, 0, 0], [-0.3, 0, 0], [0, 0.3, 0], [0, -0.3, 0], [0, 0, 0.3], [0, 0, -0.3],
                   [0.30000000000000004, 0, 0], [0.29999999999999993, 0, 0], [0, 0, 0]])
    cases["exactly_at_r"] = (q0, [on, on[:3], on + 10.0])
    cases["empty_traversal"] = (q, [rng.uniform(-3, 3, (1000, 3)), np.zeros((0, 3))])
    cases["single_point"] = (np.array([[0.1, 0.0, 0.0]]), [np.array([[0.0, 0.0, 0.0]]), np.array([[0.5, 0, 0]])])
    # a LiDAR-like cloud: dense ground far from the origin (world coordinates), duplicates
    g = np.column_stack([rng.uniform(0, 40, 4000), rng.uniform(-5, 5, 4000), rng.normal(0, 0.02, 4000)])
    g += [1500.0, -2300.0, 12.0]
    cases["world_coords_duplicates"] = (np.concatenate([g[:300], g[:50]]), [g, np.concatenate([g[::3], g[::3]])])
    cases["queries_outside"] = (rng.uniform(-1e6, 1e6, (50, 3)), [rng.uniform(-1, 1, (100, 3))] * 2)
    # points a hair inside and outside r of queries in world coordinates: the float32
    # pass cannot tell them apart, the float64 re-check must
    qs = rng.uniform(-20, 20, (40, 3)) + [2417.3, -1830.9, 31.2]
    dirs = rng.normal(size=(40, 60, 3))
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    rel = np.array([-1e-5, -1e-7, -1e-9, -1e-12, 0.0, 1e-12, 1e-9, 1e-7, 1e-5])
    shell = qs[:, None] + dirs * (0.3 * (1 + rng.choice(rel, (40, 60))))[..., None]
    cases["hair_from_r"] = (qs, [shell.reshape(-1, 3), shell[:, ::2].reshape(-1, 3)])
    # a pole: every point in one column, over 30 m of layers
    pole = np.column_stack([rng.uniform(0, 0.1, 3000), rng.uniform(0, 0.1, 3000), rng.uniform(0, 30, 3000)])
    cases["one_tall_column"] = (pole[::10] + rng.normal(0, 0.05, (300, 3)), [pole, pole[::7]])
    # queries in blocks (many in one column, close in z: they go through the points
    # together), each with points a hair either side of r in world coordinates
    qb = np.repeat(rng.uniform(-1, 1, (6, 3)) + [817.2, -403.6, 7.3], 9, axis=0)
    qb += rng.uniform(-0.07, 0.07, qb.shape) * [1, 1, 3]
    dirs = rng.normal(size=(len(qb), 30, 3))
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    shell = qb[:, None] + dirs * (0.3 * (1 + rng.choice(rel, (len(qb), 30))))[..., None]
    cases["query_blocks_hair_from_r"] = (qb, [shell.reshape(-1, 3), shell[::3].reshape(-1, 3)])
    # a column with a few points kilometres apart in z: too sparse for a layer table
    far = np.array([[0.01, 0.02, 0.0], [0.02, 0.01, 0.1], [0.0, 0.0, 900.0], [0.05, 0.05, 1800.0]])
    cases["column_without_layer_table"] = (far + [0.1, 0.0, 0.05], [far, far[1:]])
    # more points in reach than one packed int32 counter run holds (32767)
    blob = rng.uniform(0, 0.1, (70000, 3))
    cases["dense_blob"] = (rng.uniform(-0.1, 0.2, (100, 3)), [blob, blob[:30000]])
    return cases


@pytest.mark.parametrize("name", list(_clouds_cases()))
def test_fast_counts_equal_ckdtree(name):
    q, clouds = _clouds_cases()[name]
    ref = pp.radius_counts_reference(q, clouds, 0.3)
    fast = pp.radius_counts(q, clouds, 0.3)
    np.testing.assert_array_equal(fast, ref, err_msg=name)
    np.testing.assert_allclose(pp.pp_score_from_counts(fast), pp.pp_score_reference(ref), atol=1e-6,
                               rtol=0, err_msg=name)


def test_sparse_columns_when_the_box_is_huge():
    # clusters kilometres apart: too many columns for a dense table, the occupied ones
    # are looked up instead; counts must not change
    rng = np.random.default_rng(5)
    centres = np.array([[0.0, 0.0, 0.0], [3000.0, 0.0, 1.0], [0.0, 4000.0, -2.0], [3000.0, 4000.0, 0.0]])
    pts = np.concatenate([c + rng.uniform(-1.5, 1.5, (1500, 3)) for c in centres])
    q = np.concatenate([c + rng.uniform(-1.8, 1.8, (200, 3)) for c in centres])
    index = RadiusIndex(pts, 0.3)
    assert index._col_keys.size > 0  # the sparse path is the one under test
    np.testing.assert_array_equal(index.count(q), pp.radius_counts_reference(q, [pts], 0.3)[:, 0])


def test_points_exactly_at_r_count():
    q0 = np.zeros((1, 3))
    on = np.array([[0.3, 0, 0], [0, -0.3, 0], [0, 0, 0.3], [0.30000000000000004, 0, 0]])
    assert pp.radius_counts(q0, [on, on], 0.3).tolist() == [[3, 3]]


def test_group_mask_counts_only_those_scans():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-2, 2, (3000, 3))
    groups = rng.integers(0, 5, len(pts))
    q = rng.uniform(-2, 2, (400, 3))
    index = RadiusIndex(pts, 0.3, groups)
    # masks in a row patch one working copy: go back and forth between them
    for mask in ([1, 0, 1, 0, 0], [0, 0, 0, 0, 1], [1, 1, 1, 1, 1], [0, 1, 1, 1, 1], [1, 0, 1, 0, 0], [0, 0, 0, 0, 1]):
        m = np.array(mask, bool)
        want = pp.radius_counts_reference(q, [pts[m[groups]]], 0.3)[:, 0]
        np.testing.assert_array_equal(index.count(q, m), want, err_msg=str(mask))
        # the visiting order is only for speed: the shared order or any other gives the same
        np.testing.assert_array_equal(index.count(q, m, query_order(q, 0.3)), want)
        np.testing.assert_array_equal(index.count(q, m, rng.permutation(len(q))), want)


def _random_scans(rng, n_scans=4, n=3000):
    """Scans (float32, LiDAR frame) with turned, far-off poses, as read from disk."""
    scans = []
    for k in range(n_scans):
        yaw = rng.uniform(-math.pi, math.pi)
        pose = np.eye(4)
        pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        pose[:3, 3] = [1834.5 + k * 0.7, -977.25 + k * 0.3, 12.0]
        pts = np.column_stack([rng.uniform(-4, 4, (n, 3)), rng.uniform(0, 1, n)]).astype(np.float32)
        scans.append(Scan(pts, pose, *_world_bounds(pts[:, :3].min(0), pts[:, :3].max(0), pose)))
    return scans


def test_index_from_scans_counts_their_world_points():
    # from_scans transforms the float32 scans while sorting them in: the points must be
    # bit for bit those of Scan.world(), so queries a rounding from r agree with cKDTree
    rng = np.random.default_rng(21)
    scans = _random_scans(rng)
    world = [s.world() for s in scans]
    q = np.concatenate([w[rng.choice(len(w), 200)] for w in world])
    q = q + np.array([[0.3, 0, 0], [0, -0.3, 0], [0, 0, 0.3], [0.1, 0.2, 0.2]])[rng.integers(0, 4, len(q))]
    want = pp.radius_counts_reference(q, [np.concatenate(world)], 0.3)[:, 0]
    np.testing.assert_array_equal(RadiusIndex.from_scans(scans, 0.3).count(q), want)
    np.testing.assert_array_equal(RadiusIndex.from_clouds(world, 0.3).count(q), want)
    mask = np.array([True, False, True, True])
    want_masked = pp.radius_counts_reference(q, [np.concatenate([w for w, m in zip(world, mask) if m])], 0.3)
    np.testing.assert_array_equal(RadiusIndex.from_scans(scans, 0.3).count(q, mask), want_masked[:, 0])


def test_index_near_its_queries_keeps_their_counts_and_refuses_others():
    rng = np.random.default_rng(22)
    scans = _random_scans(rng)
    world = np.concatenate([s.world() for s in scans])
    near = [world[rng.choice(len(world), 300)] + rng.normal(0, 0.1, (300, 3)) for _ in range(2)]
    full = RadiusIndex.from_scans(scans, 0.3)
    kept = RadiusIndex.from_scans(scans, 0.3, near=near)
    assert kept.n < full.n  # points out of every query's reach are left out
    for q in near:
        np.testing.assert_array_equal(kept.count(q), full.count(q))
        np.testing.assert_array_equal(kept.count(q), pp.radius_counts_reference(q, [world], 0.3)[:, 0])
    far_query = np.array([[world[:, 0].max() - 0.01, world[:, 1].min() + 0.01, 12.0]])
    if kept._has_query is not None:
        with pytest.raises(ValueError, match="no column of the queries"):
            kept.count(np.concatenate([near[0], far_query]))


def test_released_index_buffers_serve_the_next_index_only():
    # indexes reuse the buffers of released ones: a live index must never share them
    rng = np.random.default_rng(23)
    clouds = [rng.uniform(-2, 2, (20000, 3)) for _ in range(3)]
    q = rng.uniform(-2, 2, (500, 3))
    want = [pp.radius_counts_reference(q, [c], 0.3)[:, 0] for c in clouds]
    a = RadiusIndex(clouds[0], 0.3)
    b = RadiusIndex(clouds[1], 0.3)
    np.testing.assert_array_equal(a.count(q), want[0])
    del a  # its buffer goes back to the arena
    c = RadiusIndex(clouds[2], 0.3)  # and may be this one's
    np.testing.assert_array_equal(b.count(q), want[1])
    np.testing.assert_array_equal(c.count(q), want[2])


def test_traversals_sharing_a_sequence_and_scans(world):
    ds = Dataset(world)
    f = ds.split("train")[0]
    travs = list(ds.traversals[f])
    travs[1] = Traversal("s1", travs[0].frames[:3] + travs[1].frames)  # shares 3 scans with t0
    got = pp.pp_scores_chunk_fast(ds, [(f, travs)], 0.3, ScanCache())[f]
    np.testing.assert_allclose(got, pp.pp_score_frame_reference(ds, f, travs, 0.3), atol=1e-6)


def test_hand_worked_scores():
    counts = np.array([[4, 4, 4, 4],   # seen equally in every traversal -> 1
                       [9, 0, 0, 0],   # in one traversal only -> 0
                       [0, 0, 0, 0],   # in none -> 0
                       [1, 1, 0, 0]])  # two of four equally -> log 2 / log 4 = 0.5
    want = [1.0, 0.0, 0.0, 0.5]
    np.testing.assert_allclose(pp.pp_score_reference(counts), want, atol=1e-12)
    np.testing.assert_allclose(pp.pp_score_from_counts(counts), want, atol=1e-12)
    # P = (3/4, 1/4): H = -(.75 log .75 + .25 log .25), over log 2
    h = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25)) / math.log(2)
    np.testing.assert_allclose(pp.pp_score_from_counts([[3, 1]]), [h], atol=1e-12)
    with pytest.raises(ValueError, match="T >= 2"):
        pp.pp_score_from_counts([[3]])


def test_random_counts_entropy_agrees():
    rng = np.random.default_rng(11)
    counts = rng.integers(0, 4, (5000, 5)) * rng.integers(0, 2, (5000, 1))
    a, b = pp.pp_score_reference(counts), pp.pp_score_from_counts(counts)
    np.testing.assert_allclose(a, b, atol=1e-9)
    assert a.min() >= 0 and a.max() <= 1


def test_bad_radius_is_rejected(world):
    with pytest.raises(ConfigError, match="'radius' parameter of compute_pp_scores"):
        pp.compute_pp_scores(world, radius=-1.0)
    with pytest.raises(ValueError):
        RadiusIndex(np.zeros((3, 3)), 0.0)


# ----------------------------------------------------------------------------- dataset
def test_aggregation_matches_hand_transform(world):
    ds = Dataset(world)
    origin = ds.split("train")[0]
    trav = ds.traversals[origin][0]
    cloud = aggregate_traversal(ds, origin, trav)
    po = ds.pose(origin)
    parts = []
    for fid in trav.frames:
        p = ds.points(fid)[:, :3].astype(np.float64)
        w = np.column_stack([p, np.ones(len(p))]) @ ds.pose(fid).T
        parts.append((w @ np.linalg.inv(po).T)[:, :3])
    np.testing.assert_allclose(cloud, np.concatenate(parts), atol=1e-9)


def test_fast_equals_reference_on_dataset(world, tmp_path):
    a = copy_world(world, tmp_path / "a")
    pp.compute_pp_scores(a, workers=1, fast=False, progress=False)
    ref = {f: pp.load_pp_score(a, f) for f in Dataset(a).traversals}
    for chunk in (1, 2, 8):
        pp.compute_pp_scores(a, workers=1, fast=True, chunk=chunk, overwrite=True, progress=False)
        for f, want in ref.items():
            got = pp.load_pp_score(a, f)
            np.testing.assert_allclose(got, want, atol=1e-6, rtol=0, err_msg=f"frame {f} chunk {chunk}")


def test_fast_counts_equal_reference_counts_on_dataset(world):
    ds = Dataset(world)
    origin = ds.split("train")[1]
    travs = ds.traversals[origin]
    xyz = ds.points(origin)[:, :3].astype(np.float64)
    clouds = [aggregate_traversal(ds, origin, t) for t in travs]
    ref = pp.radius_counts_reference(xyz, clouds, 0.3)
    w = xyz @ ds.pose(origin)[:3, :3].T + ds.pose(origin)[:3, 3]
    world_clouds = []
    for t in travs:
        world_clouds.append(np.concatenate([ds.points(f)[:, :3].astype(np.float64) @ ds.pose(f)[:3, :3].T
                                            + ds.pose(f)[:3, 3] for f in t.frames]))
    np.testing.assert_array_equal(pp.radius_counts(w, world_clouds, 0.3), ref)


def _gt_scores(data):
    """(mean PP inside moving GT, inside persistent GT, background)."""
    ds = Dataset(data)
    persistent = ds.meta["persistent"]
    inside_mov, inside_per, bg = [], [], []
    for fid in ds.traversals:
        tau = pp.load_pp_score(data, fid)
        pts = ds.points(fid)
        boxes = labels_to_lidar(ds.labels(fid, "label_full"), ds.calib(fid))
        inside = points_in_boxes(pts, boxes)
        for j in range(len(boxes)):
            (inside_per if j in persistent[fid]["persistent"] else inside_mov).append(tau[inside[:, j]])
        bg.append(tau[~inside.any(1)])
    return (np.concatenate(inside_mov).mean(), np.concatenate(inside_per).mean(), np.concatenate(bg).mean())


def test_movers_score_low_persistent_high(world, tmp_path):
    data = copy_world(world, tmp_path / "d")
    pp.compute_pp_scores(data, workers=1, progress=False)
    moving, persistent, background = _gt_scores(data)
    assert moving < 0.15, moving
    assert background > 0.6, background
    assert persistent > 0.6, persistent  # the paper's known failure: parked cars look static
    assert moving < background / 4


def test_manifest_skip_and_reuse(world, tmp_path):
    data = copy_world(world, tmp_path / "d")
    out = pp.compute_pp_scores(data, workers=1, progress=False)
    man = json.loads((out / "manifest.json").read_text())
    ids = Dataset(data).split("train")
    last = ids[-1]
    assert man["skipped"] == {last: "no traversals in traversals.jsonl"}
    assert set(man["frames"]) == set(ids[:-1]) and all(v == 4 for v in man["frames"].values())
    assert man["params"]["radius"] == 0.3 and man["params"]["window"] == [0.0, WINDOW]
    assert man["complete"] and pp.read_last_run(data)["computed"] == len(ids) - 1
    assert not (out / f"{last}.npy").exists()
    with pytest.raises(DataError, match=f"frame {last}: no PP score \\(no traversals"):
        pp.load_pp_score(data, last)
    for f in ids[:-1]:
        tau = np.load(out / f"{f}.npy")
        assert tau.dtype == np.float32 and len(tau) == len(Dataset(data).points(f))
    # a rerun reuses every file untouched
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("*.npy")}
    manifest_bytes = (out / "manifest.json").read_bytes()
    pp.compute_pp_scores(data, workers=1, progress=False)
    run = pp.read_last_run(data)
    assert run["computed"] == 0 and run["reused"] == len(ids) - 1
    assert (out / "manifest.json").read_bytes() == manifest_bytes  # stable for hashing
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.npy")} == mtimes
    # resumable: a lost file is the only one recomputed
    (out / f"{ids[0]}.npy").unlink()
    pp.compute_pp_scores(data, workers=1, progress=False)
    assert pp.read_last_run(data)["computed"] == 1


def test_changed_parameters_never_reuse_stale_scores(world, tmp_path):
    data = copy_world(world, tmp_path / "d")
    f = Dataset(data).split("train")[0]
    pp.compute_pp_scores(data, workers=1, progress=False)
    base = pp.load_pp_score(data, f)
    pp.compute_pp_scores(data, radius=0.6, workers=1, progress=False)
    wide = pp.load_pp_score(data, f)
    assert json.loads((data / "pp_score" / "manifest.json").read_text())["params"]["radius"] == 0.6
    assert not np.array_equal(base, wide)
    ref = pp.pp_score_frame_reference(Dataset(data), f, Dataset(data).traversals[f], 0.6)
    np.testing.assert_allclose(wide, ref, atol=1e-6)
    # a new traversal index (drop two traversals of the first frame): stale until recomputed
    rows = [json.loads(line) for line in (data / "traversals.jsonl").read_text().splitlines()]
    rows[0]["traversals"] = rows[0]["traversals"][:2]
    write_jsonl(data / "traversals.jsonl", rows)
    with pytest.raises(DataError, match="stale"):
        pp.load_pp_score(data, f)
    pp.compute_pp_scores(data, radius=0.6, workers=1, progress=False)
    ds = Dataset(data)
    assert len(ds.traversals[f]) == 2
    np.testing.assert_allclose(pp.load_pp_score(data, f),
                               pp.pp_score_frame_reference(ds, f, ds.traversals[f], 0.6), atol=1e-6)


def test_scan_cache_reuses_and_notices_rewrites(world, tmp_path):
    data = copy_world(world, tmp_path / "d")
    ds = Dataset(data)
    cache = ScanCache(max_points=10**7)
    origins = ds.split("train")[:3]
    chunk = [(f, ds.traversals[f]) for f in origins]
    first = pp.pp_scores_chunk_fast(ds, chunk, 0.3, cache)
    scans = {s for _, travs in chunk for t in travs for s in t.frames}
    assert cache.misses == len(scans) and cache.hits == 0  # one index a sequence: each scan read once
    again = pp.pp_scores_chunk_fast(ds, chunk, 0.3, cache)
    assert cache.hits == len(scans)
    for f in origins:
        np.testing.assert_array_equal(first[f], again[f])
    # a rewritten scan is re-read, not served stale
    s = sorted(scans)[0]
    pts = ds.points(s)
    write_velodyne(ds.path("velodyne", s, ".bin"), pts[: len(pts) // 2])
    before = cache.misses
    cache.world(ds, s)
    assert cache.misses == before + 1 and len(cache.world(ds, s)) == len(pts) // 2


def test_small_scan_cache_evicts_oldest(world):
    ds = Dataset(world)
    scans = ds.traversals[ds.split("train")[0]][0].frames[:3]
    n = len(ds.points(scans[0]))
    cache = ScanCache(max_points=n + 1)  # room for about one scan
    for s in scans:
        cache.world(ds, s)
    assert len(cache) == 1
    cache.world(ds, scans[-1])
    assert cache.hits == 1 and cache.misses == 3
    cache.world(ds, scans[0])
    assert cache.misses == 4


# ----------------------------------------------------------------------------- bad input
def _frame_of_traversal(data):
    ds = Dataset(data)
    origin = ds.split("train")[0]
    return origin, ds.traversals[origin][1].frames[0]


@pytest.mark.parametrize("defect", ["missing_pose", "missing_scan", "empty_scan", "nan_point",
                                    "origin_nan", "origin_empty"])
def test_bad_frames_raise_data_error_naming_the_frame(world, tmp_path, defect):
    data = copy_world(world, tmp_path / "d")
    origin, scan = _frame_of_traversal(data)
    ds = Dataset(data)
    target = origin if defect.startswith("origin") else scan
    vel = ds.path("velodyne", target, ".bin")
    if defect == "missing_pose":
        ds.path("pose", target).unlink()
        msg = "pose file is missing"
    elif defect == "missing_scan":
        vel.unlink()
        msg = "LiDAR file is missing"
    elif defect.endswith("empty_scan") or defect == "origin_empty":
        vel.write_bytes(b"")
        msg = "empty scan"
    else:
        pts = ds.points(target).copy()
        pts[17, 1] = np.nan
        write_velodyne(vel, pts)
        msg = "point 17 has NaN coordinates"
    snapshot = {p: p.read_bytes() for p in (data / "training").rglob("*") if p.is_file()}
    for fast in (True, False):
        with pytest.raises(DataError, match=f"frame {target}.*{msg}"):
            pp.compute_pp_scores(data, workers=1, fast=fast, progress=False)
    # inputs untouched; no score for the broken frame
    assert {p: p.read_bytes() for p in (data / "training").rglob("*") if p.is_file()} == snapshot
    assert not (data / "pp_score" / f"{origin}.npy").exists()


def test_single_traversal_is_a_documented_skip(world, tmp_path):
    data = copy_world(world, tmp_path / "d")
    rows = [json.loads(line) for line in (data / "traversals.jsonl").read_text().splitlines()]
    rows[0]["traversals"] = rows[0]["traversals"][:1]
    write_jsonl(data / "traversals.jsonl", rows)
    out = pp.compute_pp_scores(data, workers=1, progress=False)
    man = json.loads((out / "manifest.json").read_text())
    assert "needs >= 2" in man["skipped"][rows[0]["frame"]]


def test_no_traversal_index_is_a_contract_error(world, tmp_path):
    data = copy_world(world, tmp_path / "d")
    (data / "traversals.jsonl").unlink()
    from modest_bench.errors import ContractError

    with pytest.raises(ContractError, match="traversals.jsonl is missing"):
        pp.compute_pp_scores(data, workers=1, progress=False)


def test_load_rejects_mismatched_length(world, tmp_path):
    data = copy_world(world, tmp_path / "d")
    out = pp.compute_pp_scores(data, workers=1, progress=False)
    f = Dataset(data).split("train")[0]
    np.save(out / f"{f}.npy", np.zeros(5, np.float32))
    from modest_bench.errors import ContractError

    with pytest.raises(ContractError, match="5 scores for"):
        pp.load_pp_score(data, f)


def test_local_processes_equal_inline(world, tmp_path):
    a = copy_world(world, tmp_path / "a")
    b = copy_world(world, tmp_path / "b")
    pp.compute_pp_scores(a, workers=1, chunk=2, progress=False)
    pp.compute_pp_scores(b, workers=2, chunk=2, progress=False)
    for f in Dataset(a).traversals:
        np.testing.assert_array_equal(pp.load_pp_score(a, f), pp.load_pp_score(b, f))


def test_traversal_dataclass_roundtrip():
    t = Traversal("s1", ("000001",))
    assert t.sequence == "s1" and t.frames == ("000001",)
