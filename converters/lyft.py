"""Lyft Level 5 -> KITTI format, through ``lyft_dataset_sdk``.

One frame a LIDAR_TOP keyframe of every scene; ground truth from the sample's
annotations, the front camera (CAM_FRONT) for calib, FOV and image. The default split
is PROTOCOL.md's: world y < 1700 m train, >= 1700 m test.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np

from modest_bench.errors import ConfigError, ContractError, DataError

from .common import LYFT_CLASSES, camera_calib, collect_annotations, lidar_frame, raw_file, run_conversion, table_error
from .kitti_writer import FrameJob
from .traversals import TraversalParams

#: the 13 tables both SDKs need
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
          "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")

LIDAR_Z_MAX = -1.5  # ground-plane candidates (PROTOCOL.md, Lyft)


def find_json_path(raw: Path, json_path=None) -> Path:
    """The table folder: ``json_path`` if given, else the one folder of RAW (or RAW
    itself) that holds ``sample_data.json``."""
    if json_path is not None:
        p = Path(json_path)
        if not p.is_absolute() and not p.exists():
            p = raw / p
        if not p.is_dir():
            raise ConfigError(f"--json-path {json_path}: no such folder")
        return p
    found = [d for d in [raw, *sorted(x for x in raw.iterdir() if x.is_dir())]
             if (d / "sample_data.json").is_file() or (d / "scene.json").is_file()]
    if len(found) != 1:
        where = ", ".join(str(d) for d in found) or "none"
        raise ConfigError(f"{raw}: cannot tell which folder holds the Lyft tables "
                          f"(found: {where}); pass --json-path")
    return found[0]


def check_tables(json_path: Path) -> None:
    for t in TABLES:
        if not (json_path / f"{t}.json").is_file():
            raise ContractError(f"table {t}.json is missing (the SDK needs all 13)", json_path / f"{t}.json")


def load_lyft(raw, json_path=None):
    """Open a raw Lyft dataset with the SDK; bad layout -> ContractError naming the file."""
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    raw = Path(raw)
    if not raw.is_dir():
        raise ConfigError(f"--raw {raw}: no such folder")
    jp = find_json_path(raw, json_path)
    check_tables(jp)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return LyftDataset(data_path=raw, json_path=jp, verbose=False), jp
    except (FileNotFoundError, KeyError, ValueError) as e:
        raise ContractError(f"the Lyft SDK cannot load the tables ({type(e).__name__}: {e})", jp) from None


def read_sample_tokens(path) -> set:
    """The sample tokens of a ``--sample-tokens`` file: one a line, blank lines skipped."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"--sample-tokens {path}: cannot read it ({e})") from None
    tokens = {line.strip() for line in text.splitlines() if line.strip()}
    if not tokens:
        raise DataError(f"--sample-tokens {path}: no sample token in the file")
    return tokens


def lyft_jobs(ds, *, lidar="LIDAR_TOP", camera="CAM_FRONT", planes=False, sample_tokens=None) -> list:
    """One FrameJob a LiDAR keyframe of every scene (no id, no split yet); with
    ``sample_tokens`` (a set) only those samples."""
    # grouped from the sample table rather than walked along ``next``: a partial table
    # (the public sample holds one sample of a 126-sample scene) has dangling links
    tables = getattr(ds, "table_root", None) or getattr(ds, "json_path", None)
    where = "scene.json / sample.json"
    try:
        scenes = {s["token"]: s for s in ds.scene}
        jobs = []
        samples = ds.sample
        if sample_tokens is not None:
            samples = [r for r in samples if r["token"] in sample_tokens]
            if not samples:
                raise DataError("none of the --sample-tokens is a sample of this dataset")
        for sample in sorted(samples, key=lambda r: (r["timestamp"], r["token"])):
            where = f"sample {sample.get('token')!r}"
            scene = scenes.get(sample["scene_token"])
            if scene is None:
                raise DataError(f"sample {sample['token']}: its scene {sample['scene_token']} is not in scene.json")
            jobs.append(_job(ds, scene, sample, lidar, camera, planes))
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
        raise table_error(e, where, tables) from None
    return jobs


