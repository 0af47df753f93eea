"""A KITTI object-detection folder -> the converted-dataset layout (Table 3, "Sup. (KITTI)").

KITTI is already in KITTI format; importing it gives it the rest of DATA's contract so
that ``eval``, ``train`` and ``predict`` take it like a converted Lyft or nuScenes set:
a detector trained on Lyft is tested on KITTI, and one trained on KITTI's labels is
tested on Lyft. What the import does:

* frames: those of the split lists (``RAW/ImageSets/train.txt`` and ``val.txt``, the
  OpenPCDet layout, unless ``train_list`` / ``test_list`` are given; ``val`` becomes
  ``test``), ids kept as they are; without lists every labelled frame is ``test``;
* ``velodyne``, ``calib``, ``image_2``: KITTI's own, checked and copied;
* ``label_2``: KITTI's labels with types grouped as DESIGN.md's GT classes
  (:data:`KITTI_CLASSES`; Misc and DontCare stay out), every other field as KITTI has it;
  ``label_full`` is the same file (KITTI labels only what the camera sees);
* ``pose``: the identity (KITTI object frames have no pose), ``traversals.jsonl`` empty
  (no repeated traversals: no PP score and no seeds on KITTI);
* ``meta.json``: ``"dataset": "kitti"``, ``"protocol": "kitti"``.

Every input is checked before anything is written; a bad file stops the import with its
name and line.
"""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path

import numpy as np

from modest_bench import __version__
from modest_bench.errors import ConfigError, ContractError, DataError
from modest_bench.executors import map_frames
from modest_bench.io_utils import write_bytes, write_json, write_jsonl, write_text
from modest_bench.kitti import (FRAME_ID_RE, GT_CLASSES, parse_label_lines, read_calib, write_calib,
                                write_labels, write_pose)

from .common import _prepare_out
from .kitti_writer import remove_stale_tmp

CONVERTER_VERSION = "1"

#: KITTI type -> grouped GT class (the ``kitti`` protocol pools the same seven types)
KITTI_CLASSES = {"Car": "Car", "Van": "Car", "Truck": "Truck", "Tram": "Truck",
                 "Pedestrian": "Pedestrian", "Person_sitting": "Pedestrian", "Cyclist": "Cyclist"}


def _read_list(path: Path) -> list[str]:
    if not path.is_file():
        raise ConfigError(f"{path}: no such split list")
    ids = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        fid = line.strip()
        if not fid:
            continue
        if not FRAME_ID_RE.match(fid):
            raise ContractError(f"bad frame id {fid!r}", path, lineno)
        ids.append(fid)
    return ids


def kitti_splits(raw: Path, train_list=None, test_list=None) -> dict:
    """frame id -> "train" | "test" (see the module docstring)."""
    sets = raw / "ImageSets"
    if train_list is None and test_list is None and (sets / "val.txt").is_file():
        train_list = sets / "train.txt" if (sets / "train.txt").is_file() else None
        test_list = sets / "val.txt"
    split = {}
    if train_list is None and test_list is None:
        folder = raw / "training" / "label_2"
        if not folder.is_dir():
            raise ConfigError(f"{raw}: no training/label_2 folder (is it a KITTI object root?)")
        return {p.stem: "test" for p in sorted(folder.glob("*.txt"))}
    for name, lst in (("train", train_list), ("test", test_list)):
        for fid in _read_list(Path(lst)) if lst is not None else []:
            if split.setdefault(fid, name) != name:
                raise DataError(f"frame {fid} is in both the train and the test list")
    return split


def _labels(path: Path):
    """KITTI label file -> Labels of the mobile types, grouped."""
    if not path.is_file():
        raise ContractError("label file is missing", path)
    with open(path) as f:
        labels = parse_label_lines(f, path, types=set(KITTI_CLASSES))
    labels.type = np.array([KITTI_CLASSES[t] for t in labels.type], dtype=object)
    return labels


def _check(raw: Path, fid: str) -> dict:
    training = raw / "training"
    velo = training / "velodyne" / f"{fid}.bin"
    if not velo.is_file():
        raise ContractError(f"frame {fid}: velodyne scan is missing", velo)
    if os.path.getsize(velo) % 16:
        raise ContractError(f"frame {fid}: size is not a multiple of 4 float32 (x y z intensity)", velo)
    calib = read_calib(training / "calib" / f"{fid}.txt")
    labels = _labels(training / "label_2" / f"{fid}.txt")
    image = training / "image_2" / f"{fid}.png"
    if image.is_file():
        from PIL import Image

        try:
            with Image.open(image) as im:
                size = im.size
        except OSError as e:
            raise ContractError(f"frame {fid}: not a readable image ({e})", image) from None
    else:
        size = (int(round(2 * calib.P2[0, 2])), int(round(2 * calib.P2[1, 2])))  # about the principal point
    return {"id": fid, "velodyne": str(velo), "calib": calib, "labels": labels,
            "image": str(image) if image.is_file() else None, "image_size": size}


