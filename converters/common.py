"""SDK-agnostic part of a conversion: frames -> split -> ids -> KITTI files -> index.

An SDK adapter (``lyft.py``, ``nuscenes.py``) reads its dataset and hands over one
:class:`~modest_bench.converters.kitti_writer.FrameJob` a LiDAR frame (with ``id`` and
``split`` still empty); :func:`run_conversion` does the rest:

1. geographic split of whole sequences (``split.py``); straddling sequences dropped;
2. six-digit frame ids in (sequence, timestamp) order;
3. every source LiDAR file checked before anything is written;
4. a plan file (``DATA/.convert_plan.json``) pins the parameters: a rerun with the same
   plan resumes (finished frames are skipped), a different plan needs ``overwrite``
   (which always rebuilds from scratch);
5. frames converted in parallel (``executors.map_frames``);
6. ``frames.jsonl``, ``ImageSets/``, ``traversals.jsonl``, and ``meta.json`` last, so a
   folder with ``meta.json`` is a complete dataset.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import warnings
from functools import partial
from pathlib import Path

import numpy as np

from modest_bench import __version__
from modest_bench.errors import ConfigError, ContractError, DataError
from modest_bench.executors import map_frames
from modest_bench.io_utils import check_replaceable, read_json_if_exists, write_json, write_jsonl, write_text
from modest_bench.kitti import GT_CLASSES, Calib

from .kitti_writer import convert_frame, frame_paths, quaternion_matrix, remove_stale_tmp, source_points
from .openpcdet_view import write_view
from .split import split_sequences
from .traversals import TraversalParams, build_traversal_index

#: bumped whenever the output of the same input changes
CONVERTER_VERSION = "2"  # 2: the authors' traversal, label_2 and nuScenes class rules; label angles through libm
PLAN_FILE = ".convert_plan.json"
#: the plan's "kind": DATA's ownership proof, the only folder --overwrite may delete
PLAN_KIND = "modest-bench convert plan"
#: id -> (size, mtime_ns) of the frame's source files when it was converted (resume check)
SOURCES_FILE = ".convert_sources.json"

#: camera x = -LiDAR y, camera y = -LiDAR z, camera z = LiDAR x (ARCHITECTURE.md)
AXIS_PERMUTATION = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

#: Lyft category -> grouped GT class (DESIGN.md); categories not listed are left out
LYFT_CLASSES = {
    "car": "Car",
    "truck": "Truck", "bus": "Truck", "other_vehicle": "Truck", "emergency_vehicle": "Truck",
    "construction_vehicle": "Truck", "trailer": "Truck",
    "pedestrian": "Pedestrian",
    "bicycle": "Cyclist", "motorcycle": "Cyclist",
}

#: nuScenes detection name (the devkit's ``category_to_detection_name``, as the authors)
#: -> grouped GT class; stroller, wheelchair, personal_mobility and the emergency
#: vehicles have no detection name and stay out
NUSCENES_CLASSES = {
    "car": "Car",
    "truck": "Truck", "bus": "Truck", "construction_vehicle": "Truck", "trailer": "Truck",
    "pedestrian": "Pedestrian",
    "bicycle": "Cyclist", "motorcycle": "Cyclist",
}


def map_category(name: str, class_map: dict):
    """Grouped class of a source category, or None when it stays out."""
    if name in class_map:
        return class_map[name]
    for key, cls in class_map.items():
        if key.endswith(".*") and name.startswith(key[:-1]):
            return cls
    return None


def nuscenes_class(category: str):
    """Grouped class of a nuScenes category through the devkit's detection names."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    return NUSCENES_CLASSES.get(category_to_detection_name(category))


def collect_annotations(get, tokens, class_map):
    """World-frame boxes of the mobile classes among a sample's annotation tokens, read
    through an SDK's ``get``; ``class_map`` a dict (:func:`map_category`) or a function of
    the category name. Returns (centres, sizes wlh, quaternions wxyz, classes, tokens)."""
    centre, wlh, quat, types, kept = [], [], [], [], []
    classify = class_map if callable(class_map) else (lambda name: map_category(name, class_map))
    for token in tokens:
        ann = get("sample_annotation", token)
        cls = classify(ann["category_name"])
        if cls is None:
            continue
        centre.append(ann["translation"])
        wlh.append(ann["size"])
        quat.append(ann["rotation"])
        types.append(cls)
        kept.append(token)
    return centre, wlh, quat, types, kept


