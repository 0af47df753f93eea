"""Box geometry shared by every module.

Conventions (the whole package uses exactly these):

* LiDAR box, ndarray (N, 7): ``x y z l w h yaw`` in the KITTI LiDAR frame (x forward,
  y left, z up); (x, y, z) is the box *centre*; l along the heading, w across;
  yaw about +z from +x towards +y, radians.
* Camera box (KITTI label): ``loc`` (N, 3) is the *bottom* centre in the rectified camera
  frame (x right, y down, z forward), ``dims`` (N, 3) is h w l, ``ry`` about camera +y.
  A converted dataset's Tr_velo_to_cam keeps camera y exactly along -LiDAR z, so
  ``ry = -yaw - pi/2`` and the two forms are exact inverses (as OpenPCDet's
  ``boxes3d_lidar_to_kitti_camera``).
"""

from __future__ import annotations

import numpy as np

from .kitti import Calib, Labels


def wrap_angle(a):
    """Wrap radians into [-pi, pi)."""
    return (np.asarray(a, np.float64) + np.pi) % (2 * np.pi) - np.pi


def lidar_to_camera(boxes: np.ndarray, calib: Calib):
    """LiDAR boxes (N, 7) -> (loc (N, 3), dims hwl (N, 3), ry (N,))."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    bottom = boxes[:, :3].copy()
    bottom[:, 2] -= boxes[:, 5] / 2
    loc = calib.lidar_to_rect(bottom)
    dims = boxes[:, [5, 4, 3]].copy()
    ry = wrap_angle(-boxes[:, 6] - np.pi / 2)
    return loc, dims, ry


def camera_to_lidar(loc, dims, ry, calib: Calib) -> np.ndarray:
    """Inverse of :func:`lidar_to_camera`. Returns LiDAR boxes (N, 7)."""
    loc = np.asarray(loc, np.float64).reshape(-1, 3)
    dims = np.asarray(dims, np.float64).reshape(-1, 3)
    centre = calib.rect_to_lidar(loc)
    centre[:, 2] += dims[:, 0] / 2
    yaw = wrap_angle(-np.asarray(ry, np.float64).reshape(-1) - np.pi / 2)
    return np.column_stack([centre, dims[:, 2], dims[:, 1], dims[:, 0], yaw])


def labels_to_lidar(labels: Labels, calib: Calib) -> np.ndarray:
    return camera_to_lidar(labels.loc, labels.dims, labels.ry, calib)


def lidar_to_labels(boxes, calib: Calib, type="Dynamic", score=None,
                    image_size=None) -> Labels:
    """LiDAR boxes -> camera-frame Labels; with ``image_size`` (w, h) the 2D box is the
    projection of the 3D corners clipped to the image."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    loc, dims, ry = lidar_to_camera(boxes, calib)
    bbox = None
    if image_size is not None and len(boxes):
        bbox = project_boxes_2d(boxes, calib, image_size)
    return Labels.from_boxes(loc, dims, ry, type=type, score=score, bbox=bbox)


def corners_lidar(boxes: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners of LiDAR boxes; 0-3 bottom counter-clockwise, 4-7 top."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    x = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5
    y = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5
    z = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * 0.5
    local = np.stack([x[None] * boxes[:, 3:4], y[None] * boxes[:, 4:5], z[None] * boxes[:, 5:6]], -1)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rx = local[..., 0] * c[:, None] - local[..., 1] * s[:, None]
    ry_ = local[..., 0] * s[:, None] + local[..., 1] * c[:, None]
    return np.stack([rx, ry_, local[..., 2]], -1) + boxes[:, None, :3]


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M, N) bool: point m lies inside LiDAR box n (faces inclusive)."""
    pts = np.asarray(points, np.float64)[:, :3]
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    out = np.zeros((len(pts), len(boxes)), bool)
    for j, b in enumerate(boxes):
        d = pts - b[:3]
        c, s = np.cos(b[6]), np.sin(b[6])
        lx = d[:, 0] * c + d[:, 1] * s
        ly = -d[:, 0] * s + d[:, 1] * c
        out[:, j] = (np.abs(lx) <= b[3] / 2) & (np.abs(ly) <= b[4] / 2) & (np.abs(d[:, 2]) <= b[5] / 2)
    return out


def project_boxes_2d(boxes: np.ndarray, calib: Calib, image_size) -> np.ndarray:
    """(N, 4) x1 y1 x2 y2 of the projected corners, clipped to the image (w, h).
    Corners behind the camera are clamped to a small positive depth first."""
    w, h = image_size
    corners = corners_lidar(boxes).reshape(-1, 3)
    rect = calib.lidar_to_rect(corners)
    rect[:, 2] = np.maximum(rect[:, 2], 0.1)
    uv, _ = calib.rect_to_image(rect)
    uv = uv.reshape(-1, 8, 2)
    x1 = np.clip(uv[..., 0].min(1), 0, w - 1)
    y1 = np.clip(uv[..., 1].min(1), 0, h - 1)
    x2 = np.clip(uv[..., 0].max(1), 0, w - 1)
    y2 = np.clip(uv[..., 1].max(1), 0, h - 1)
    return np.column_stack([x1, y1, x2, y2])


def in_camera_fov(boxes: np.ndarray, calib: Calib, image_size) -> np.ndarray:
    """(N,) bool: the box centre projects inside the image, in front of the camera."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    if not len(boxes):
        return np.zeros(0, bool)
    rect = calib.lidar_to_rect(boxes[:, :3])
    uv, depth = calib.rect_to_image(rect)
    w, h = image_size
    return (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)


def transform_points(matrix: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3+) points; extra columns pass through."""
    pts = np.asarray(pts)
    out = pts.astype(np.float64, copy=True)
    out[:, :3] = pts[:, :3] @ matrix[:3, :3].T + matrix[:3, 3]
    return out
