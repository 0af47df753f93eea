"""A hand-built converted dataset for the detector and self-training tests.

Each frame: a flat ground at LiDAR z = -1.8 m, a few cars and pedestrians (points on
their visible faces, fewer with range), and clutter that is not a mobile object (tall
poles, long walls). Objects are labelled in ``label_2`` when their centre projects into the
front camera, as a converter does. Built with the foundation writers only, so it does not
depend on the synthetic world or the converters.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from modest_bench.geometry import corners_lidar, in_camera_fov, lidar_to_labels
from modest_bench.io_utils import write_json, write_jsonl, write_text
from modest_bench.kitti import Calib, write_calib, write_labels, write_pose, write_velodyne

IMAGE_SIZE = (1280, 720)


def scene_calib() -> Calib:
    k = np.array([[700.0, 0, 640.0], [0, 700.0, 360.0], [0, 0, 1]])
    p2 = np.column_stack([k, np.zeros(3)])
    tr = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0.0], [1, 0, 0, 0]])
    return Calib(P0=p2, P1=p2, P2=p2, P3=p2, R0_rect=np.eye(3), Tr_velo_to_cam=tr)


def _surface_points(box, rng, density):
    """Points on the faces of a LiDAR box that face the sensor at the origin."""
    x, y, z, l, w, h, yaw = box
    n = max(8, int(density * (l + w) * h / max(1.0, math.hypot(x, y) / 10) ** 2))
    c, s = math.cos(yaw), math.sin(yaw)
    # sensor direction in the box frame: visible faces are those whose normal points at it
    to_sensor = -np.array([x * c + y * s, -x * s + y * c])
    u = rng.uniform(-0.5, 0.5, (n, 3))
    face = rng.integers(0, 2, n)
    sx = np.sign(to_sensor[0]) or 1.0
    sy = np.sign(to_sensor[1]) or 1.0
    u[face == 0, 0] = 0.5 * sx
    u[face == 1, 1] = 0.5 * sy
    local = u * np.array([l, w, h])
    px = x + local[:, 0] * c - local[:, 1] * s
    py = y + local[:, 0] * s + local[:, 1] * c
    pz = z + local[:, 2]
    return np.column_stack([px, py, pz]) + rng.normal(0, 0.02, (n, 3))


def random_objects(rng, n_cars=6, n_peds=2):
    boxes = []
    for kind, n in (("Car", n_cars), ("Pedestrian", n_peds)):
        for _ in range(n):
            for _try in range(50):
                r = rng.uniform(6, 55)
                az = rng.uniform(-0.7, 0.7)
                x, y = r * math.cos(az), r * math.sin(az)
                if kind == "Car":
                    l, w, h = rng.uniform(4.2, 4.8), rng.uniform(1.8, 2.0), rng.uniform(1.5, 1.7)
                else:
                    l, w, h = rng.uniform(0.6, 0.8), rng.uniform(0.6, 0.8), rng.uniform(1.6, 1.85)
                b = [x, y, -1.8 + h / 2, l, w, h, rng.uniform(-math.pi, math.pi)]
                if all(math.hypot(x - o[0], y - o[1]) > 3 + max(l, o[3]) / 2 for o, _ in boxes):
                    boxes.append((b, kind))
                    break
    return boxes


def build_scene_data(root, n_train=24, n_test=16, seed=0, density=60.0, images=False) -> Path:
    """Write a converted dataset with ``n_train`` + ``n_test`` frames under ``root``."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    calib = scene_calib()
    rows, train, test = [], [], []
    for k in range(n_train + n_test):
        fid = f"{k:06d}"
        split = "train" if k < n_train else "test"
        (train if split == "train" else test).append(fid)
        objs = random_objects(rng, n_cars=int(rng.integers(4, 8)), n_peds=int(rng.integers(1, 3)))
        boxes = np.array([b for b, _ in objs], np.float64).reshape(-1, 7)
        kinds = [kd for _, kd in objs]
        parts = [np.column_stack([rng.uniform(0, 80, 6000), rng.uniform(-40, 40, 6000),
                                  rng.normal(-1.8, 0.02, 6000)])]
        for b in boxes:
            parts.append(_surface_points(b, rng, density))
        # clutter: poles (thin, tall) and walls (long, thin) that must not be detected
        for _ in range(4):
            x, y = rng.uniform(5, 60), rng.uniform(-30, 30)
            if np.min(np.hypot(boxes[:, 0] - x, boxes[:, 1] - y), initial=99) > 5:
                parts.append(_surface_points([x, y, 0.2, 0.3, 0.3, 4.0, 0.0], rng, density))
        for _ in range(2):
            x, y = rng.uniform(10, 60), rng.choice([-1, 1]) * rng.uniform(25, 35)
            parts.append(_surface_points([x, y, -0.3, 12.0, 0.4, 3.0, rng.uniform(-0.2, 0.2)], rng, density))
        pts = np.vstack(parts)
        pts = np.column_stack([pts, rng.uniform(0, 1, len(pts))]).astype(np.float32)
        write_velodyne(root / "training" / "velodyne" / f"{fid}.bin", pts)
        write_calib(root / "training" / "calib" / f"{fid}.txt", calib)
        pose = np.eye(4)
        pose[0, 3] = 10.0 * k
        write_pose(root / "training" / "pose" / f"{fid}.txt", pose)
        vis = in_camera_fov(boxes, calib, IMAGE_SIZE)
        full = lidar_to_labels(boxes, calib, type=kinds, image_size=IMAGE_SIZE)
        write_labels(root / "training" / "label_full" / f"{fid}.txt", full)
        write_labels(root / "training" / "label_2" / f"{fid}.txt", full.subset(vis))
        if images:
            from PIL import Image

            path = root / "training" / "image_2" / f"{fid}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            Image.new("RGB", IMAGE_SIZE).save(path)
        rows.append({"id": fid, "sequence": f"s{k // 8:02d}", "timestamp": 1e6 * k, "tokens": {},
                     "xy": [10.0 * k, 0.0], "yaw": 0.0, "split": split, "image_size": list(IMAGE_SIZE),
                     "keyframe": True})
    write_jsonl(root / "frames.jsonl", rows)
    write_jsonl(root / "traversals.jsonl", [])
    write_text(root / "ImageSets" / "train.txt", "".join(f + "\n" for f in train))
    write_text(root / "ImageSets" / "test.txt", "".join(f + "\n" for f in test))
    write_text(root / "ImageSets" / "val.txt", "".join(f + "\n" for f in test))
    write_json(root / "meta.json", {"source": "hand-built test scene", "version": "1", "seed": seed,
                                    "counts": {"train": n_train, "test": n_test}})
    return root


def test_scene_reads_back(tmp_path):
    from modest_bench.dataset import Dataset

    root = build_scene_data(tmp_path / "d", n_train=2, n_test=1)
    ds = Dataset(root)
    assert ds.split("train") == ["000000", "000001"] and ds.split("test") == ["000002"]
    pts = ds.points("000000")
    assert pts.shape[1] == 4 and len(pts) > 6000
    lab = ds.labels("000000")
    full = ds.labels("000000", kind="label_full")
    assert 0 < len(lab) <= len(full)
    # labelled centres lie on the object surfaces: some points near each box
    from modest_bench.geometry import labels_to_lidar, points_in_boxes

    boxes = labels_to_lidar(lab, ds.calib("000000"))
    inside = points_in_boxes(pts, boxes * np.array([1, 1, 1, 1.1, 1.1, 1.1, 1]))
    assert np.all(inside.sum(0) >= 8)
    assert json.loads((root / "meta.json").read_text())["counts"]["train"] == 2
    _ = corners_lidar(boxes)
