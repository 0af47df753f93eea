"""The 13 JSON tables shared by the Lyft Level 5 and nuScenes schemas.

Both datasets use the same relational schema (scene -> sample -> sample_data /
sample_annotation, instance tracks, ego_pose, calibrated_sensor, log, map); what differs
is names, file layout and a few fields, supplied by a :class:`FormatSpec` (``lyft.py``,
``nuscenes.py``). Tokens are hashes of (seed, format, record key), so the same seed gives
byte-identical tables.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .camera import CAMERA
from .poses import matrix_to_quat, yaw_quat


@dataclass(frozen=True)
class FormatSpec:
    """What one dataset format names and places differently."""

    name: str
    tables_dir: str
    categories: tuple            # ((name, description), ...) of the category table
    category_of: dict            # synth category -> dataset category name (absent: not annotated)
    attributes: tuple            # names of the attribute table
    attribute_of: Callable       # (synth category, moving: bool, parked: bool) -> attribute name
    visibility_token: str        # written into every annotation
    lidar_fileformat: str
    camera_fileformat: str
    lidar_file: Callable         # (log_name, timestamp, keyframe) -> relative path
    camera_file: Callable        # (log_name, timestamp) -> relative path
    map_file: Callable           # (map token) -> relative path
    log_record: Callable         # (seq, log_name) -> dict without token
    log_name: Callable           # (seq, first timestamp us) -> str
    scene_name: Callable         # (seq, first ts, last ts) -> str


VISIBILITY = [{"description": "visibility of whole object is between 0 and 40%", "token": "1", "level": "v0-40"},
              {"description": "visibility of whole object is between 40 and 60%", "token": "2", "level": "v40-60"},
              {"description": "visibility of whole object is between 60 and 80%", "token": "3", "level": "v60-80"},
              {"description": "visibility of whole object is between 80 and 100%", "token": "4", "level": "v80-100"}]


class Tokens:
    """Deterministic 32-hex-digit tokens from a record's key."""

    def __init__(self, seed: int, fmt: str):
        self.prefix = f"modest-bench-synth|{seed}|{fmt}|"

    def __call__(self, *key) -> str:
        return hashlib.sha1((self.prefix + "|".join(map(str, key))).encode()).hexdigest()[:32]


def _link(records):
    for i, r in enumerate(records):
        r["prev"] = records[i - 1]["token"] if i > 0 else ""
        r["next"] = records[i + 1]["token"] if i + 1 < len(records) else ""


