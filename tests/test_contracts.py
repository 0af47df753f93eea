"""KITTI file contracts and box conversions: round trips and rejections."""

import numpy as np
import pytest

from modest_bench.errors import ContractError
from modest_bench.geometry import (camera_to_lidar, corners_lidar, lidar_to_camera, points_in_boxes,
                                   wrap_angle)
from modest_bench.kitti import (Calib, Labels, parse_label_lines, read_calib, read_labels, read_pose,
                                read_velodyne, write_calib, write_labels, write_pose, write_velodyne)


def random_calib(rng) -> Calib:
    # Axis permutation LiDAR -> camera plus a translation: the converters' convention.
    perm = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)
    tr = np.column_stack([perm, rng.normal(size=3)])
    k = np.array([[700.0, 0, 640, 0], [0, 700.0, 360, 0], [0, 0, 1, 0]])
    return Calib(k, k, k, k, np.eye(3), tr, np.eye(4)[:3])


def random_boxes(rng, n):
    return np.column_stack([rng.uniform(-50, 50, (n, 3)), rng.uniform(0.3, 12, (n, 3)),
                            rng.uniform(-np.pi, np.pi, n)])


def test_label_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    n = 50
    labels = Labels.from_boxes(rng.normal(size=(n, 3)) * 20, rng.uniform(0.1, 5, (n, 3)),
                               rng.uniform(-np.pi, np.pi, n), type="Dynamic",
                               score=rng.uniform(0, 1, n), bbox=rng.uniform(0, 1000, (n, 4)))
    write_labels(tmp_path / "000001.txt", labels)
    back = read_labels(tmp_path / "000001.txt")
    for field in ("loc", "dims", "ry", "score", "bbox", "alpha", "truncated"):
        np.testing.assert_array_equal(getattr(back, field), getattr(labels, field), err_msg=field)
    assert list(back.type) == ["Dynamic"] * n


def test_empty_label_file_means_no_objects(tmp_path):
    (tmp_path / "a.txt").write_text("")
    assert len(read_labels(tmp_path / "a.txt")) == 0
    with pytest.raises(ContractError, match="missing"):
        read_labels(tmp_path / "b.txt")


@pytest.mark.parametrize("line, message", [
    ("Car 0 0 0 0 0 0 0 1.5 1.6 4.0 1 2 10", "15 or 16 fields"),
    ("Car 0 0 0 0 0 0 0 1.5 x 4.0 1 2 10 0", "not a number"),
    ("Car 0 0 0 0 0 0 0 1.5 nan 4.0 1 2 10 0", "non-finite"),
    ("Car 0 0 0 0 0 0 0 1.5 0 4.0 1 2 10 0", "non-positive size"),
    ("Car 0 0.5 0 0 0 0 0 1.5 1 4.0 1 2 10 0", "occluded"),
])
def test_malformed_label_lines_name_file_and_line(line, message):
    with pytest.raises(ContractError, match=message) as err:
        parse_label_lines(["Car 0 0 0 0 0 0 0 1.5 1.6 4.0 1 2 10 0.1", line], path="x/000002.txt")
    assert "x/000002.txt:2" in str(err.value)


def test_dontcare_is_skipped_before_size_checks():
    lines = ["DontCare -1 -1 -10 503 169 590 190 -1 -1 -1 -1000 -1000 -1000 -10",
             "Car 0 0 0 0 0 0 0 1.5 1.6 4.0 1 2 10 0"]
    labels = parse_label_lines(lines, types={"Car"})
    assert len(labels) == 1 and labels.dims[0, 2] == 4.0


def test_calib_pose_velodyne_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    calib = random_calib(rng)
    write_calib(tmp_path / "c.txt", calib)
    back = read_calib(tmp_path / "c.txt")
    for key in Calib._SHAPES:
        np.testing.assert_array_equal(getattr(back, key), getattr(calib, key))
    pose = np.eye(4)
    pose[:3, 3] = rng.normal(size=3) * 1000
    write_pose(tmp_path / "p.txt", pose)
    np.testing.assert_array_equal(read_pose(tmp_path / "p.txt"), pose)
    pts = rng.normal(size=(100, 4)).astype(np.float32)
    write_velodyne(tmp_path / "v.bin", pts)
    np.testing.assert_array_equal(read_velodyne(tmp_path / "v.bin"), pts)
    (tmp_path / "bad.bin").write_bytes(b"\0" * 18)
    with pytest.raises(ContractError, match="multiple of 4"):
        read_velodyne(tmp_path / "bad.bin")


def test_real_kitti_calib_and_labels_parse(realdata):
    root = realdata / "kitti" / "training"
    calib = read_calib(root / "calib" / "000000.txt")
    labels = read_labels(root / "label_2" / "000000.txt", types={"Pedestrian"})
    assert calib.P2.shape == (3, 4) and len(labels) == 1
    # the KITTI pedestrian of frame 0 projects into the image (a known scene)
    uv, depth = calib.rect_to_image(labels.loc)
    assert depth[0] > 0 and 0 <= uv[0, 0] < 1242


def test_lidar_camera_round_trip_and_known_case():
    rng = np.random.default_rng(2)
    calib = random_calib(rng)
    boxes = random_boxes(rng, 200)
    loc, dims, ry = lidar_to_camera(boxes, calib)
    back = camera_to_lidar(loc, dims, ry, calib)
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, 6] - boxes[:, 6]), 0, atol=1e-12)
    # hand-worked: a car 10 m ahead heading forward -> camera z = 10, ry = -pi/2
    calib0 = Calib(*[np.eye(4)[:3]] * 4, np.eye(3), np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0.]]))
    loc, dims, ry = lidar_to_camera(np.array([[10, 0, 0.85, 4, 2, 1.7, 0]]), calib0)
    np.testing.assert_allclose(loc[0], [0, 0, 10], atol=1e-12)
    np.testing.assert_allclose(dims[0], [1.7, 2, 4])
    np.testing.assert_allclose(ry[0], -np.pi / 2)


def test_points_in_boxes_matches_corner_hull():
    rng = np.random.default_rng(3)
    boxes = random_boxes(rng, 5) * np.array([0.1, 0.1, 0.1, 1, 1, 1, 1])
    pts = rng.uniform(-8, 8, (4000, 3))
    inside = points_in_boxes(pts, boxes)
    from scipy.spatial import Delaunay
    for j in range(len(boxes)):
        hull = Delaunay(corners_lidar(boxes[j:j + 1])[0])
        np.testing.assert_array_equal(inside[:, j], hull.find_simplex(pts) >= 0)