def _job(ds, scene, sample, lidar, camera, planes) -> FrameJob:
    where = f"scene {scene['name']}, sample {sample['token']}"
    for ch in (lidar, camera):
        if ch not in sample["data"]:
            raise DataError(f"{where}: no {ch} sample_data")
    sd = ds.get("sample_data", sample["data"][lidar])
    cam_sd = ds.get("sample_data", sample["data"][camera])
    lidar_cs = ds.get("calibrated_sensor", sd["calibrated_sensor_token"])
    cam_cs = ds.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
    ego = ds.get("ego_pose", sd["ego_pose_token"])
    rot, pose = lidar_frame(lidar_cs, ego)
    centre, wlh, quat, types, anns = collect_annotations(ds.get, sample["anns"], LYFT_CLASSES)
    size = (int(cam_sd.get("width") or 0), int(cam_sd.get("height") or 0))
    if min(size) <= 0:
        raise DataError(f"{where}: {camera} sample_data has no width/height")
    return FrameJob(
        id="", sequence=scene["name"], timestamp=float(sd["timestamp"]), keyframe=True,
        tokens={"scene": scene["token"], "sample": sample["token"], "lidar": sd["token"],
                "camera": cam_sd["token"]},
        lidar_path=raw_file(ds.data_path, sd["filename"], f"{where}, sample_data {sd['token']}"), reader="lyft",
        sensor_rotation=rot, pose=pose, calib=camera_calib(lidar_cs, cam_cs), image_size=size,
        image_path=raw_file(ds.data_path, cam_sd["filename"], f"{where}, sample_data {cam_sd['token']}"),
        box_centre=np.array(centre, np.float64).reshape(-1, 3),
        box_wlh=np.array(wlh, np.float64).reshape(-1, 3),
        box_rotation=np.array(quat, np.float64).reshape(-1, 4), box_type=types,
        plane_z_max=LIDAR_Z_MAX if planes else None,
        ego_xy=(float(ego["translation"][0]), float(ego["translation"][1])),
    )


def convert_lyft(raw, out, *, json_path=None, axis="y", cutoff=1700.0, test_share=None,
                 window=(0.0, 70.0), step=2.0, match_radius=3.0, min_traversals=2,
                 sample_tokens=None, label_2_rule="corners-all", test_frames="all",
                 train_frames="traversals", lidar="LIDAR_TOP", camera="CAM_FRONT", planes=False, workers=None, executor="local", ray_address=None, overwrite=False,
                 progress=True) -> Path:
    """Convert a raw Lyft Level 5 dataset to the converted-dataset layout of DESIGN.md.

    Parameters
    ----------
    raw : path
        The dataset root (``sample_data`` file names are relative to it).
    out : path
        The DATA folder to write (resumed when it holds the same conversion).
    json_path : path, optional
        The table folder; by default the one folder of RAW holding ``sample_data.json``.
    axis, cutoff, test_share
        Geographic split: world ``axis`` < ``cutoff`` (metres) train, >= test;
        ``cutoff="auto"`` picks the cutoff giving ``test_share`` of the frames to test.
    window, step, match_radius, min_traversals
        The traversal rule (metres; see ``traversals.py``).
    sample_tokens : path, optional
        A file of sample tokens, one a line: convert only those samples (the authors'
        2019 release: ``lyft_2019_train_sample_tokens.txt``). Scenes keep only their
        listed samples.
    label_2_rule : {"corners-all", "corners-front", "centre"}
        Which GT boxes ``label_2`` keeps (``converters/fov.py``; the authors' Lyft rule
        by default).
    test_frames : {"all", "traversals"}
        ``traversals``: the test set keeps only keyframes with traversals.
    train_frames : {"traversals", "all"}
        ``traversals`` (default, the authors' 11,873-frame train set): the train set keeps
        only keyframes with traversals; ``all``: every train keyframe.
    planes : bool
        Also write RANSAC ground planes (``planes/ID.txt``).
    workers, executor, ray_address
        Parallelism (``modest_bench.executors.map_frames``).
    overwrite : bool
        Rebuild ``out`` from scratch; without it a conversion with the same parameters
        resumes and one with other parameters is refused.

    Returns
    -------
    Path of the DATA folder.
    """
    ds, jp = load_lyft(raw, json_path)
    tokens = read_sample_tokens(sample_tokens) if sample_tokens is not None else None
    jobs = lyft_jobs(ds, lidar=lidar, camera=camera, planes=planes, sample_tokens=tokens)
    params = TraversalParams(tuple(float(v) for v in window), float(step), float(match_radius),
                             int(min_traversals))
    extra = {"raw": str(Path(raw).resolve()), "lidar_channel": lidar, "camera_channel": camera}
    if tokens is not None:
        extra["sample_tokens"] = {"file": str(Path(sample_tokens).resolve()), "listed": len(tokens),
                                  "found": len(jobs)}
    return run_conversion(jobs, out, source="lyft", version=jp.name, class_map=LYFT_CLASSES,
                          axis=axis, cutoff=cutoff, test_share=test_share, traversal=params,
                          dataset="lyft", protocol="modest-lyft", label_2_rule=label_2_rule,
                          test_frames=test_frames, train_frames=train_frames, extra_meta=extra,
                          workers=workers, executor=executor, ray_address=ray_address,
                          overwrite=overwrite, progress=progress)
