"""Write one converted frame: velodyne, calib, pose, labels, image (and a ground plane).

The worker of the conversion. Every file goes through ``modest_bench.io_utils`` /
``modest_bench.kitti`` writers (temporary file, then rename), so a killed run leaves
either a complete file or none; a frame is *done* when all its files exist and its scan
has the number of points its source file holds, which is what a resumed run checks
before skipping it.
"""

from __future__ import annotations

import io
import math
import os
import shutil
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from modest_bench.errors import ContractError
from modest_bench.geometry import lidar_to_labels
from modest_bench.io_utils import write_bytes
from modest_bench.kitti import GT_CLASSES, Calib, Labels, arctan2, read_labels, write_calib, write_labels, write_pose, write_velodyne

from .fov import label_2_mask

#: output folders under DATA/training, and the extension of each
KINDS = {"velodyne": ".bin", "calib": ".txt", "pose": ".txt", "label_2": ".txt",
         "label_full": ".txt", "image_2": ".png", "planes": ".txt"}

#: float32 columns of a source scan (Lyft: x y z intensity 1; nuScenes: x y z intensity ring)
SOURCE_COLUMNS = 5


@dataclass
class FrameJob:
    """Everything a worker needs to convert one frame; plain data, picklable.

    sensor_rotation : ndarray (3, 3)
        LiDAR sensor axes -> ego axes (calibrated_sensor rotation).
    pose : ndarray (4, 4)
        Converted LiDAR frame (sensor origin, ego axes) -> world.
    box_centre, box_wlh : ndarray (N, 3), metres, world frame, SDK order w l h
    box_rotation : ndarray (N, 4), quaternion w x y z (world)
    box_type : list of str, the grouped GT class of each box
    """

    id: str
    sequence: str
    timestamp: float
    keyframe: bool
    tokens: dict
    lidar_path: str
    reader: str  # "lyft" | "nuscenes"
    sensor_rotation: np.ndarray
    pose: np.ndarray
    calib: Calib
    image_size: tuple
    image_path: str | None = None
    box_centre: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_wlh: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_rotation: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    box_type: list = field(default_factory=list)
    split: str = ""
    expected_points: int = 0
    plane_z_max: float | None = None  # fit a ground plane below this LiDAR z (None: no plane)
    ego_xy: tuple | None = None  # world BEV position of the ego (the traversal rule's; None: the LiDAR's)
    fov_rule: str = "corners-all"  # which boxes label_2 keeps (converters/fov.py)

    def kinds(self) -> list:
        base = ["velodyne", "calib", "pose"]
        return base + (["label_2", "label_full", "image_2"] if self.keyframe else [])


def frame_paths(root, job: FrameJob) -> dict:
    training = Path(root) / "training"
    return {k: training / k / f"{job.id}{KINDS[k]}" for k in KINDS}


# ----------------------------------------------------------------------------- readers
def source_points(path: str, size: int | None = None) -> tuple[int, int]:
    """(points, dropped bytes) of a 5-column float32 source scan, from its size alone."""
    size = os.path.getsize(path) if size is None else size
    row = 4 * SOURCE_COLUMNS
    return size // row, size % row


def read_lyft_scan(path: str) -> np.ndarray:
    """Lyft LIDAR_TOP scan as (N, 4) float32 x y z intensity, sensor frame.

    The layout of ``lyft_dataset_sdk``'s ``LidarPointCloud.from_file`` (5 float32 a
    point, the 5th unused), read here because that reader crashes on real files whose
    size is not a multiple of 5 floats; the incomplete tail point is dropped (the
    caller warns).
    """
    raw = Path(path).read_bytes()
    n = len(raw) // (4 * SOURCE_COLUMNS)
    return np.frombuffer(raw, np.float32, count=n * SOURCE_COLUMNS).reshape(n, SOURCE_COLUMNS)[:, :4]


