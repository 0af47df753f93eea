"""The converted synthetic Lyft and nuScenes datasets, checked against each SDK.

Every check re-derives its expectation from the raw tables through the SDK's own
classes (Box, Quaternion, LidarPointCloud, points_in_box, view_points), not through the
converter's code.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from modest_bench.converters.traversals import traversal_index_bruteforce
from modest_bench.dataset import Dataset
from modest_bench.geometry import camera_to_lidar, points_in_boxes
from modest_bench.kitti import read_calib, read_labels, read_velodyne

LYFT_GROUP = {"car": "Car", "truck": "Truck", "bus": "Truck", "other_vehicle": "Truck",
              "emergency_vehicle": "Truck", "pedestrian": "Pedestrian", "bicycle": "Cyclist",
              "motorcycle": "Cyclist"}


def nuscenes_group(name):
    # the devkit's detection classes: stroller, wheelchair, personal_mobility and the
    # emergency vehicles have none
    if name == "vehicle.car":
        return "Car"
    if name in ("vehicle.truck", "vehicle.construction", "vehicle.trailer") or name.startswith("vehicle.bus."):
        return "Truck"
    if name in ("human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
                "human.pedestrian.police_officer"):
        return "Pedestrian"
    if name in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "Cyclist"
    return None


class Source:
    """One format: its converted data, its SDK handle and the SDK's helpers."""

    def __init__(self, fmt, raw, data):
        self.fmt, self.raw, self.data = fmt, Path(raw), Dataset(data)
        if fmt == "lyft":
            from lyft_dataset_sdk.lyftdataset import LyftDataset
            from lyft_dataset_sdk.utils import data_classes, geometry_utils

            jp = next(p.parent for p in self.raw.glob("*/sample_data.json"))
            self.sdk = LyftDataset(data_path=self.raw, json_path=jp, verbose=False)
            self.group = LYFT_GROUP.get
            self.cutoff, self.axis, self.window = 1700.0, 1, (0.0, 70.0)
        else:
            from nuscenes.nuscenes import NuScenes
            from nuscenes.utils import data_classes, geometry_utils

            version = next(p.name for p in self.raw.iterdir() if p.name.startswith("v1.0-"))
            self.sdk = NuScenes(version=version, dataroot=str(self.raw), verbose=False)
            self.group = nuscenes_group
            self.cutoff, self.axis, self.window = 1500.0, 0, (0.0, 30.0)
        self.points_in_box = geometry_utils.points_in_box
        self.view_points = geometry_utils.view_points
        self.LidarPointCloud = data_classes.LidarPointCloud

    def lidar_path(self, token):
        path = self.raw / self.sdk.get("sample_data", token)["filename"]
        return path if self.fmt == "lyft" else str(path)

    def keyframes(self):
        return self.data.split("train") + self.data.split("test")

    def mapped_anns(self, fid):
        sample = self.sdk.get("sample", self.data.frames[fid]["tokens"]["sample"])
        anns = [self.sdk.get("sample_annotation", a) for a in sample["anns"]]
        return [a for a in anns if self.group(a["category_name"])]

    def sdk_box(self, ann):
        return self.sdk.get_box(ann["token"])

    def to_sensor(self, box, lidar_token):
        """The SDK's own world -> sensor transform of a box (as get_sample_data does)."""
        sd = self.sdk.get("sample_data", lidar_token)
        pose = self.sdk.get("ego_pose", sd["ego_pose_token"])
        cs = self.sdk.get("calibrated_sensor", sd["calibrated_sensor_token"])
        box.translate(-np.array(pose["translation"]))
        box.rotate(Quaternion(pose["rotation"]).inverse)
        box.translate(-np.array(cs["translation"]))
        box.rotate(Quaternion(cs["rotation"]).inverse)
        return box


@pytest.fixture(scope="module", params=["lyft", "nuscenes"])
def src(request):
    fmt = request.param
    raw = request.getfixturevalue(f"tiny_{fmt}_raw")
    data = request.getfixturevalue(f"tiny_{fmt}_data")
    return Source(fmt, raw, data)


