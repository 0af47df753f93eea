"""Ground plane: seeded RANSAC recovers known planes, fast == reference, real KITTI scans."""

from __future__ import annotations

import numpy as np
import pytest

from modest_bench.errors import ConfigError, DataError
from modest_bench.kitti import read_calib, read_velodyne
from modest_bench.reference import ground


def tilted_scene(seed, n_ground=4000, n_clutter=1500, normal=(0.03, -0.02, 1.0), offset=1.8):
    """Ground on a known tilted plane (2 cm noise) plus clutter above it and below z_max."""
    rng = np.random.default_rng(seed)
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    xy = rng.uniform(-25, 25, (n_ground, 2))
    z = -(n[0] * xy[:, 0] + n[1] * xy[:, 1] + offset) / n[2] + rng.normal(0, 0.02, n_ground)
    gnd = np.column_stack([xy, z])
    # clutter: objects standing on the road (0.2-3 m up), some of them below z_max too
    cxy = rng.uniform(-25, 25, (n_clutter, 2))
    cz = -(n[0] * cxy[:, 0] + n[1] * cxy[:, 1] + offset) / n[2] + rng.uniform(0.2, 3.0, n_clutter)
    pts = np.vstack([gnd, np.column_stack([cxy, cz])])
    return pts[rng.permutation(len(pts))], np.append(n, offset)


@pytest.mark.parametrize("seed", range(5))
def test_ransac_recovers_tilted_plane(seed):
    pts, truth = tilted_scene(seed)
    plane = ground.fit_ground_plane(pts, z_max=-1.0, seed=seed)
    assert plane[2] > 0
    np.testing.assert_allclose(np.linalg.norm(plane[:3]), 1.0, atol=1e-12)
    angle = np.degrees(np.arccos(min(1.0, plane[:3] @ truth[:3])))
    assert angle < 0.3, f"seed {seed}: normal off by {angle:.3f} deg"
    assert abs(plane[3] - truth[3]) < 0.02, f"seed {seed}: offset {plane[3]} vs {truth[3]}"


@pytest.mark.parametrize("seed", range(5))
def test_fast_equals_reference_and_reproducible(seed):
    pts, _ = tilted_scene(100 + seed)
    cand = pts[ground._candidates(pts, -1.0, 30.0)]
    hyp = ground.draw_hypotheses(len(cand), 150, seed)
    ref = ground.ransac_inliers_reference(cand, hyp, 0.1)
    fast = ground._ransac_inliers_numba(cand, hyp, 0.1)
    assert tuple(ref) == tuple(fast), f"seed {seed}: reference {ref} != numba {fast}"
    a = ground.fit_ground_plane(pts, z_max=-1.0, seed=seed)
    b = ground.fit_ground_plane(pts.copy(), z_max=-1.0, seed=seed)
    c = ground.fit_ground_plane(pts, z_max=-1.0, seed=seed, fast=False)
    np.testing.assert_array_equal(a, b, err_msg=f"seed {seed}: not reproducible")
    np.testing.assert_array_equal(a, c, err_msg=f"seed {seed}: fast != reference")


def test_seed_changes_hypotheses_but_not_the_answer():
    pts, truth = tilted_scene(7)
    h0 = ground.draw_hypotheses(1000, 50, 0)
    h1 = ground.draw_hypotheses(1000, 50, 1)
    assert not np.array_equal(h0, h1)
    assert all(len(set(r)) == 3 for r in h0)
    p0 = ground.fit_ground_plane(pts, z_max=-1.0, seed=0)
    p1 = ground.fit_ground_plane(pts, z_max=-1.0, seed=1)
    assert abs(p0[3] - p1[3]) < 0.01


def test_inputs_never_modified_and_bad_inputs():
    pts, _ = tilted_scene(3)
    before = pts.copy()
    ground.fit_ground_plane(pts, z_max=-1.0)
    np.testing.assert_array_equal(pts, before)
    bad = pts.copy()
    bad[17, 2] = np.nan
    with pytest.raises(DataError, match="point 17"):
        ground.fit_ground_plane(bad, z_max=-1.0)
    with pytest.raises(DataError, match="cannot fit a ground plane"):
        ground.fit_ground_plane(pts + [0, 0, 50], z_max=-1.0)
    with pytest.raises(ConfigError, match="'threshold' parameter of fit_ground_plane"):
        ground.fit_ground_plane(pts, threshold=-1)


def test_height_and_ground_removal_hand_worked():
    plane = np.array([0.0, 0.0, 1.0, 1.7])  # z = -1.7
    pts = np.array([[0, 0, -1.7], [1, 2, -1.66], [3, 0, -1.64], [0, 0, 0.3]], float)
    np.testing.assert_allclose(ground.height_above_plane(pts, plane), [0, 0.04, 0.06, 2.0], atol=1e-12)
    assert ground.remove_ground(pts, plane).tolist() == [False, False, True, True]
    np.testing.assert_allclose(ground.ground_z(plane, 5.0, -3.0), -1.7)


def test_camera_plane_round_trip_and_kitti_convention(realdata):
    calib = read_calib(realdata / "kitti/training/calib/000000.txt")
    plane = np.array([0.01, -0.02, 1.0, 1.73])
    plane /= np.linalg.norm(plane[:3])
    rect = ground.plane_to_camera(plane, calib)
    assert rect[1] < 0  # OpenPCDet: normal up in the camera frame has negative y
    # a point on the LiDAR plane lies on the camera plane
    p = np.array([[10.0, 2.0, ground.ground_z(plane, 10.0, 2.0)]])
    pr = calib.lidar_to_rect(p)[0]
    assert abs(rect[:3] @ pr + rect[3]) < 1e-9
    np.testing.assert_allclose(ground.plane_from_camera(rect, calib), plane, atol=1e-12)


@pytest.mark.parametrize("frame", ["000000", "000001", "000002", "000003", "000004", "000005"])
def test_real_kitti_scan_ground_fits(realdata, frame):
    pts = read_velodyne(realdata / f"kitti/training/velodyne/{frame}.bin")
    plane = ground.fit_ground_plane(pts, z_max=-1.3, seed=0)
    # HDL-64E is mounted 1.73 m up on a nearly level car
    assert 1.5 < plane[3] < 1.95, f"{frame}: sensor height {plane[3]}"
    assert plane[2] > 0.99, f"{frame}: normal {plane[:3]}"
    h = ground.height_above_plane(pts, plane)
    near = (np.hypot(pts[:, 0], pts[:, 1]) < 20) & (np.abs(h) < 0.1)
    assert near.sum() > 5000  # the road near the car is on the plane


def test_plane_file_round_trip(tmp_path):
    """planes/ID.txt as OpenPCDet's get_road_plane and Dataset.plane read it."""
    from modest_bench.dataset import Dataset

    (tmp_path / "meta.json").write_text("{}")
    rect = np.array([0.003, -0.9999, 0.012, 1.73])
    ground.write_plane_file(tmp_path / "training/planes/000000.txt", rect)
    lines = (tmp_path / "training/planes/000000.txt").read_text().splitlines()
    assert lines[:3] == ["# Plane", "Width 4", "Height 1"]
    np.testing.assert_array_equal([float(v) for v in lines[3].split()], rect)  # OpenPCDet reads line 4
    np.testing.assert_array_equal(Dataset(tmp_path).plane("000000"), rect)
