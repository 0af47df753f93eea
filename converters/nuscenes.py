"""nuScenes -> KITTI format, through ``nuscenes-devkit``.

Scenes of one location (``boston-seaport`` by default, as the paper) are converted:
every LIDAR_TOP keyframe with its annotations (the labelled frames of ImageSets), and,
unless ``sweeps=False``, the 20 Hz sweeps between them (velodyne, pose, calib only;
``keyframe: false`` in frames.jsonl, in no ImageSet) so that the traversal index and
the PP score can aggregate them. The default split is world x < 1500 m train.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np

from modest_bench.errors import ConfigError, ContractError, DataError

from .common import (NUSCENES_CLASSES, camera_calib, collect_annotations, lidar_frame, nuscenes_class, raw_file,
                     run_conversion, table_error)
from .kitti_writer import FrameJob
from .lyft import TABLES
from .traversals import TraversalParams

LIDAR_Z_MAX = -1.3  # ground-plane candidates (PROTOCOL.md, nuScenes)


def find_version(raw: Path, version=None) -> str:
    """``version`` if given, else the one ``v1.0-*`` folder of RAW."""
    if version is not None:
        if not (raw / version).is_dir():
            raise ConfigError(f"--version {version}: {raw / version} is not a folder")
        return version
    found = sorted(d.name for d in raw.iterdir() if d.is_dir() and d.name.startswith("v1.0-"))
    if len(found) != 1:
        raise ConfigError(f"{raw}: found {len(found)} v1.0-* table folders "
                          f"({', '.join(found) or 'none'}); pass --version")
    return found[0]


def load_nuscenes(raw, version=None):
    from nuscenes.nuscenes import NuScenes

    raw = Path(raw)
    if not raw.is_dir():
        raise ConfigError(f"--raw {raw}: no such folder")
    version = find_version(raw, version)
    for t in TABLES:
        if not (raw / version / f"{t}.json").is_file():
            raise ContractError(f"table {t}.json is missing (the devkit needs all 13)",
                                raw / version / f"{t}.json")
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return NuScenes(version=version, dataroot=str(raw), verbose=False), version
    except (FileNotFoundError, KeyError, ValueError, AssertionError) as e:
        raise ContractError(f"nuscenes-devkit cannot load the tables ({type(e).__name__}: {e})",
                            raw / version) from None


def nuscenes_jobs(nusc, *, location="boston-seaport", sweeps=True, lidar="LIDAR_TOP",
                  camera="CAM_FRONT", planes=False) -> list:
    """FrameJobs of the keyframes (and sweeps) of the scenes at ``location`` (None: all)."""
    try:
        return _nuscenes_jobs(nusc, location, sweeps, lidar, camera, planes)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
        raise table_error(e, "a scene, sample or sample_data record", getattr(nusc, "table_root", None)) from None


def _nuscenes_jobs(nusc, location, sweeps, lidar, camera, planes) -> list:
    jobs = []
    by_scene: dict = {}
    for s in nusc.sample:
        by_scene.setdefault(s["scene_token"], []).append(s)
    for scene in sorted(nusc.scene, key=lambda s: s["name"]):
        log = nusc.get("log", scene["log_token"])
        if location is not None and log["location"] != location:
            continue
        samples = by_scene.get(scene["token"], [])
        if not samples:
            continue
        samples.sort(key=lambda s: s["timestamp"])
        for s in samples:
            for ch in (lidar, camera):
                if ch not in s["data"]:
                    raise DataError(f"scene {scene['name']}, sample {s['token']}: no {ch} sample_data")
        sd_tokens = [s["data"][lidar] for s in samples]
        if sweeps:
            sd_tokens = _scene_sweeps(nusc, scene, samples[0]["data"][lidar])
        for tok in sd_tokens:
            jobs.append(_job(nusc, scene, nusc.get("sample_data", tok), camera, planes))
    return jobs


def _scene_sweeps(nusc, scene, first_token) -> list:
    """Every LIDAR sample_data of the scene, in time order (keyframes included)."""
    tokens, seen = [], set()
    tok = first_token
    while tok and tok not in seen:
        seen.add(tok)
        sd = nusc.get("sample_data", tok)
        if nusc.get("sample", sd["sample_token"])["scene_token"] != scene["token"]:
            break
        tokens.append(tok)
        tok = sd["next"]
    return tokens


def _job(nusc, scene, sd, camera, planes) -> FrameJob:
    sample = nusc.get("sample", sd["sample_token"])
    cam_sd = nusc.get("sample_data", sample["data"][camera])
    lidar_cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    cam_cs = nusc.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
    ego = nusc.get("ego_pose", sd["ego_pose_token"])
    rot, pose = lidar_frame(lidar_cs, ego)
    key = bool(sd["is_key_frame"])
    # sweeps carry no annotations: only keyframes are labelled
    centre, wlh, quat, types, _ = collect_annotations(nusc.get, sample["anns"] if key else [], nuscenes_class)
    size = (int(cam_sd.get("width") or 0), int(cam_sd.get("height") or 0))
    if min(size) <= 0:
        raise DataError(f"scene {scene['name']}, sample {sample['token']}: {camera} has no width/height")
    tokens = {"scene": scene["token"], "sample": sample["token"], "lidar": sd["token"]}
    if key:
        tokens["camera"] = cam_sd["token"]
    return FrameJob(
        id="", sequence=scene["name"], timestamp=float(sd["timestamp"]), keyframe=key, tokens=tokens,
        lidar_path=raw_file(nusc.dataroot, sd["filename"], f"sample_data {sd['token']}"), reader="nuscenes",
        sensor_rotation=rot, pose=pose, calib=camera_calib(lidar_cs, cam_cs), image_size=size,
        image_path=raw_file(nusc.dataroot, cam_sd["filename"], f"sample_data {cam_sd['token']}") if key else None,
        box_centre=np.array(centre, np.float64).reshape(-1, 3),
        box_wlh=np.array(wlh, np.float64).reshape(-1, 3),
        box_rotation=np.array(quat, np.float64).reshape(-1, 4), box_type=types,
        plane_z_max=LIDAR_Z_MAX if (planes and key) else None,
        ego_xy=(float(ego["translation"][0]), float(ego["translation"][1])),
    )


def convert_nuscenes(raw, out, *, version=None, axis="x", cutoff=1500.0, test_share=None,
                     location="boston-seaport", sweeps=True, window=(0.0, 30.0), step=2.0,
                     match_radius=3.0, min_traversals=2, label_2_rule="corners-front",
                     test_frames="traversals", train_frames="traversals", lidar="LIDAR_TOP",
                     camera="CAM_FRONT", planes=False, workers=None,
                     executor="local", ray_address=None, overwrite=False, progress=True) -> Path:
    """Convert a raw nuScenes dataset to the converted-dataset layout of DESIGN.md.

    Parameters
    ----------
    raw : path
        The dataroot (holds ``v1.0-*/``, ``samples/``, ``sweeps/``, ``maps/``).
    version : str, optional
        Table folder, e.g. ``v1.0-trainval``; auto-detected when RAW holds exactly one.
    location : str or None
        Keep the scenes of this log location (None: every location).
    sweeps : bool
        Also export the non-key LiDAR sweeps for aggregation.
    label_2_rule : str
        Which GT boxes ``label_2`` keeps; default the authors' nuScenes rule
        (``corners-front``: only the corners in front of the camera are projected).
    test_frames : {"traversals", "all"}
        ``traversals`` (default, the authors' 2,324-frame test set): the test set keeps
        only keyframes with at least ``min_traversals`` traversals among the test
        sequences; ``all``: every test keyframe.
    train_frames : {"traversals", "all"}
        The same for the train set (default ``traversals``, the authors' 3,985 frames).
    Others as :func:`modest_bench.converters.lyft.convert_lyft` (window default [0, 30] m,
    split default world x < 1500 m). Classes: the devkit's ``category_to_detection_name``
    (``NUSCENES_CLASSES``).

    Returns
    -------
    Path of the DATA folder.
    """
    nusc, version = load_nuscenes(raw, version)
    jobs = nuscenes_jobs(nusc, location=location, sweeps=sweeps, lidar=lidar, camera=camera,
                         planes=planes)
    if not jobs:
        raise DataError(f"{raw}: no scene at location {location!r} (pass --location)")
    params = TraversalParams(tuple(float(v) for v in window), float(step), float(match_radius),
                             int(min_traversals))
    return run_conversion(jobs, out, source="nuscenes", version=version,
                          class_map={"detection_name": "category_to_detection_name", **NUSCENES_CLASSES},
                          axis=axis, cutoff=cutoff, test_share=test_share, traversal=params,
                          dataset="nuscenes", protocol="modest-nuscenes", label_2_rule=label_2_rule,
                          test_frames=test_frames, train_frames=train_frames,
                          extra_meta={"raw": str(Path(raw).resolve()), "location": location,
                                      "sweeps": bool(sweeps), "lidar_channel": lidar,
                                      "camera_channel": camera},
                          workers=workers, executor=executor, ray_address=ray_address,
                          overwrite=overwrite, progress=progress)