def build_tables(plan, spec: FormatSpec, results) -> tuple:
    """All 13 tables of a planned and rendered dataset.

    Parameters
    ----------
    plan : scenario.Plan
    spec : FormatSpec
    results : list (one per sequence) of (candidate actor indices per scan,
        [(n_points, counts), ...]); candidates are the objects within annotate_range

    Returns
    -------
    tables : dict name -> list of records
    stats : dict of counts (annotations, instances, points ...)
    """
    tok = Tokens(plan.seed, plan.fmt)
    cfg = plan.cfg
    t = {name: [] for name in ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
                               "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    t["visibility"] = [dict(v) for v in VISIBILITY]
    cat_token = {name: tok("category", name) for name, _ in spec.categories}
    t["category"] = [{"token": cat_token[n], "name": n, "description": d} for n, d in spec.categories]
    attr_token = {name: tok("attribute", name) for name in spec.attributes}
    t["attribute"] = [{"token": attr_token[n], "name": n, "description": ""} for n in spec.attributes]
    lidar_sensor, cam_sensor = tok("sensor", "LIDAR_TOP"), tok("sensor", "CAM_FRONT")
    t["sensor"] = [{"token": lidar_sensor, "channel": "LIDAR_TOP", "modality": "lidar"},
                   {"token": cam_sensor, "channel": "CAM_FRONT", "modality": "camera"}]
    map_token = tok("map")
    cam = CAMERA[plan.fmt]
    n_points = 0
    n_ann_points = []
    for seq, (actor_index, frame_results) in zip(plan.sequences, results):
        d = plan.districts[seq.district]
        ox, oy = float(d.origin[0]), float(d.origin[1])
        log_name = spec.log_name(seq, seq.scans[0].timestamp)
        log_token = tok("log", seq.index)
        t["log"].append({"token": log_token, **spec.log_record(seq, log_name)})
        scene_token = tok("scene", seq.index)
        cs_lidar, cs_cam = tok("calibrated_sensor", seq.index, "LIDAR_TOP"), tok("calibrated_sensor", seq.index, "CAM_FRONT")
        m = cfg.lidar_mount(plan.fmt)
        t["calibrated_sensor"] += [
            {"token": cs_lidar, "sensor_token": lidar_sensor, "translation": list(m["translation"]),
             "rotation": list(m["rotation"]), "camera_intrinsic": []},
            {"token": cs_cam, "sensor_token": cam_sensor, "translation": list(cam["translation"]),
             "rotation": list(cam["rotation"]), "camera_intrinsic": [list(r) for r in cam["camera_intrinsic"]]}]
        keyframes = [sc for sc in seq.scans if sc.keyframe]
        samples = [{"token": tok("sample", seq.index, sc.index), "timestamp": sc.timestamp,
                    "scene_token": scene_token} for sc in keyframes]
        _link(samples)
        t["sample"] += samples
        sample_of = {sc.index: s["token"] for sc, s in zip(keyframes, samples)}
        lidar_sd, cam_sd = [], []
        # a sweep belongs to the sample of the next keyframe (nuScenes interpolates its
        # boxes between that sample and the previous one)
        owner, next_sample = {}, None
        for sc in reversed(seq.scans):
            if sc.keyframe:
                next_sample = sample_of[sc.index]
            owner[sc.index] = next_sample
        for sc, (npts, _) in zip(seq.scans, frame_results):
            n_points += npts
            ego_token = tok("ego_pose", seq.index, sc.index)
            pose = sc.ego_written
            t["ego_pose"].append({"token": ego_token, "timestamp": sc.timestamp,
                                  "rotation": [float(v) for v in matrix_to_quat(pose[:3, :3])],
                                  "translation": [float(pose[0, 3]) + ox, float(pose[1, 3]) + oy, float(pose[2, 3])]})
            lidar_sd.append({"token": tok("sample_data", seq.index, sc.index, "LIDAR_TOP"),
                             "sample_token": owner[sc.index], "ego_pose_token": ego_token,
                             "calibrated_sensor_token": cs_lidar, "timestamp": sc.timestamp,
                             "fileformat": spec.lidar_fileformat, "is_key_frame": sc.keyframe,
                             "height": 0, "width": 0, "filename": spec.lidar_file(log_name, sc.timestamp, sc.keyframe)})
            if sc.keyframe:
                cam_sd.append({"token": tok("sample_data", seq.index, sc.index, "CAM_FRONT"),
                               "sample_token": owner[sc.index], "ego_pose_token": ego_token,
                               "calibrated_sensor_token": cs_cam, "timestamp": sc.timestamp,
                               "fileformat": spec.camera_fileformat, "is_key_frame": True,
                               "height": cam["size"][1], "width": cam["size"][0],
                               "filename": spec.camera_file(log_name, sc.timestamp)})
        _link(lidar_sd)
        _link(cam_sd)
        t["sample_data"] += lidar_sd + cam_sd
        # annotations: objects within range hit by enough points, at their keyframe poses
        a = seq.actors
        tracks = {}
        for sc, near, (_, counts) in zip(seq.scans, actor_index, frame_results):
            if not sc.keyframe:
                continue
            x, y, z, yaw = a.poses(d, sc.t)
            # annotators label boxes on the scan, so a box carries the logged pose's error
            # like the scan's points do: world box = logged pose o true pose^-1 o true box
            fix = sc.ego_written @ np.linalg.inv(sc.ego_true)
            centre = np.stack([x, y, z + a.size[:, 2] / 2], 1) @ fix[:3, :3].T + fix[:3, 3]
            yaw = yaw + np.arctan2(fix[1, 0], fix[0, 0])
            for j, k in enumerate(near):
                if counts[j] < cfg.min_annotation_points or a.category[k] not in spec.category_of:
                    continue  # unseen, or clutter this dataset's taxonomy does not label
                l, w, h = (float(v) for v in a.size[k])
                moving = a.speed[k] > 0
                attr = spec.attribute_of(a.category[k], moving, not moving and a.category[k] != "pedestrian")
                rec = {"token": tok("sample_annotation", seq.index, sc.index, int(k)),
                       "sample_token": sample_of[sc.index], "instance_token": tok("instance", seq.index, int(k)),
                       "visibility_token": spec.visibility_token,
                       "attribute_tokens": [attr_token[attr]] if attr else [],
                       "translation": [float(centre[k, 0]) + ox, float(centre[k, 1]) + oy, float(centre[k, 2])],
                       "size": [w, l, h], "rotation": yaw_quat(float(yaw[k])),
                       "num_lidar_pts": int(counts[j]), "num_radar_pts": 0}
                tracks.setdefault(int(k), []).append(rec)
                n_ann_points.append(int(counts[j]))
        for k in sorted(tracks):
            recs = tracks[k]
            _link(recs)
            t["sample_annotation"] += recs
            t["instance"].append({"token": tok("instance", seq.index, k),
                                  "category_token": cat_token[spec.category_of[a.category[k]]],
                                  "nbr_annotations": len(recs), "first_annotation_token": recs[0]["token"],
                                  "last_annotation_token": recs[-1]["token"]})
        t["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": len(samples),
                           "first_sample_token": samples[0]["token"], "last_sample_token": samples[-1]["token"],
                           "name": spec.scene_name(seq, seq.scans[0].timestamp, seq.scans[-1].timestamp),
                           "description": f"synthetic drive: district {seq.district}, route {seq.route}, "
                                          f"{'forward' if seq.direction > 0 else 'reverse'}, day {seq.day}"})
    t["map"] = [{"token": map_token, "log_tokens": [r["token"] for r in t["log"]], "category": "semantic_prior",
                 "filename": spec.map_file(map_token)}]
    stats = {"sequences": len(plan.sequences), "samples": len(t["sample"]),
             "lidar_scans": sum(len(s.scans) for s in plan.sequences),
             "sweeps": sum(1 for s in plan.sequences for sc in s.scans if not sc.keyframe),
             "annotations": len(t["sample_annotation"]), "instances": len(t["instance"]), "points": n_points,
             "median_points_per_annotation": float(np.median(n_ann_points)) if n_ann_points else 0.0}
    return t, stats