def test_layout_ids_and_imagesets(src):
    root = src.data.root
    train, test = src.data.split("train"), src.data.split("test")
    assert train and test and not set(train) & set(test)
    assert (root / "ImageSets" / "val.txt").read_text() == (root / "ImageSets" / "test.txt").read_text()
    rows = [json.loads(x) for x in (root / "frames.jsonl").read_text().splitlines()]
    for r in rows:
        assert set(r) >= {"id", "sequence", "timestamp", "tokens", "xy", "yaw", "split", "image_size", "keyframe"}
        assert len(r["id"]) == 6 and r["id"].isdigit()
    # ids follow (sequence, timestamp)
    assert [r["id"] for r in sorted(rows, key=lambda r: (r["sequence"], r["timestamp"]))] == \
        sorted(r["id"] for r in rows)
    keys = [r["id"] for r in rows if r["keyframe"]]
    test_keys = [r["id"] for r in rows if r["keyframe"] and r["split"] == "test"]
    train_keys = [r["id"] for r in rows if r["keyframe"] and r["split"] == "train"]
    meta = json.loads((root / "meta.json").read_text())
    # the authors' train set: the train keyframes with >= 2 traversals
    assert meta["train_frames"] == "traversals" and sorted(train) == sorted(src.data.traversals)
    assert set(train) < set(train_keys)
    assert meta["counts"]["frames"]["train_without_traversals"] == len(train_keys) - len(train)
    if src.fmt == "lyft":  # the authors' Lyft test set: every test keyframe
        assert test == test_keys and meta["test_frames"] == "all"
    else:  # nuScenes: only the test keyframes with >= 2 traversals among the test scenes
        assert meta["test_frames"] == "traversals" and set(test) < set(test_keys)
        assert meta["counts"]["frames"]["test_without_traversals"] == len(test_keys) - len(test)
    for fid in keys:
        for kind, ext in (("velodyne", ".bin"), ("label_2", ".txt"), ("label_full", ".txt"),
                          ("calib", ".txt"), ("pose", ".txt"), ("image_2", ".png")):
            assert (root / "training" / kind / f"{fid}{ext}").is_file(), (fid, kind)
    meta = json.loads((root / "meta.json").read_text())
    assert meta["source"] == src.fmt and meta["counts"]["frames"]["train"] == len(train)
    assert meta["split"]["cutoff"] == src.cutoff
    assert not list(root.glob("training/*/.*.tmp*"))


def test_openpcdet_reads_calib_and_labels(src):
    """OpenPCDet's KITTI loader reads calib by line position and labels by split(' ')."""
    from PIL import Image

    fid = src.data.split("train")[0]
    lines = src.data.path("calib", fid).read_text().splitlines()
    assert [ln.split(":")[0] for ln in lines[:6]] == ["P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam"]
    calib = read_calib(src.data.path("calib", fid))
    p2 = np.array(lines[2].strip().split(" ")[1:], np.float32).reshape(3, 4)
    tr = np.array(lines[5].strip().split(" ")[1:], np.float32).reshape(3, 4)
    np.testing.assert_allclose(p2, calib.P2, rtol=1e-6)
    np.testing.assert_allclose(tr[:, :3], [[0, -1, 0], [0, 0, -1], [1, 0, 0]])
    np.testing.assert_array_equal(np.array(lines[4].split(" ")[1:], float), np.eye(3).ravel())
    for ln in src.data.path("label_2", fid).read_text().splitlines():
        assert len(ln.split(" ")) == 15
    w, h = src.data.image_size(fid)
    with Image.open(src.data.path("image_2", fid, ".png")) as img:
        assert img.format == "PNG" and img.size == (w, h)


def test_gt_roundtrip_to_world(src):
    """label_full -> LiDAR box -> world equals the SDK's world box (centre, size, yaw)."""
    n = 0
    for fid in src.keyframes():
        anns = src.mapped_anns(fid)
        labels = read_labels(src.data.path("label_full", fid))
        assert len(labels) == len(anns), fid
        if not len(anns):
            continue
        boxes = camera_to_lidar(labels.loc, labels.dims, labels.ry, src.data.calib(fid))
        pose = src.data.pose(fid)
        centre = boxes[:, :3] @ pose[:3, :3].T + pose[:3, 3]
        head = np.column_stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6]), np.zeros(len(boxes))]) @ pose[:3, :3].T
        yaw = np.arctan2(head[:, 1], head[:, 0])
        for i, ann in enumerate(anns):
            box = src.sdk_box(ann)
            assert labels.type[i] == src.group(ann["category_name"])
            np.testing.assert_allclose(centre[i], box.center, atol=1e-4, err_msg=f"frame {fid} box {i}")
            np.testing.assert_allclose(boxes[i, [4, 3, 5]], box.wlh, atol=1e-4)
            d = (yaw[i] - box.orientation.yaw_pitch_roll[0] + math.pi) % (2 * math.pi) - math.pi
            assert abs(d) < 1e-4, (fid, i, d)
            n += 1
    assert n > 50