def read_nuscenes_scan(path: str) -> np.ndarray:
    """nuScenes LIDAR_TOP scan as (N, 4) float32 x y z intensity, through the devkit."""
    from nuscenes.utils.data_classes import LidarPointCloud

    return np.ascontiguousarray(LidarPointCloud.from_file(str(path)).points.T, np.float32)


READERS = {"lyft": read_lyft_scan, "nuscenes": read_nuscenes_scan}


# ----------------------------------------------------------------------------- boxes
def quaternion_matrix(q) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion w x y z (normalised first)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def world_boxes_to_lidar(centre, wlh, rotation, pose) -> np.ndarray:
    """World boxes (SDK: centre, size w l h, quaternion) -> LiDAR boxes (N, 7) x y z l w h yaw.

    The centre is transformed exactly. A world box turns only about the vertical, but
    the converted frame has the ego's axes, which pitch and roll with the road, so no
    yaw-only box in it is exactly the world box; the yaw chosen is the direction of the
    LiDAR x-y plane whose world image heads exactly along the world yaw. Then mapping
    the box back (``pose`` applied to its heading ``(cos yaw, sin yaw, 0)``) returns the
    world yaw exactly, and the heading error inside the tilted frame is of second order.
    """
    centre = np.asarray(centre, np.float64).reshape(-1, 3)
    n = len(centre)
    if not n:
        return np.zeros((0, 7))
    rot, t = pose[:3, :3], pose[:3, 3]
    local = (centre - t) @ rot  # R^T (c - t) for every row
    heading = np.array([quaternion_matrix(q)[:, 0] for q in np.asarray(rotation).reshape(-1, 4)])
    yaw_w = arctan2(heading[:, 1], heading[:, 0])  # libm, whatever the memory layout
    up = rot[:, 2]  # the LiDAR z axis in world
    c = np.array([math.cos(a) for a in yaw_w.tolist()])
    s = np.array([math.sin(a) for a in yaw_w.tolist()])
    v = np.column_stack([c, s, -(up[0] * c + up[1] * s) / up[2]])  # in the LiDAR x-y plane
    h = v @ rot
    yaw = arctan2(h[:, 1], h[:, 0])
    wlh = np.asarray(wlh, np.float64).reshape(-1, 3)
    return np.column_stack([local, wlh[:, 1], wlh[:, 0], wlh[:, 2], yaw])


# ----------------------------------------------------------------------------- images
@lru_cache(maxsize=8)
def blank_png(width: int, height: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (int(width), int(height))).save(buf, format="PNG")
    return buf.getvalue()


def image_kind(source: str | None) -> str:
    """What :func:`write_image` does with ``source``: "copied", "converted" or "blank"."""
    if source and os.path.isfile(source):
        return "copied" if source.lower().endswith(".png") else "converted"
    return "blank"


def write_image(path: Path, source: str | None, size) -> str:
    """Copy a PNG, re-encode any other image as PNG, or write a blank one of ``size``.
    Returns "copied", "converted" or "blank". A source that is not an image (or a ``.png``
    that is no PNG) is a ContractError naming it: nothing unchecked lands in DATA."""
    if source and os.path.isfile(source):
        from PIL import Image, UnidentifiedImageError

        from modest_bench.io_utils import atomic_path

        png = source.lower().endswith(".png")
        try:
            if png:
                data = Path(source).read_bytes()
                with Image.open(io.BytesIO(data)) as img:
                    if img.format != "PNG":
                        raise ContractError(f"camera image is a {img.format}, not a PNG", source)
                    img.verify()  # every chunk's CRC: a truncated or doctored file fails here
                write_bytes(path, data)
                return "copied"
            with Image.open(source) as img, atomic_path(path) as tmp:
                img.convert("RGB").save(tmp, format="PNG")
            return "converted"
        except (UnidentifiedImageError, SyntaxError, ValueError, EOFError) as e:
            raise ContractError(f"camera image is not a readable image ({type(e).__name__}: {e})",
                                source) from None
        except OSError as e:  # PIL's truncated-file errors are OSErrors without errno
            if e.errno is not None:
                raise
            raise ContractError(f"camera image is not a readable image ({e})", source) from None
    write_bytes(path, blank_png(*size))
    return "blank"


