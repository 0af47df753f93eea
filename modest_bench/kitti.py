"""KITTI-format files: label lines, calib, LiDAR `.bin`, 4x4 poses.

Every reader validates at the boundary and names the file and line it rejects.
Label numbers are written with Python's shortest round-trip repr, so a written label
file reads back bit-identical (the peer code wrote heights with 2 digits).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ContractError
from .io_utils import read_text, write_bytes, write_text

#: KITTI classes kept as ground truth, and the grouped class of each source category.
GT_CLASSES = ("Car", "Truck", "Pedestrian", "Cyclist")
DYNAMIC = "Dynamic"
#: footprint (m^2) under which a box counts as small: people and bicycles, the boxes the
#: ``bev`` detector puts on its second heatmap (its ``small_area``), the pseudo-label
#: filters' small group and the evaluator's small labels
SMALL_AREA = 1.5
FRAME_ID_RE = re.compile(r"^[0-9A-Za-z_-]+$")


def check_frame_id(frame_id: str, path=None) -> str:
    if not isinstance(frame_id, str) or not FRAME_ID_RE.match(frame_id):
        raise ContractError(f"frame id {frame_id!r} must match [0-9A-Za-z_-]+", path)
    return frame_id


def arctan2(y, x) -> np.ndarray:
    """Element-wise ``atan2`` through libm, one value at a time, for the angles written to
    label files. NumPy's AVX-512 ``arctan2`` loop (1.26) is skipped whenever its overlap
    check sees the output buffer start right where an input's ends, and its last bit
    differs from libm's for about a quarter of the values: ``np.arctan2`` gave results that
    depended on where malloc put the output, so a rerun once wrote other last digits."""
    y, x = np.broadcast_arrays(np.asarray(y, np.float64), np.asarray(x, np.float64))
    flat = [math.atan2(a, b) for a, b in zip(y.ravel().tolist(), x.ravel().tolist())]
    return np.array(flat, np.float64).reshape(y.shape)


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest string that parses back to the same float64


@dataclass
class Labels:
    """Boxes of one frame in the KITTI camera frame.

    type : ndarray (N,) of str
    truncated, alpha, ry : ndarray (N,) float64
    occluded : ndarray (N,) int64
    bbox : ndarray (N, 4) float64, image pixels x1 y1 x2 y2
    dims : ndarray (N, 3) float64, metres, KITTI order h, w, l
    loc : ndarray (N, 3) float64, metres, bottom centre in the rectified camera frame
    score : ndarray (N,) float64 or None (ground truth, seeds, pseudo-labels)
    """

    type: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    dims: np.ndarray
    loc: np.ndarray
    ry: np.ndarray
    score: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.type)

    @classmethod
    def empty(cls, with_score: bool = False) -> "Labels":
        z = np.zeros(0)
        return cls(np.zeros(0, dtype=object), z.copy(), np.zeros(0, np.int64), z.copy(),
                   np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3)), z.copy(),
                   z.copy() if with_score else None)

    @classmethod
    def from_boxes(cls, loc, dims, ry, type="Dynamic", score=None, bbox=None,
                   truncated=None, occluded=None, alpha=None) -> "Labels":
        """Build labels from camera-frame arrays; the 2D fields default to 0."""
        loc = np.asarray(loc, np.float64).reshape(-1, 3)
        n = len(loc)
        types = np.array([type] * n if isinstance(type, str) else list(type), dtype=object)
        ry = np.asarray(ry, np.float64).reshape(n)
        z = np.zeros(n)
        if alpha is None:
            alpha = ry - arctan2(loc[:, 0], loc[:, 2]) if n else z.copy()
        return cls(
            types,
            z.copy() if truncated is None else np.asarray(truncated, np.float64),
            np.zeros(n, np.int64) if occluded is None else np.asarray(occluded, np.int64),
            np.asarray(alpha, np.float64),
            np.zeros((n, 4)) if bbox is None else np.asarray(bbox, np.float64).reshape(n, 4),
            np.asarray(dims, np.float64).reshape(n, 3),
            loc,
            ry,
            None if score is None else np.asarray(score, np.float64).reshape(n),
        )

    def subset(self, mask) -> "Labels":
        return Labels(
            self.type[mask], self.truncated[mask], self.occluded[mask], self.alpha[mask],
            self.bbox[mask], self.dims[mask], self.loc[mask], self.ry[mask],
            None if self.score is None else self.score[mask],
        )

    def with_type(self, name: str) -> "Labels":
        out = self.subset(slice(None))
        out.type = np.array([name] * len(self), dtype=object)
        return out

    def boxes_camera(self) -> np.ndarray:
        """(N, 7) x y z l h w ry: OpenPCDet's annos layout (location, dims lhw, rotation_y)."""
        h, w, l = self.dims[:, 0], self.dims[:, 1], self.dims[:, 2]
        return np.column_stack([self.loc, l, h, w, self.ry]) if len(self) else np.zeros((0, 7))

    def to_lines(self) -> list[str]:
        lines = []
        for i in range(len(self)):
            vals = [self.truncated[i], None, self.alpha[i], *self.bbox[i], *self.dims[i],
                    *self.loc[i], self.ry[i]]
            parts = [str(self.type[i])]
            for j, v in enumerate(vals):
                parts.append(str(int(self.occluded[i])) if j == 1 else _fmt(v))
            if self.score is not None:
                parts.append(_fmt(self.score[i]))
            lines.append(" ".join(parts))
        return lines


