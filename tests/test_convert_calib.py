"""Calibration of the converted frame on the real Lyft sample's sensors (tables only)."""

from __future__ import annotations

import numpy as np
import pytest
from pyquaternion import Quaternion

from modest_bench.converters.common import camera_calib, lidar_frame
from modest_bench.geometry import camera_to_lidar, lidar_to_camera


@pytest.fixture(scope="module")
def lyft_sample(realdata):
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    root = realdata / "lyft_v1.01_sample"
    return LyftDataset(data_path=root, json_path=root / "tables", verbose=False)


def _records(ds, channel):
    sample = ds.sample[0]
    sd = ds.get("sample_data", sample["data"][channel])
    return sd, ds.get("calibrated_sensor", sd["calibrated_sensor_token"]), ds.get("ego_pose", sd["ego_pose_token"])


def test_lidar_mounting_rotation_is_undone(lyft_sample):
    _, cs, pose = _records(lyft_sample, "LIDAR_TOP")
    rot, lidar_to_world = lidar_frame(cs, pose)
    # the real LIDAR_TOP is turned 180 deg about z: its +x looks backwards
    np.testing.assert_allclose(rot @ [1, 0, 0], [-1, 0, 0], atol=0.03)
    np.testing.assert_allclose(rot, Quaternion(cs["rotation"]).rotation_matrix, atol=1e-12)
    # converted frame: ego axes, origin at the sensor
    ego = Quaternion(pose["rotation"])
    np.testing.assert_allclose(lidar_to_world[:3, :3], ego.rotation_matrix, atol=1e-12)
    np.testing.assert_allclose(lidar_to_world[:3, 3], ego.rotate(np.array(cs["translation"])) + np.array(pose["translation"]), atol=1e-9)


def test_p2_projects_like_the_real_camera(lyft_sample):
    from lyft_dataset_sdk.utils.geometry_utils import view_points

    _, lidar_cs, pose = _records(lyft_sample, "LIDAR_TOP")
    _, cam_cs, _ = _records(lyft_sample, "CAM_FRONT")
    calib = camera_calib(lidar_cs, cam_cs)
    np.testing.assert_array_equal(calib.R0_rect, np.eye(3))
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(5, 80, 200), rng.uniform(-20, 20, 200), rng.uniform(-2, 3, 200)])
    uv, depth = calib.rect_to_image(calib.lidar_to_rect(pts))
    # the SDK chain: converted LiDAR (ego axes) -> ego -> real camera -> pixels
    ego = pts + np.array(lidar_cs["translation"])
    cam = Quaternion(cam_cs["rotation"]).inverse.rotation_matrix @ (ego - cam_cs["translation"]).T
    expect = view_points(cam, np.array(cam_cs["camera_intrinsic"]), normalize=True)[:2].T
    np.testing.assert_allclose(depth, cam[2], atol=1e-9)
    np.testing.assert_allclose(uv, expect, atol=1e-6)
    # gravity-aligned boxes: camera y is exactly -LiDAR z, so ry = -yaw - pi/2 round-trips
    boxes = np.array([[20.0, 3.0, -1.0, 4.5, 2.0, 1.6, 0.3], [40.0, -5.0, -0.5, 0.7, 0.7, 1.8, -2.0]])
    loc, dims, ry = lidar_to_camera(boxes, calib)
    np.testing.assert_allclose(camera_to_lidar(loc, dims, ry, calib), boxes, atol=1e-12)