def test_sdk_points_in_box_are_in_converted_box(src):
    """Points the SDK puts inside a box lie inside the converted box of the converted scan."""
    inside_total = 0
    frames = [f for f in src.keyframes() if src.mapped_anns(f)][::7][:6]
    assert frames
    for fid in frames:
        token = src.data.frames[fid]["tokens"]["lidar"]
        pc = src.LidarPointCloud.from_file(src.lidar_path(token))
        pts = src.data.points(fid)
        assert len(pts) == pc.points.shape[1]
        np.testing.assert_array_equal(pts[:, 3], pc.points[3].astype(np.float32))
        labels = read_labels(src.data.path("label_full", fid))
        boxes = camera_to_lidar(labels.loc, labels.dims, labels.ry, src.data.calib(fid))
        # The ego pitches and rolls with the road (up to ~1 deg in the synthetic world), so
        # the world box seen in the converted frame is tilted by the ego's tilt theta, and
        # a KITTI box holds no tilt: a point of the box moves by at most theta x the half
        # diagonal. Grow by that (and 2 mm of float32 storage), no more.
        theta = math.acos(min(1.0, src.data.pose(fid)[2, 2])) * 1.05
        half_diag = np.linalg.norm(boxes[:, 3:6], axis=1) / 2
        grown = boxes.copy()
        grown[:, 3:6] += 2 * theta * half_diag[:, None] + 2e-3
        conv = points_in_boxes(pts, grown)
        for i, ann in enumerate(src.mapped_anns(fid)):
            sdk_in = src.points_in_box(src.to_sensor(src.sdk_box(ann), token), pc.points[:3])
            missing = np.flatnonzero(sdk_in & ~conv[:, i])
            assert not len(missing), f"frame {fid} box {i}: SDK points {missing[:5]} outside"
            inside_total += int(sdk_in.sum())
    assert inside_total > 200