def parse_label_lines(lines, path=None, types=None, require_score=False,
                      validate=True) -> Labels:
    """Parse KITTI label lines.

    types : set of str or None
        Keep only these types (others, e.g. DontCare, are skipped before the size check).
    require_score : bool
        Every kept line must have the 16th field.
    """
    rows, scores, names = [], [], []
    for lineno, raw in enumerate(lines, 1):
        line = raw.strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) not in (15, 16):
            raise ContractError(f"expected 15 or 16 fields, got {len(parts)}", path, lineno)
        name = parts[0]
        if types is not None and name not in types:
            continue
        try:
            vals = [float(v) for v in parts[1:]]
        except ValueError:
            bad = next(v for v in parts[1:] if not _is_float(v))
            raise ContractError(f"field {bad!r} is not a number", path, lineno) from None
        if validate:
            if not all(math.isfinite(v) for v in vals):
                raise ContractError("non-finite number", path, lineno)
            h, w, l = vals[7:10]
            if min(h, w, l) <= 0:
                raise ContractError(f"non-positive size h={h} w={w} l={l}", path, lineno)
        if vals[1] != int(vals[1]):
            raise ContractError(f"occluded must be an integer, got {parts[2]}", path, lineno)
        if require_score and len(parts) != 16:
            raise ContractError("missing the 16th field (score)", path, lineno)
        names.append(name)
        rows.append(vals[:14])
        scores.append(vals[14] if len(vals) == 15 else math.nan)
    if not rows:
        return Labels.empty(with_score=require_score)
    a = np.asarray(rows, np.float64)
    s = np.asarray(scores, np.float64)
    has_score = not np.all(np.isnan(s))
    if has_score and np.any(np.isnan(s)):
        raise ContractError("some lines have a score and others do not", path)
    return Labels(np.array(names, dtype=object), a[:, 0], a[:, 1].astype(np.int64), a[:, 2],
                  a[:, 3:7], a[:, 7:10], a[:, 10:13], a[:, 13], s if has_score else None)


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def read_labels(path, types=None, require_score=False, validate=True) -> Labels:
    path = Path(path)
    if not path.is_file():
        raise ContractError("label file is missing", path)
    return parse_label_lines(read_text(path, "label file").splitlines(), path, types, require_score, validate)


def write_labels(path, labels: Labels) -> None:
    lines = labels.to_lines()
    write_text(path, "".join(line + "\n" for line in lines))


