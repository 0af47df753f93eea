"""Scans as the PP score reads them: checked, cached, in world coordinates, and the
reference aggregation of a traversal into an origin frame (``pose/ID.txt`` is
LiDAR-to-world).

:class:`ScanCache` keeps checked scans as read (float32, an LRU keyed by the scan id
and the files' stat), so that the runs of a worker that need the same scan read it once.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from typing import NamedTuple

import numpy as np
from numba import njit

from modest_bench.dataset import Dataset, Traversal
from modest_bench.errors import ContractError, DataError

__all__ = ["Scan", "read_scan", "load_scan", "scan_to_world", "aggregate_traversal", "ScanCache", "ego_mask",
           "without_ego"]


class Scan(NamedTuple):
    """One checked scan: ``points`` (N, 4) float32 as read (x y z intensity, LiDAR frame),
    ``pose`` (4, 4) LiDAR-to-world, ``lo`` / ``hi`` (3,) world bounds of its points
    (a hair enlarged)."""

    points: np.ndarray
    pose: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @property
    def xyz(self) -> np.ndarray:
        return self.points[:, :3]

    def world(self) -> np.ndarray:
        """(N, 3) float64 world points."""
        return scan_to_world(self.points, self.pose)


@njit(cache=True)
def _first_bad_and_bounds(pts):
    """The first point with a NaN/inf coordinate (-1 if none), and the x y z bounds."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for i in range(pts.shape[0]):
        for a in range(3):
            v = np.float64(pts[i, a])
            if not np.isfinite(v):
                return i, lo, hi
            lo[a] = min(lo[a], v)
            hi[a] = max(hi[a], v)
    return -1, lo, hi


def _world_bounds(lo, hi, pose):
    """World bounds of a LiDAR-frame box (its 8 corners through the pose), widened far
    above the rounding of the transform."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    world = corners @ pose[:3, :3].T + pose[:3, 3]
    pad = 1e-6 + 1e-12 * np.abs(world).max()
    return world.min(axis=0) - pad, world.max(axis=0) + pad


def read_scan(data: Dataset, frame_id: str, role: str = "frame") -> Scan:
    """Read and check one scan and its pose (see :func:`load_scan`)."""
    what = f"frame {frame_id}" if role == "frame" else f"frame {frame_id} ({role})"
    try:
        pose = np.ascontiguousarray(data.pose(frame_id), np.float64)
    except ContractError as e:
        raise DataError(f"{what}: {e}") from None
    try:
        pts = np.ascontiguousarray(data.points(frame_id), np.float32)
    except ContractError as e:
        raise DataError(f"{what}: {e}") from None
    if len(pts) == 0:
        raise DataError(f"{what}: empty scan (0 points)")
    bad, lo, hi = _first_bad_and_bounds(pts)
    if bad >= 0:
        raise DataError(f"{what}: point {bad} has NaN coordinates")
    pts.setflags(write=False)
    return Scan(pts, pose, *_world_bounds(lo, hi, pose))


def load_scan(data: Dataset, frame_id: str, role: str = "frame") -> tuple[np.ndarray, np.ndarray]:
    """Read and check one scan and its pose.

    Parameters
    ----------
    data : Dataset
    frame_id : str
    role : str
        How the frame is used, for error messages (e.g. ``"traversal s07 of frame 000123"``).

    Returns
    -------
    xyz : ndarray of shape (N, 3), float32, metres, KITTI LiDAR frame
    pose : ndarray of shape (4, 4), float64, LiDAR-to-world

    Raises
    ------
    DataError
        Missing or malformed scan or pose, an empty scan, or a point with a NaN/inf
        coordinate; the message names the frame.
    """
    scan = read_scan(data, frame_id, role)
    return np.ascontiguousarray(scan.xyz), scan.pose


@njit(cache=True, inline="always")
def _to_world(xyz, i, pose, k):
    # the one formula of LiDAR -> world, shared by every path (so they agree bit for bit)
    return (pose[k, 0] * np.float64(xyz[i, 0]) + pose[k, 1] * np.float64(xyz[i, 1])
            + pose[k, 2] * np.float64(xyz[i, 2]) + pose[k, 3])


@njit(cache=True)
def _rigid(xyz, pose, out):
    for i in range(xyz.shape[0]):
        for k in range(3):
            out[i, k] = _to_world(xyz, i, pose, k)


def scan_to_world(xyz: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) LiDAR-frame points (or (N, 4) with intensity) -> (N, 3) float64 world points
    through a 4x4 pose."""
    xyz = np.ascontiguousarray(xyz)
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    xyz = xyz.reshape(len(xyz), -1)
    out = np.empty((len(xyz), 3), np.float64)
    _rigid(xyz, np.ascontiguousarray(pose, np.float64), out)
    return out


