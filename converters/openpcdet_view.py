"""``DATA/openpcdet/``: the converted set as OpenPCDet's KITTI loader reads it.

DATA keeps modest-bench's meaning (``test.txt`` is the geographic test split, an empty
label file means "no objects"); three habits of OpenPCDet's ``KittiDataset`` need a view:

- ``create_kitti_infos`` also builds infos for the split ``test`` and reads its frames
  from ``testing/``: the view's ``testing/`` links to the same folders as ``training/``;
- upstream's label reader fails on an empty label file (``np.concatenate`` of nothing):
  a frame without GT in view gets one KITTI ``DontCare`` line, as KITTI's own frames
  without objects have (OpenPCDet drops DontCare everywhere);
- road-plane GT sampling needs ``planes/ID.txt`` for every frame: a frame whose fit
  failed gets the plane of the nearest fitted frame of its sequence, moved into its
  own camera frame (the authors' RANSAC.py falls back to a fixed plane instead).

Everything else is a relative link into ``DATA/training``, so DATA can be moved. The
view is rewritten in place (OpenPCDet writes its infos and ``gt_database/`` beside it).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from modest_bench.io_utils import write_text

VIEW = "openpcdet"
#: KITTI's line for a region without objects (2D box, no 3D box)
DONTCARE = "DontCare -1 -1 -10 0 0 1 1 -1 -1 -1 -1000 -1000 -1000 -10\n"
LINKED = ("velodyne", "calib", "image_2")


def link(path: Path, target: str) -> None:
    """Make ``path`` a symlink to ``target`` (replacing whatever is there, atomically)."""
    if path.is_symlink() and os.readlink(path) == target:
        return
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)  # a copy that followed the links (shutil.copytree's default)
    tmp = path.with_name(f".{path.name}.link")
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, path)


def _write(path: Path, text: str) -> None:
    """Write ``text`` unless the file holds it already (a resumed conversion touches nothing)."""
    if path.is_symlink():
        path.unlink()
    elif path.is_file() and path.read_text() == text:
        return
    write_text(path, text)


def _has_objects(path: Path) -> bool:
    return any(line.strip() for line in path.read_text().splitlines())


def fill_planes(ids, frames: dict, planes_dir: Path, calib_dir: Path) -> dict:
    """``{id: plane text or None}`` for every id: None where ``planes_dir/ID.txt`` exists,
    else the nearest fitted frame's plane (same sequence first, then any) in this
    frame's camera frame. ``frames``: id -> (sequence, timestamp). Empty when no frame
    has a plane."""
    from modest_bench.kitti import read_calib
    from modest_bench.reference.ground import plane_from_camera, plane_to_camera

    fitted = [i for i in ids if (planes_dir / f"{i}.txt").is_file()]
    if not fitted:
        return {}
    out = {}
    for i in ids:
        if i in fitted:
            out[i] = None
            continue
        seq, t = frames[i]
        near = min(fitted, key=lambda f: (frames[f][0] != seq, abs(frames[f][1] - t)))
        rect = [float(v) for v in (planes_dir / f"{near}.txt").read_text().splitlines()[3].split()]
        lidar = plane_from_camera(rect, read_calib(calib_dir / f"{near}.txt"))
        plane = plane_to_camera(lidar, read_calib(calib_dir / f"{i}.txt"))
        out[i] = "# Plane\nWidth 4\nHeight 1\n" + " ".join(repr(float(v)) for v in plane) + "\n"
    return out


def write_view(data, splits: dict | None = None, dest=None, label_text=None) -> Path:
    """Write (or refresh) the OpenPCDet view of DATA; returns its folder.

    splits : {"train": ids, "val": ids, "test": ids}; default DATA's ImageSets with
        ``val`` and ``test`` both the test split.
    dest : the view folder (default ``DATA/openpcdet``).
    label_text : callable id -> KITTI label text, or None: links to DATA's ``label_2``.
        Either way a frame without an object gets the DontCare line.
    """
    data = Path(data).resolve()
    dest = Path(dest) if dest is not None else data / VIEW
    if splits is None:
        read = lambda n: (data / "ImageSets" / f"{n}.txt").read_text().split()  # noqa: E731
        splits = {"train": read("train"), "val": read("test"), "test": read("test")}
    ids = list(dict.fromkeys(i for s in ("train", "val", "test") for i in splits.get(s, [])))
    src = data / "training"
    up = os.path.relpath(src, dest / "training")  # "../../training" inside DATA
    for name in ("train", "val", "test"):
        _write(dest / "ImageSets" / f"{name}.txt", "".join(i + "\n" for i in splits.get(name, [])))
    for split_dir in ("training", "testing"):
        (dest / split_dir).mkdir(parents=True, exist_ok=True)
        for kind in LINKED:
            link(dest / split_dir / kind, f"{up}/{kind}")
    labels = dest / "training" / "label_2"
    labels.mkdir(exist_ok=True)
    for i in ids:
        path = labels / f"{i}.txt"
        text = label_text(i) if label_text is not None else None
        if text is None and _has_objects(src / "label_2" / f"{i}.txt"):
            link(path, f"../{up}/label_2/{i}.txt")
        else:
            _write(path, text if text and text.strip() else DONTCARE)
    _prune(labels, ids)
    if (src / "planes").is_dir():
        frames = {i: (None, float(k)) for k, i in enumerate(sorted(ids))}  # no frames.jsonl: id order
        if (data / "frames.jsonl").is_file():
            rows = [json.loads(line) for line in (data / "frames.jsonl").read_text().splitlines() if line.strip()]
            frames.update({r["id"]: (r["sequence"], float(r["timestamp"])) for r in rows if r["id"] in frames})
        filled = fill_planes(ids, frames, src / "planes", src / "calib")
        planes = dest / "training" / "planes"
        if filled:
            planes.mkdir(exist_ok=True)
            for i, text in filled.items():
                path = planes / f"{i}.txt"
                if text is None:
                    link(path, f"../{up}/planes/{i}.txt")
                else:
                    _write(path, text)
            _prune(planes, ids)
    return dest


def _prune(folder: Path, ids) -> None:
    keep = {f"{i}.txt" for i in ids}
    for p in folder.iterdir():
        if p.name not in keep and (p.is_symlink() or p.is_file()):
            p.unlink()


def planes_complete(view) -> bool:
    """Every frame of the view's ImageSets has a road plane (what road-plane GT sampling needs)."""
    view = Path(view)
    ids = {i for n in ("train", "val", "test") for i in (view / "ImageSets" / f"{n}.txt").read_text().split()}
    return bool(ids) and all((view / "training" / "planes" / f"{i}.txt").exists() for i in ids)