# ----------------------------------------------------------------------------- calib
@dataclass
class Calib:
    """KITTI calibration. P0..P3 (3, 4); R0_rect (3, 3); Tr_velo_to_cam, Tr_imu_to_velo (3, 4)."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray = field(default_factory=lambda: np.eye(3))
    Tr_velo_to_cam: np.ndarray = field(default_factory=lambda: np.eye(4)[:3])
    Tr_imu_to_velo: np.ndarray = field(default_factory=lambda: np.eye(4)[:3])

    _SHAPES = {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4), "R0_rect": (3, 3),
               "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4)}

    def velo_to_rect_matrix(self) -> np.ndarray:
        """4x4 matrix taking LiDAR points to the rectified camera frame."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr = np.eye(4)
        tr[:3] = self.Tr_velo_to_cam
        return r0 @ tr

    def lidar_to_rect(self, pts) -> np.ndarray:
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        m = self.velo_to_rect_matrix()
        return pts @ m[:3, :3].T + m[:3, 3]

    def rect_to_lidar(self, pts) -> np.ndarray:
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        m = np.linalg.inv(self.velo_to_rect_matrix())
        return pts @ m[:3, :3].T + m[:3, 3]

    def rect_to_image(self, pts):
        """Project rectified-camera points with P2. Returns (uv (N, 2), depth (N,))."""
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        hom = np.column_stack([pts, np.ones(len(pts))]) @ self.P2.T
        depth = hom[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = hom[:, :2] / depth[:, None]
        return uv, depth

    def to_text(self) -> str:
        out = []
        for key in self._SHAPES:
            vals = np.asarray(getattr(self, key), np.float64).reshape(-1)
            out.append(f"{key}: " + " ".join(repr(float(v)) for v in vals))
        return "\n".join(out) + "\n"


def read_calib(path) -> Calib:
    path = Path(path)
    if not path.is_file():
        raise ContractError("calib file is missing", path)
    found = {}
    for lineno, line in enumerate(read_text(path, "calib file").splitlines(), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise ContractError("expected 'KEY: numbers'", path, lineno)
        key, rest = line.split(":", 1)
        key = key.strip()
        if key == "Tr_velo_cam":  # KITTI tracking spelling
            key = "Tr_velo_to_cam"
        if key == "Tr_imu_velo":
            key = "Tr_imu_to_velo"
        if key not in Calib._SHAPES:
            continue
        try:
            vals = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise ContractError(f"{key} has a non-number", path, lineno) from None
        shape = Calib._SHAPES[key]
        if vals.size != shape[0] * shape[1] or not np.all(np.isfinite(vals)):
            raise ContractError(f"{key} needs {shape[0] * shape[1]} finite numbers, "
                                f"got {vals.size}", path, lineno)
        found[key] = vals.reshape(shape)
    for key in ("P2", "Tr_velo_to_cam"):
        if key not in found:
            raise ContractError(f"{key} is missing", path)
    for key in ("P0", "P1", "P3"):
        found.setdefault(key, found["P2"].copy())
    return Calib(**found)


def write_calib(path, calib: Calib) -> None:
    write_text(path, calib.to_text())


# ----------------------------------------------------------------------------- LiDAR
def read_velodyne(path, columns: int = 4) -> np.ndarray:
    """Read a float32 `.bin` scan as (N, columns). Rejects sizes that do not divide."""
    path = Path(path)
    if not path.is_file():
        raise ContractError("LiDAR file is missing", path)
    size = os.path.getsize(path)
    if size % (4 * columns):
        raise ContractError(f"size {size} B is not a multiple of {columns} float32", path)
    return np.fromfile(path, dtype=np.float32).reshape(-1, columns)


def write_velodyne(path, points: np.ndarray) -> None:
    pts = np.ascontiguousarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"points must be (N, 4), got {pts.shape}")
    write_bytes(path, pts.tobytes())


# ----------------------------------------------------------------------------- pose
def read_pose(path) -> np.ndarray:
    """4x4 LiDAR-to-world matrix, 16 numbers row-major."""
    path = Path(path)
    if not path.is_file():
        raise ContractError("pose file is missing", path)
    try:
        vals = np.array([float(v) for v in read_text(path, "pose file").split()])
    except ValueError:
        raise ContractError("pose has a non-number", path) from None
    if vals.size != 16 or not np.all(np.isfinite(vals)):
        raise ContractError(f"pose needs 16 finite numbers, got {vals.size}", path)
    return vals.reshape(4, 4)


def write_pose(path, pose: np.ndarray) -> None:
    pose = np.asarray(pose, np.float64).reshape(4, 4)
    write_text(path, " ".join(repr(float(v)) for v in pose.reshape(-1)) + "\n")