# ----------------------------------------------------------------------------- worker
def _class_counts(labels: Labels) -> dict:
    return {c: int(np.sum(labels.type == c)) for c in GT_CLASSES}


def frame_done(root, job: FrameJob) -> bool:
    """All outputs of the frame exist and its scan holds the expected points."""
    paths = frame_paths(root, job)
    if not all(paths[k].is_file() for k in job.kinds()):
        return False
    return paths["velodyne"].stat().st_size == 16 * job.expected_points


def convert_frame(job: FrameJob, root: str) -> dict:
    """Convert one frame (or find it done). Returns a summary for meta.json."""
    paths = frame_paths(root, job)
    summary = {"id": job.id, "skipped": False, "points": job.expected_points, "image": None,
               "plane": None}
    if frame_done(root, job):
        summary["skipped"] = True
        if job.keyframe:
            summary["label_2"] = _class_counts(read_labels(paths["label_2"]))
            summary["label_full"] = _class_counts(read_labels(paths["label_full"]))
            summary["image"] = image_kind(job.image_path)  # meta.json must not depend on resuming
        summary["plane"] = paths["planes"].is_file() if job.plane_z_max is not None else None
        return summary
    scan = READERS[job.reader](job.lidar_path)
    if len(scan) != job.expected_points:
        raise ContractError(f"frame {job.id}: expected {job.expected_points} points, read {len(scan)}",
                            job.lidar_path)
    finite = np.isfinite(scan[:, :4])
    if not finite.all():  # intensity too: DATA holds only finite numbers
        bad = int(np.flatnonzero(~finite.all(axis=1))[0])
        what = "coordinates" if not finite[bad, :3].all() else "intensity"
        raise ContractError(f"frame {job.id}: point {bad} has non-finite {what}", job.lidar_path)
    points = np.empty((len(scan), 4), np.float32)
    points[:, :3] = scan[:, :3].astype(np.float64) @ np.asarray(job.sensor_rotation).T
    points[:, 3] = scan[:, 3]
    write_calib(paths["calib"], job.calib)
    write_pose(paths["pose"], job.pose)
    if job.keyframe:
        boxes = world_boxes_to_lidar(job.box_centre, job.box_wlh, job.box_rotation, job.pose)
        full = lidar_to_labels(boxes, job.calib, type=list(job.box_type), image_size=job.image_size)
        if not len(boxes):
            full = Labels.empty()
        visible = label_2_mask(boxes, job.calib, job.image_size, job.fov_rule)
        write_labels(paths["label_full"], full)
        write_labels(paths["label_2"], full.subset(visible))
        summary["label_2"] = _class_counts(full.subset(visible))
        summary["label_full"] = _class_counts(full)
        summary["image"] = write_image(paths["image_2"], job.image_path, job.image_size)
    if job.plane_z_max is not None:
        summary["plane"] = _write_plane(paths["planes"], points, job)
    # the scan last: its presence with the right size is the frame's completion mark
    write_velodyne(paths["velodyne"], points)
    return summary


def _write_plane(path, points, job) -> bool:
    from modest_bench.errors import DataError
    from modest_bench.reference.ground import fit_ground_plane, plane_to_camera, write_plane_file

    try:
        plane = fit_ground_plane(points, z_max=job.plane_z_max, seed=0)
    except DataError:
        return False  # too few low points (an empty street corner): the plane is optional
    write_plane_file(path, plane_to_camera(plane, job.calib))
    return True


def remove_stale_tmp(root) -> int:
    """Delete temporary files a killed run left under DATA/training. Returns how many."""
    n = 0
    training = Path(root) / "training"
    if not training.is_dir():
        return 0
    for kind in KINDS:
        folder = training / kind
        if folder.is_dir():
            for p in folder.glob(".*.tmp*"):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
                n += 1
    return n