def ego_mask(points, ego_box) -> np.ndarray:
    """(N,) bool: the points *outside* the ego vehicle's box ``(x0, x1, y0, y1)``, LiDAR
    frame, x in [x0, x1) and y in [y0, y1) being the car's own returns (nuScenes' roof
    LiDAR sees the car; the authors drop them from every traversal scan)."""
    x0, x1, y0, y1 = ego_box
    pts = np.asarray(points)
    return ~((pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1))


def without_ego(scan: Scan, ego_box) -> Scan:
    """The scan without the ego vehicle's points (bounds kept: still an enclosing box)."""
    if ego_box is None:
        return scan
    keep = ego_mask(scan.points, ego_box)
    return scan if keep.all() else Scan(np.ascontiguousarray(scan.points[keep]), scan.pose, scan.lo, scan.hi)


def aggregate_traversal(data: Dataset, origin_id: str, traversal: Traversal,
                        origin_pose: np.ndarray | None = None, ego_box=None) -> np.ndarray:
    """The reference aggregation: one traversal as a single cloud in the origin's frame.

    Parameters
    ----------
    data : Dataset
    origin_id : str
        The frame whose LiDAR frame the cloud is expressed in.
    traversal : Traversal
        ``sequence`` and the ``frames`` (scan ids) that make it up.
    origin_pose : ndarray of shape (4, 4), optional
        The origin's LiDAR-to-world pose, if already read.
    ego_box : (x0, x1, y0, y1) or None
        Drop each scan's points in this LiDAR-frame box first (:func:`ego_mask`).

    Returns
    -------
    ndarray of shape (sum of scan sizes, 3), float64, metres, origin LiDAR frame
        The scans in the order listed, points in file order.
    """
    if origin_pose is None:
        _, origin_pose = load_scan(data, origin_id)
    world_to_origin = np.linalg.inv(origin_pose)
    parts = []
    for fid in traversal.frames:
        xyz, pose = load_scan(data, fid, f"traversal {traversal.sequence} of frame {origin_id}")
        if ego_box is not None:
            xyz = xyz[ego_mask(xyz, ego_box)]
        # scan LiDAR -> world -> origin LiDAR, as one rigid transform
        m = world_to_origin @ pose
        parts.append(np.asarray(xyz, np.float64) @ m[:3, :3].T + m[:3, 3])
    if not parts:
        return np.zeros((0, 3))
    return np.concatenate(parts)


class ScanCache:
    """LRU of checked scans (:class:`Scan`, as read: float32), bounded by a total number
    of points.

    The key is the scan id together with the size and modification time of its LiDAR
    and pose files, so a rewritten scan is never served stale.

    Parameters
    ----------
    max_points : int
        Points kept over all cached scans (16 bytes a point).
    """

    def __init__(self, max_points: int = 16_000_000):
        self.max_points = int(max_points)
        self._items: OrderedDict = OrderedDict()
        self._points = 0
        self.hits = 0
        self.misses = 0

    @staticmethod
    def _key(data: Dataset, frame_id: str):
        stats = []
        for kind, ext in (("velodyne", ".bin"), ("pose", ".txt")):
            try:
                st = os.stat(data.path(kind, frame_id, ext))
                stats.append((st.st_size, st.st_mtime_ns))
            except OSError:
                stats.append(None)
        return (str(data.root.resolve()), frame_id, tuple(stats))

    def scan(self, data: Dataset, frame_id: str, role: str = "frame") -> Scan:
        """A checked scan (:func:`read_scan`), read once while it stays cached."""
        key = self._key(data, frame_id)
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
            self.hits += 1
            return hit
        self.misses += 1
        scan = read_scan(data, frame_id, role)
        self._items[key] = scan
        self._points += len(scan.points)
        while self._points > self.max_points and len(self._items) > 1:
            _, old = self._items.popitem(last=False)
            self._points -= len(old.points)
        return scan

    def world(self, data: Dataset, frame_id: str, role: str = "frame") -> np.ndarray:
        """(N, 3) float64 world points of a scan (checked as :func:`load_scan` does)."""
        return self.scan(data, frame_id, role).world()

    def __len__(self) -> int:
        return len(self._items)