def test_label_2_is_what_the_front_camera_sees(src):
    """Independent FOV: the SDK's Box moved world -> ego -> real camera, its 8 corners
    through view_points, and the authors' 2D-box overlap test (Lyft: all corners, some
    in front; nuScenes: the corners in front)."""
    checked = 0
    for fid in src.keyframes()[::3]:
        tokens = src.data.frames[fid]["tokens"]
        lidar_sd = src.sdk.get("sample_data", tokens["lidar"])
        cam_sd = src.sdk.get("sample_data", tokens["camera"])
        pose = src.sdk.get("ego_pose", lidar_sd["ego_pose_token"])
        cam = src.sdk.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
        w, h = cam_sd["width"], cam_sd["height"]
        visible = []
        for ann in src.mapped_anns(fid):
            box = src.sdk_box(ann)
            box.translate(-np.array(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            box.translate(-np.array(cam["translation"]))
            box.rotate(Quaternion(cam["rotation"]).inverse)
            corners = box.corners()
            front = corners[2] > 0
            shown = corners if src.fmt == "lyft" else corners[:, front]
            if not front.any():
                visible.append(False)
                continue
            uv = src.view_points(shown, np.array(cam["camera_intrinsic"]), normalize=True)
            x1, x2, y1, y2 = uv[0].min(), uv[0].max(), uv[1].min(), uv[1].max()
            visible.append(bool((0 <= y1 < h or 0 < y2 <= h) and (0 <= x1 < w or 0 < x2 <= w)))
        full = read_labels(src.data.path("label_full", fid))
        l2 = read_labels(src.data.path("label_2", fid))
        assert len(l2) == sum(visible), fid
        np.testing.assert_array_equal(l2.loc, full.loc[np.array(visible, bool)] if len(full) else l2.loc)
        checked += sum(visible)
    assert checked > 20


def test_split_sides_and_traversals(src):
    frames = src.data.frames
    seq_split = {}
    for fid, r in frames.items():  # the split is on the ego position, as the authors' oxts
        sd = src.sdk.get("sample_data", r["tokens"]["lidar"])
        coord = src.sdk.get("ego_pose", sd["ego_pose_token"])["translation"][src.axis]
        assert (coord < src.cutoff) == (r["split"] == "train"), fid
        assert seq_split.setdefault(r["sequence"], r["split"]) == r["split"]
    trav = src.data.traversals
    assert trav, "no indexed train frame"
    lo, hi = src.window
    train = set(src.data.split("train"))
    def ego(fid):  # the SDK's ego pose of the frame's LiDAR sample_data, as the authors' oxts
        sd = src.sdk.get("sample_data", frames[fid]["tokens"]["lidar"])
        rec = src.sdk.get("ego_pose", sd["ego_pose_token"])
        return np.array(rec["translation"][:2]), Quaternion(rec["rotation"]).rotation_matrix[0]

    for origin, ts in trav.items():
        assert origin in train and len(ts) >= 2
        o_xy, o_fwd = ego(origin)
        for t in ts:
            assert t.sequence != frames[origin]["sequence"]
            assert len(t.frames) == round((hi - lo) / 2.0) + 1  # nearest + one a 2 m mark
            for f in t.frames:
                assert frames[f]["split"] == "train" and frames[f]["sequence"] == t.sequence
            n_xy, n_fwd = ego(t.frames[0])
            assert np.hypot(*(n_xy - o_xy)) <= 3.0
            dist = [np.hypot(*(ego(f)[0] - o_xy)) for f in t.frames[1:]]
            assert all(d > m for d, m in zip(dist, np.arange(lo + 2.0, hi + 1e-9, 2.0)))
    # the whole index equals the brute-force rule on the same frames
    ids = [f for f, r in frames.items() if r["split"] == "train"]
    xy = np.array([ego(f)[0] for f in ids])
    fwd = np.array([ego(f)[1] for f in ids])
    seq = np.array([frames[f]["sequence"] for f in ids])
    ts_ = np.array([frames[f]["timestamp"] for f in ids])
    origins = [i for i, f in enumerate(ids) if f in train]
    brute = traversal_index_bruteforce(xy, fwd, seq, ts_, origins, window=src.window)
    expect = {ids[o]: [(s, [ids[k] for k in fr]) for s, fr in t] for o, t in brute.items()}
    got = {o: [(t.sequence, list(t.frames)) for t in ts] for o, ts in trav.items()}
    assert got == expect


def test_velodyne_is_the_sensor_scan_in_ego_axes(src):
    fid = src.data.split("test")[0]
    token = src.data.frames[fid]["tokens"]["lidar"]
    sd = src.sdk.get("sample_data", token)
    cs = src.sdk.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pc = src.LidarPointCloud.from_file(src.lidar_path(token))
    expect = Quaternion(cs["rotation"]).rotation_matrix @ pc.points[:3]
    pts = read_velodyne(src.data.path("velodyne", fid, ".bin"))
    np.testing.assert_allclose(pts[:, :3], expect.T, atol=1e-4)
    pose = src.data.pose(fid)
    ego = src.sdk.get("ego_pose", sd["ego_pose_token"])
    lidar_world = Quaternion(ego["rotation"]).rotate(cs["translation"]) + np.array(ego["translation"])
    np.testing.assert_allclose(pose[:3, 3], lidar_world, atol=1e-9)
    np.testing.assert_allclose(pose[:3, :3], Quaternion(ego["rotation"]).rotation_matrix, atol=1e-12)


def test_nuscenes_sweeps_are_exported_for_aggregation(tiny_nuscenes_data):
    data = Dataset(tiny_nuscenes_data)
    sweeps = [f for f, r in data.frames.items() if not r["keyframe"]]
    assert sweeps
    listed = set(data.split("train")) | set(data.split("test"))
    for f in sweeps[:20]:
        assert f not in listed
        assert data.path("velodyne", f, ".bin").is_file() and data.path("pose", f).is_file()
        assert data.path("calib", f).is_file() and not data.path("label_2", f).is_file()
    used = {f for ts in data.traversals.values() for t in ts for f in t.frames}
    assert used & set(sweeps), "the traversal index never uses a sweep"
    assert data.meta["location"] == "boston-seaport"
