"""The converted dataset (``DATA/``) of DESIGN.md, read-only.

Layout::

    DATA/meta.json, DATA/frames.jsonl, DATA/traversals.jsonl
    DATA/ImageSets/{train,test,val}.txt
    DATA/training/{velodyne,label_2,label_full,calib,pose,image_2,planes}/ID.*

A ``frames.jsonl`` row: ``{"id": "000123", "sequence": "s07", "timestamp": 1.5e15,
"tokens": {...}, "xy": [x, y], "ego_xy": [x, y], "yaw": heading, "split": "train",
"image_size": [w, h], "keyframe": true}`` (``xy`` the LiDAR's world position, ``ego_xy``
the ego vehicle's, which the split and the traversal rule use).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from .errors import ContractError
from .io_utils import read_jsonl, read_text
from .kitti import GT_CLASSES, Calib, Labels, check_frame_id, read_calib, read_labels, read_pose, read_velodyne

SPLITS = ("train", "test", "val")

#: dataset identity -> evaluation protocol preset, for DATA written before meta.json
#: recorded them
PROTOCOLS = {"lyft": "modest-lyft", "nuscenes": "modest-nuscenes", "kitti": "kitti"}


def dataset_identity(meta: dict) -> tuple[str, str]:
    """(dataset, protocol) of a converted dataset's meta.json: its ``dataset`` and
    ``protocol`` fields, or, for DATA converted before they existed, the guess from
    ``source`` ("nuscenes" in it: nuScenes, else Lyft)."""
    name = meta.get("dataset")
    if not name:
        name = "nuscenes" if "nuscenes" in str(meta.get("source", "")).lower() else "lyft"
    protocol = meta.get("protocol") or PROTOCOLS.get(name, "modest-lyft")
    return str(name), str(protocol)


@dataclass(frozen=True)
class Traversal:
    sequence: str
    frames: tuple


class Dataset:
    """A converted dataset folder. Construction only checks that it looks like one."""

    def __init__(self, root):
        self.root = Path(root)
        if not (self.root / "meta.json").is_file():
            raise ContractError("not a converted dataset (no meta.json)", self.root)

    # --- tables
    @cached_property
    def meta(self) -> dict:
        try:
            return json.loads(read_text(self.root / "meta.json"))
        except json.JSONDecodeError as e:
            raise ContractError(f"not valid JSON ({e.msg})", self.root / "meta.json") from None

    @property
    def dataset(self) -> str:
        """The dataset's identity: "lyft", "nuscenes", "kitti" (:func:`dataset_identity`)."""
        return dataset_identity(self.meta)[0]

    @property
    def protocol(self) -> str:
        """The evaluation protocol preset recorded for this dataset."""
        return dataset_identity(self.meta)[1]

    @cached_property
    def frames(self) -> dict:
        """frame id -> frames.jsonl row."""
        path = self.root / "frames.jsonl"
        if not path.is_file():
            raise ContractError("frames.jsonl is missing", path)
        out = {}
        for line, r in read_jsonl(path, with_lines=True):
            if not isinstance(r, dict) or not isinstance(r.get("id"), str):
                raise ContractError("a row must be an object with a string 'id'", path, line)
            out[r["id"]] = r
        return out

    def split(self, name: str) -> list[str]:
        path = self.root / "ImageSets" / f"{name}.txt"
        if not path.is_file():
            raise ContractError(f"split '{name}' is missing", path)
        ids = [line.strip() for line in read_text(path, "frame list").splitlines() if line.strip()]
        for i, fid in enumerate(ids, 1):
            if not fid.replace("_", "").replace("-", "").isalnum():
                raise ContractError(f"bad frame id {fid!r}", path, i)
        return ids

    @cached_property
    def traversals(self) -> dict:
        """train frame id -> list of Traversal (the other passes of the same place)."""
        path = self.root / "traversals.jsonl"
        if not path.is_file():
            raise ContractError("traversals.jsonl is missing", path)
        out = {}
        for line, r in read_jsonl(path, with_lines=True):
            try:
                out[r["frame"]] = [Traversal(str(t["sequence"]), tuple(str(f) for f in t["frames"]))
                                   for t in r["traversals"]]
            except (KeyError, TypeError) as e:
                raise ContractError("a row needs 'frame' and 'traversals' (a list of {sequence, "
                                    f"frames}}) ({type(e).__name__}: {e})", path, line) from None
        return out

    # --- per-frame files
    def path(self, kind: str, frame_id: str, ext: str = ".txt") -> Path:
        check_frame_id(frame_id)
        return self.root / "training" / kind / f"{frame_id}{ext}"

    def points(self, frame_id: str) -> np.ndarray:
        """(N, 4) float32 x y z intensity, KITTI LiDAR frame."""
        return read_velodyne(self.path("velodyne", frame_id, ".bin"))

    def calib(self, frame_id: str) -> Calib:
        return read_calib(self.path("calib", frame_id))

    def pose(self, frame_id: str) -> np.ndarray:
        """4x4 LiDAR-to-world."""
        return read_pose(self.path("pose", frame_id))

    def labels(self, frame_id: str, kind: str = "label_2") -> Labels:
        """Ground truth of the mobile classes (Car, Truck, Pedestrian, Cyclist)."""
        return read_labels(self.path(kind, frame_id), types=set(GT_CLASSES))

    def image_size(self, frame_id: str) -> tuple[int, int]:
        row = self.frames.get(frame_id)
        if row is None or "image_size" not in row:
            raise ContractError(f"frame {frame_id}: no image_size in frames.jsonl", self.root / "frames.jsonl")
        return tuple(row["image_size"])

    def plane(self, frame_id: str):
        """Ground plane (a, b, c, d) in camera coordinates, or None when absent."""
        p = self.path("planes", frame_id)
        if not p.is_file():
            return None
        lines = [ln for ln in read_text(p, "plane file").splitlines() if ln.strip() and not ln.startswith("#")]
        try:
            vals = [float(v) for v in lines[-1].split()] if lines else []
        except ValueError:
            raise ContractError("plane has a non-number", p) from None
        if len(vals) != 4:
            raise ContractError("plane needs 4 numbers", p)
        return np.array(vals)