def _write_frame(item: dict, root: str) -> dict:
    from .kitti_writer import blank_png

    training = Path(root) / "training"
    fid = item["id"]
    pts = np.fromfile(item["velodyne"], np.float32).reshape(-1, 4)
    if not np.all(np.isfinite(pts[:, :3])):
        bad = int(np.flatnonzero(~np.all(np.isfinite(pts[:, :3]), axis=1))[0])
        raise ContractError(f"frame {fid}: point {bad} has non-finite coordinates", item["velodyne"])
    write_calib(training / "calib" / f"{fid}.txt", item["calib"])
    write_pose(training / "pose" / f"{fid}.txt", np.eye(4))
    write_labels(training / "label_2" / f"{fid}.txt", item["labels"])
    write_labels(training / "label_full" / f"{fid}.txt", item["labels"])
    img = Path(item["image"]).read_bytes() if item["image"] else blank_png(*item["image_size"])
    write_bytes(training / "image_2" / f"{fid}.png", img)
    write_bytes(training / "velodyne" / f"{fid}.bin", pts.tobytes())  # last: the completion mark
    return {c: int(np.sum(item["labels"].type == c)) for c in GT_CLASSES}


def convert_kitti(raw, out, *, train_list=None, test_list=None, workers=None, executor="local",
                  ray_address=None, overwrite=False, progress=True) -> Path:
    """Import a KITTI object-detection folder as a converted dataset.

    Parameters
    ----------
    raw : path
        The KITTI object root (``training/{velodyne,calib,label_2,image_2}``, optional
        ``ImageSets/``).
    out : path
        The DATA folder to write.
    train_list, test_list : path, optional
        Files of frame ids, one a line; default ``RAW/ImageSets/train.txt`` and
        ``val.txt`` when ``val.txt`` exists, else every labelled frame in test.
    overwrite : bool
        Rebuild ``out`` from scratch.

    Returns
    -------
    Path of the DATA folder.
    """
    raw, out = Path(raw), Path(out)
    if not raw.is_dir():
        raise ConfigError(f"--raw {raw}: no such folder")
    split = kitti_splits(raw, train_list, test_list)
    if not split:
        raise DataError(f"{raw}: no frame to import")
    items = [_check(raw, fid) for fid in sorted(split)]  # every input checked before writing
    plan = {"converter": "kitti", "converter_version": CONVERTER_VERSION, "raw": str(raw.resolve()),
            "split": [[k, v] for k, v in sorted(split.items())]}
    _prepare_out(out, plan, overwrite)
    remove_stale_tmp(out)
    counts = map_frames(partial(_write_frame, root=str(out)), items, workers=workers, executor=executor,
                        ray_address=ray_address, desc="import kitti", progress=progress)
    rows = [{"id": it["id"], "sequence": it["id"], "timestamp": 0.0, "tokens": {"kitti": it["id"]},
             "xy": [0.0, 0.0], "ego_xy": [0.0, 0.0], "yaw": 0.0, "split": split[it["id"]],
             "image_size": [int(it["image_size"][0]), int(it["image_size"][1])], "keyframe": True}
            for it in items]
    write_jsonl(out / "frames.jsonl", rows)
    ids = {s: [it["id"] for it in items if split[it["id"]] == s] for s in ("train", "test")}
    for name, key in (("train", "train"), ("test", "test"), ("val", "test")):
        write_text(out / "ImageSets" / f"{name}.txt", "".join(i + "\n" for i in ids[key]))
    write_jsonl(out / "traversals.jsonl", [])
    gt = {c: sum(n[c] for n in counts) for c in GT_CLASSES}
    meta = {
        "dataset": "kitti", "protocol": "kitti", "source": "kitti", "version": "object",
        "converter": "modest_bench.converters.kitti_object", "converter_version": CONVERTER_VERSION,
        "modest_bench_version": __version__, "raw": str(raw.resolve()),
        "lidar_frame": "KITTI velodyne (x forward, y left, z up), as KITTI gives it",
        "split": {"rule": "lists", "train_list": str(train_list) if train_list else None,
                  "test_list": str(test_list) if test_list else None},
        "class_map": dict(KITTI_CLASSES), "classes": list(GT_CLASSES),
        "counts": {"frames": {"train": len(ids["train"]), "test": len(ids["test"]), "sweeps": 0,
                              "total": len(items)},
                   "sequences": {"train": len(ids["train"]), "test": len(ids["test"]), "dropped": 0},
                   "gt": {"label_2": gt, "label_full": dict(gt)}, "traversal_frames": 0,
                   "images": {"copied": sum(1 for it in items if it["image"]),
                              "blank": sum(1 for it in items if not it["image"])}},
        "pose": "identity (KITTI object frames have no pose)",
        "traversal": None,
    }
    write_json(out / "meta.json", meta)
    return out