def raw_file(raw, name, where: str) -> str:
    """``RAW/name`` for a file name a table gives; the one path rule of every converter: the
    name must stay inside RAW once ``..`` is resolved (absolute names and ``../`` are
    refused; symlinks the user placed inside RAW are followed, e.g. Kaggle's lidar folder)."""
    root = os.path.normpath(os.path.abspath(str(raw)))
    if not isinstance(name, str) or not name:
        raise ContractError(f"{where}: file name {name!r} is not a non-empty string")
    path = os.path.normpath(os.path.join(root, name))
    if os.path.isabs(name) or not path.startswith(root + os.sep):
        raise ContractError(f"{where}: file name {name!r} points outside RAW ({root}); refused")
    return path


def table_error(e: Exception, where: str, tables) -> ContractError:
    """The one message for a table record that lacks a field or has one of the wrong type."""
    return ContractError(f"{where}: a table record lacks a field or has the wrong type "
                         f"({type(e).__name__}: {e})", tables)


# ----------------------------------------------------------------------------- geometry
def rigid(rotation_wxyz, translation) -> np.ndarray:
    """4x4 transform of a calibrated_sensor / ego_pose record."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(rotation_wxyz)
    m[:3, 3] = np.asarray(translation, np.float64)
    return m


def lidar_frame(lidar_cs: dict, ego_pose: dict):
    """The converted LiDAR frame: sensor origin, ego axes.

    Returns
    -------
    sensor_rotation : ndarray (3, 3), sensor axes -> ego axes (applied to the points)
    pose : ndarray (4, 4), converted LiDAR frame -> world
    """
    cs = rigid(lidar_cs["rotation"], lidar_cs["translation"])
    to_ego = np.eye(4)
    to_ego[:3, 3] = cs[:3, 3]  # translation only: the axes stay the ego's
    pose = rigid(ego_pose["rotation"], ego_pose["translation"]) @ to_ego
    return cs[:3, :3], pose


def camera_calib(lidar_cs: dict, camera_cs: dict) -> Calib:
    """KITTI calibration of the converted frame with the real front camera.

    ``Tr_velo_to_cam = [perm | -perm c]`` with ``c`` the camera position in the
    converted LiDAR frame, ``R0_rect = I``, and ``P2 = K [R_res | 0]`` where
    ``R_res = R_cam^T perm^T`` turns the permuted axes into the real camera's, so
    projecting with P2 is exactly projecting with the real camera.
    """
    K = np.asarray(camera_cs.get("camera_intrinsic"), np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[2, 2] == 0:
        raise DataError(f"camera calibrated_sensor {camera_cs.get('token')}: camera_intrinsic "
                        f"must be a finite 3x3 matrix")
    cam = rigid(camera_cs["rotation"], camera_cs["translation"])
    c = cam[:3, 3] - np.asarray(lidar_cs["translation"], np.float64)
    tr = np.zeros((3, 4))
    tr[:, :3] = AXIS_PERMUTATION
    tr[:, 3] = -AXIS_PERMUTATION @ c
    p2 = np.zeros((3, 4))
    p2[:, :3] = K @ cam[:3, :3].T @ AXIS_PERMUTATION.T
    return Calib(P0=p2.copy(), P1=p2.copy(), P2=p2, P3=p2.copy(), R0_rect=np.eye(3),
                 Tr_velo_to_cam=tr, Tr_imu_to_velo=np.eye(4)[:3])


def heading(pose: np.ndarray) -> float:
    """World yaw of the LiDAR x axis, radians."""
    return math.atan2(float(pose[1, 0]), float(pose[0, 0]))  # libm: see kitti.arctan2


# ----------------------------------------------------------------------------- conversion
def run_conversion(jobs: list, out, *, source: str, version: str, class_map: dict, axis: str,
                   cutoff, test_share, traversal: TraversalParams, extra_meta: dict | None = None,
                   dataset: str | None = None, protocol: str | None = None,
                   label_2_rule: str = "corners-all", test_frames: str = "all",
                   train_frames: str = "traversals",
                   workers=None, executor="local", ray_address=None, overwrite=False,
                   progress=True) -> Path:
    """Split, number, write and index the frames an adapter collected.

    Parameters
    ----------
    jobs : list of FrameJob
        One a LiDAR frame, ``id`` and ``split`` unset; sweeps have ``keyframe=False``.
    out : path
        The DATA folder (created; resumed when it holds the same plan).
    axis, cutoff, test_share
        Geographic split (see :func:`~modest_bench.converters.split.split_sequences`).
    traversal : TraversalParams
    dataset, protocol : str
        The dataset's identity (``lyft``, ``nuscenes``) and its evaluation protocol
        preset, recorded in meta.json for every later stage (default: ``source`` and
        ``modest-<source>``).
    label_2_rule : str
        Which boxes ``label_2`` keeps (``converters/fov.py``).
    test_frames : {"all", "traversals"}
        ``traversals``: ImageSets/test.txt lists only the test keyframes with at least
        ``traversal.min_traversals`` traversals among the test sequences (the authors'
        nuScenes test set).
    train_frames : {"traversals", "all"}
        ``traversals`` (default, the authors' train sets: Lyft 11,873, nuScenes 3,985
        frames): ImageSets/train.txt lists only the train keyframes that
        ``traversals.jsonl`` indexes; ``all``: every train keyframe. Either way every
        train frame stays a traversal candidate.

    Returns
    -------
    Path of DATA.
    """
    out = Path(out)
    traversal.check("convert")
    for name, value in (("test_frames", test_frames), ("train_frames", train_frames)):
        if value not in ("all", "traversals"):
            raise ConfigError(f"The '{name}' parameter of convert must be one of ('all', 'traversals'). "
                              f"Got {value!r} instead.")
    if axis not in ("x", "y"):
        raise ConfigError(f"The 'axis' parameter of convert must be one of ('x', 'y'). Got {axis!r} instead.")
    if not jobs:
        raise DataError("no LiDAR frames to convert (check the location / scene filters)")
    if cutoff != "auto" and test_share is not None:
        raise ConfigError("The 'test_share' parameter of convert only applies with cutoff='auto'. "
                          f"Got test_share={test_share!r} with cutoff={cutoff!r}.")
    col = 0 if axis == "x" else 1
    by_seq: dict = {}
    for j in jobs:
        by_seq.setdefault(j.sequence, []).append(ego_xy(j)[col])  # the ego position, as the authors
    split = split_sequences({s: np.array(v) for s, v in by_seq.items()}, cutoff, axis=axis,
                            test_share=test_share)
    kept = [j for j in jobs if split.assignment[j.sequence] != "dropped"]
    kept.sort(key=lambda j: (j.sequence, j.timestamp, j.tokens.get("lidar", "")))
    width = max(6, len(str(len(kept) - 1)))
    truncated = []
    for i, j in enumerate(kept):
        j.id = f"{i:0{width}d}"
        j.split = split.assignment[j.sequence]
        j.fov_rule = label_2_rule
        try:
            n, extra = source_points(j.lidar_path)
        except FileNotFoundError:
            raise DataError(f"frame {j.id} (sequence {j.sequence}, lidar token "
                            f"{j.tokens.get('lidar')}): lidar file is missing: {j.lidar_path}") from None
        if extra:
            if j.reader != "lyft":
                raise ContractError(f"frame {j.id}: size is not a multiple of 5 float32 "
                                    f"(x y z intensity ring)", j.lidar_path)
            truncated.append({"frame": j.id, "file": j.lidar_path, "dropped_bytes": int(extra)})
        j.expected_points = n
    for t in truncated:
        warnings.warn(f"{t['file']}: size is not a multiple of 5 float32; the last "
                      f"{t['dropped_bytes']} bytes (an incomplete point) are dropped (frame {t['frame']})",
                      stacklevel=3)

    plan = {"kind": PLAN_KIND, "converter_version": CONVERTER_VERSION, "source": source, "version": version,
            "split": {"axis": axis, "cutoff": split.cutoff}, "traversal": traversal.to_dict(),
            "label_2_rule": label_2_rule, "test_frames": test_frames, "train_frames": train_frames,
            "frames": hashlib.sha256(json.dumps(
                [[j.id, j.tokens.get("lidar"), j.lidar_path, j.plane_z_max] for j in kept]).encode()
            ).hexdigest()}
    _prepare_out(out, plan, overwrite)
    _forget_changed_sources(out, kept)
    remove_stale_tmp(out)
    summaries = map_frames(partial(convert_frame, root=str(out)), kept, workers=workers,
                           executor=executor, ray_address=ray_address, desc=f"convert {source}",
                           progress=progress)

    rows = [{"id": j.id, "sequence": j.sequence, "timestamp": j.timestamp, "tokens": j.tokens,
             "xy": [float(j.pose[0, 3]), float(j.pose[1, 3])], "ego_xy": [float(v) for v in ego_xy(j)],
             "yaw": heading(j.pose),
             "split": j.split, "image_size": [int(j.image_size[0]), int(j.image_size[1])],
             "keyframe": bool(j.keyframe)} for j in kept]
    write_jsonl(out / "frames.jsonl", rows)
    ids = {s: [j.id for j in kept if j.split == s and j.keyframe] for s in ("train", "test")}
    keyframes = {s: len(v) for s, v in ids.items()}
    if test_frames == "traversals":
        indexed = {r["frame"] for r in traversal_rows(kept, traversal, "test")}
        ids["test"] = [i for i in ids["test"] if i in indexed]
    index_rows = traversal_rows(kept, traversal)
    if train_frames == "traversals":
        indexed = {r["frame"] for r in index_rows}
        ids["train"] = [i for i in ids["train"] if i in indexed]
    for name, key in (("train", "train"), ("test", "test"), ("val", "test")):
        write_text(out / "ImageSets" / f"{name}.txt", "".join(i + "\n" for i in ids[key]))
    write_view(out)  # DATA/openpcdet: what OpenPCDet's KITTI loader reads (see openpcdet_view.py)
    write_jsonl(out / "traversals.jsonl", index_rows)
    meta = _meta(kept, summaries, split, plan, class_map, traversal, index_rows, truncated)
    for s in ("train", "test"):
        meta["counts"]["frames"][s] = len(ids[s])
        meta["counts"]["frames"][f"{s}_without_traversals"] = keyframes[s] - len(ids[s])
    meta.update({"dataset": dataset or source, "protocol": protocol or f"modest-{source}",
                 "label_2_rule": label_2_rule, "test_frames": test_frames, "train_frames": train_frames})
    meta.update(extra_meta or {})
    # Run bookkeeping stays out of meta.json: everything downstream (PP manifest, seeds,
    # selftrain's DONE) hashes meta.json, so a no-op rerun must leave it byte-identical.
    write_json(out / LAST_RUN_FILE, {"frames": len(kept), "resumed_frames": sum(s["skipped"] for s in summaries)})
    write_json(out / "meta.json", meta)
    return out


def ego_xy(job) -> tuple:
    """World BEV position of the ego vehicle (the LiDAR's when the adapter gave none)."""
    return tuple(job.ego_xy) if job.ego_xy is not None else (job.pose[0, 3], job.pose[1, 3])


def traversal_rows(kept: list, traversal: TraversalParams, split: str = "train") -> list:
    """traversals.jsonl rows: the split's keyframes as origins, every frame of the split
    (sweeps included) as candidate. Positions are the ego's and the forward vector the
    first row of the ego rotation, as the authors' ``oxts`` files give them."""
    frames = [j for j in kept if j.split == split]
    if not frames:
        return []
    xy = np.array([ego_xy(j) for j in frames], np.float64)
    forward = np.array([j.pose[0, :3] for j in frames])  # ego axes: the ego rotation's row 0
    seq = np.array([j.sequence for j in frames])
    ts = np.array([j.timestamp for j in frames], np.float64)
    origins = np.array([i for i, j in enumerate(frames) if j.keyframe], np.int64)
    index = build_traversal_index(xy, forward, seq, ts, origins, traversal)
    return [{"frame": frames[o].id,
             "traversals": [{"sequence": str(s), "frames": [frames[f].id for f in fr]} for s, fr in trav]}
            for o, trav in index.items()]


def _prepare_out(out: Path, plan: dict, overwrite: bool) -> None:
    plan_path = out / PLAN_FILE
    # ours only when the plan convert writes first says so (a meta.json alone proves nothing)
    if check_replaceable(out, PLAN_KIND, PLAN_FILE, what="converted dataset", legacy=_legacy_plan):
        if json.loads(plan_path.read_text()) == plan and not overwrite:
            return  # resume
        if not overwrite:
            raise ConfigError(f"{out}: holds a conversion with other parameters or inputs; "
                              f"pass --overwrite to replace it")
        shutil.rmtree(out)
    write_json(out / PLAN_FILE, plan)


def _legacy_plan(obj: dict) -> bool:
    # plans of converter version 1 had no kind; these fields are the converter's own
    return {"converter_version", "source", "split", "traversal", "frames"} <= set(obj)


def _source_stat(job) -> list:
    out = []
    for p in (job.lidar_path, job.image_path):
        st = os.stat(p) if p and os.path.isfile(p) else None
        out.append(None if st is None else [st.st_size, st.st_mtime_ns])
    return out


def _forget_changed_sources(out: Path, kept: list) -> None:
    """Un-finish the frames whose source lidar or image changed (size or mtime) since they
    were converted, so that resuming reconverts them; then record the current stats."""
    old = read_json_if_exists(out / SOURCES_FILE) or {}
    now = {j.id: _source_stat(j) for j in kept}
    for j in kept:
        if old.get(j.id) != now[j.id]:
            frame_paths(out, j)["velodyne"].unlink(missing_ok=True)  # the completion mark
    write_json(out / SOURCES_FILE, now)


LAST_RUN_FILE = ".convert_last_run.json"


def _meta(kept, summaries, split, plan, class_map, traversal, index_rows, truncated) -> dict:
    gt = {kind: {c: 0 for c in GT_CLASSES} for kind in ("label_2", "label_full")}
    images, planes = {}, 0
    for s in summaries:
        planes += bool(s.get("plane"))
        if s.get("image"):
            images[s["image"]] = images.get(s["image"], 0) + 1
        for kind in gt:
            for c, n in s.get(kind, {}).items():
                gt[kind][c] += n
    key = {s: [j for j in kept if j.split == s and j.keyframe] for s in ("train", "test")}
    return {
        "source": plan["source"],
        "version": plan["version"],
        "converter": "modest_bench.converters",
        "converter_version": CONVERTER_VERSION,
        "modest_bench_version": __version__,
        "lidar_frame": "origin at the LiDAR sensor, ego axes (x forward, y left, z up)",
        "split": split.to_dict(),
        "class_map": dict(class_map),
        "classes": list(GT_CLASSES),
        "counts": {
            "frames": {"train": len(key["train"]), "test": len(key["test"]),
                       "sweeps": sum(1 for j in kept if not j.keyframe), "total": len(kept)},
            "sequences": {"train": len(split.sequences("train")), "test": len(split.sequences("test")),
                          "dropped": len(split.sequences("dropped"))},
            "gt": gt,
            "traversal_frames": len(index_rows),
            "images": images,
            "planes": planes,
        },
        "traversal": traversal.to_dict(),
        "window": [float(traversal.window[0]), float(traversal.window[1])],
        "step": float(traversal.step),
        "dropped_sequences": split.sequences("dropped"),
        "truncated_lidar": truncated,
    }
