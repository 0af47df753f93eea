"""NumPy side of the ``bev`` detector: the bird's-eye-view grid, point features,
CenterPoint-style training targets, augmentation and box decoding. No torch here, so it
is testable (and importable) without the ``detector`` extra.

Frames are KITTI LiDAR (x forward, y left, z up, metres). Grid cell (i, j) covers
``x in [x0 + i*cell, x0 + (i+1)*cell)`` and ``y in [y0 + j*cell, ...)``; arrays are laid
out ``(channels, nx, ny)``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import check_param
from ..kitti import Calib

#: regression channels of the head, in order
#: (with axis headings, the last two are the sine and cosine of twice the yaw)
REG_NAMES = ("dx", "dy", "z", "log_l", "log_w", "log_h", "sin_yaw", "cos_yaw")
#: how the head encodes a box's yaw: ``axis`` as the direction of its length (yaw modulo
#: pi, regressed as twice the angle), ``signed`` with its front (the angle itself)
HEADINGS = ("axis", "signed")


@dataclass(frozen=True)
class Grid:
    """The BEV raster. Ranges in metres (LiDAR frame); ``stride`` = input cells per head cell."""

    x_range: tuple = (0.0, 80.0)
    y_range: tuple = (-40.0, 40.0)
    z_range: tuple = (-3.0, 1.0)
    cell: float = 0.5
    stride: int = 2
    z_slices: int = 4

    def __post_init__(self):
        owner = "the bev detector"
        for name in ("x_range", "y_range", "z_range"):
            r = getattr(self, name)
            check_param(name, r, len(r) == 2 and float(r[1]) > float(r[0]), "a pair (lo, hi) with lo < hi", owner)
        check_param("cell", self.cell, self.cell > 0, "a float in (0, inf)", owner)
        check_param("stride", self.stride, int(self.stride) in (1, 2, 4, 8), "one of 1, 2, 4, 8", owner)
        check_param("z_slices", self.z_slices, int(self.z_slices) >= 1, "an int >= 1", owner)
        check_param("x_range", self.x_range, (self.nx % (4 * self.stride)) == 0,
                    f"a span that is a multiple of 4*stride*cell = {4 * self.stride * self.cell} m", owner)
        check_param("y_range", self.y_range, (self.ny % (4 * self.stride)) == 0,
                    f"a span that is a multiple of 4*stride*cell = {4 * self.stride * self.cell} m", owner)

    @property
    def nx(self) -> int:
        return int(round((self.x_range[1] - self.x_range[0]) / self.cell))

    @property
    def ny(self) -> int:
        return int(round((self.y_range[1] - self.y_range[0]) / self.cell))

    @property
    def out_cell(self) -> float:
        return self.cell * self.stride

    @property
    def out_shape(self) -> tuple:
        return self.nx // self.stride, self.ny // self.stride

    @property
    def channels(self) -> int:
        return self.z_slices + 2

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("x_range", "y_range", "z_range"):
            d[k] = [float(v) for v in d[k]]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Grid":
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})

    def out_cell_centres(self) -> np.ndarray:
        """(hx*hy, 2) x, y of every head cell centre, row-major (i over x)."""
        hx, hy = self.out_shape
        xs = self.x_range[0] + (np.arange(hx) + 0.5) * self.out_cell
        ys = self.y_range[0] + (np.arange(hy) + 0.5) * self.out_cell
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        return np.column_stack([gx.ravel(), gy.ravel()])


def bev_features(points: np.ndarray, grid: Grid) -> np.ndarray:
    """Rasterise a scan.

    Parameters
    ----------
    points : ndarray of shape (N, >=3), metres, KITTI LiDAR frame

    Returns
    -------
    ndarray of shape (z_slices + 2, nx, ny), float32
        per height slice ``log1p(count)``; ``log1p`` of the column's total count; the
        column's highest point, scaled to [0, 1] over ``z_range`` (0 where empty).
    """
    pts = np.asarray(points)[:, :3].astype(np.float64, copy=False)
    nx, ny = grid.nx, grid.ny
    (x0, x1), (y0, y1), (z0, z1) = grid.x_range, grid.y_range, grid.z_range
    keep = ((pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1)
            & (pts[:, 2] >= z0) & (pts[:, 2] < z1))
    pts = pts[keep]
    ix = np.clip(((pts[:, 0] - x0) / grid.cell).astype(np.int64), 0, nx - 1)
    iy = np.clip(((pts[:, 1] - y0) / grid.cell).astype(np.int64), 0, ny - 1)
    zn = (pts[:, 2] - z0) / (z1 - z0)
    iz = np.clip((zn * grid.z_slices).astype(np.int64), 0, grid.z_slices - 1)
    cell = ix * ny + iy
    out = np.zeros((grid.channels, nx * ny), np.float32)
    counts = np.bincount(iz * (nx * ny) + cell, minlength=grid.z_slices * nx * ny)
    out[:grid.z_slices] = np.log1p(counts.reshape(grid.z_slices, nx * ny))
    out[grid.z_slices] = np.log1p(np.bincount(cell, minlength=nx * ny))
    top = np.zeros(nx * ny)
    # +1e-3 so a column whose top point sits exactly at z0 still differs from "empty"
    np.maximum.at(top, cell, zn + 1e-3)
    out[grid.z_slices + 1] = np.minimum(top, 1.0)
    return out.reshape(grid.channels, nx, ny)


def gaussian_radius(length: float, width: float, min_overlap: float = 0.1) -> float:
    """Largest centre error (head cells) that keeps IoU >= ``min_overlap`` between a box
    of ``length x width`` cells and a shifted copy, over CenterNet's three cases."""
    h, w = length, width
    a1, b1, c1 = 1.0, h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(max(b1 * b1 - 4 * a1 * c1, 0.0))) / 2
    a2, b2, c2 = 4.0, 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + math.sqrt(max(b2 * b2 - 4 * a2 * c2, 0.0))) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + math.sqrt(max(b3 * b3 - 4 * a3 * c3, 0.0))) / 2
    return min(r1, r2, r3)


def size_group(boxes: np.ndarray, small_area: float) -> np.ndarray:
    """(M,) heatmap of each box: 0 for vehicles, 1 for footprints under ``small_area`` m^2
    (people, bicycles); all 0 when ``small_area`` is 0 (one heatmap)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    return ((boxes[:, 3] * boxes[:, 4]) < small_area).astype(np.int64)


def yaw_code(yaw: float, heading: str) -> tuple:
    """The head's two yaw channels for one box (see :data:`HEADINGS`)."""
    a = 2.0 * yaw if heading == "axis" else yaw
    return math.sin(a), math.cos(a)


def make_targets(boxes: np.ndarray, grid: Grid, min_radius: int = 1, reg_radius: int = 0,
                 small_area: float = 0.0, heading: str = "axis"):
    """CenterPoint targets for one frame.

    Parameters
    ----------
    boxes : ndarray of shape (M, 7), LiDAR ``x y z l w h yaw``
    small_area : float
        With a value > 0, boxes with a footprint under it (m^2) peak on a second heatmap
        (:func:`size_group`), as CenterPoint gives small classes their own head: the focal
        loss normalises each heatmap by its own peaks, so the few people do not drown in
        the cars' loss and their scores are comparable with each other.
    reg_radius : int
        Also regress the box from the head cells up to this many cells from its centre
        cell, weighted by the heatmap's Gaussian there. The peak the decoder picks is often
        a neighbour of the centre cell (a car spans four head cells); trained only at the
        centre, the network's offsets and sizes are untrained there and come out short.
    heading : str
        ``axis`` (yaw modulo pi) or ``signed`` (:data:`HEADINGS`). A box's footprint is the
        same turned half a turn, and neither a fitted seed nor a scan seen from one side says
        which end is the front: regressing the signed angle's sine and cosine against labels
        that flip at random averages them towards zero, and the decoded heading turns at
        random (on the demo world, 36 % of R0's test boxes on vehicles were more than 30
        degrees off their GT heading with signed yaws, 13 % with axis ones).

    Returns
    -------
    heatmap : ndarray (G, hx, hy) float32, Gaussian peaks of 1 at the box centres (G = 2
        with ``small_area``, else 1)
    reg : ndarray (8, hx, hy) float32, :data:`REG_NAMES` at the centre (and nearby) cells
    reg_mask : ndarray (hx, hy) float32, the regression weight: 1 at centre cells, the
        Gaussian at the other cells within ``reg_radius``, 0 elsewhere
    """
    hx, hy = grid.out_shape
    heats = np.zeros((2 if small_area > 0 else 1, hx, hy), np.float32)
    reg = np.zeros((len(REG_NAMES), hx, hy), np.float32)
    mask = np.zeros((hx, hy), np.float32)
    oc = grid.out_cell
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    groups = size_group(boxes, small_area)
    # larger boxes first, so a small box's regression target wins a shared cell
    order = np.argsort(-(boxes[:, 3] * boxes[:, 4]), kind="mergesort")
    centres = []
    for b, group in zip(boxes[order], groups[order]):
        heat = heats[group]
        fx = (b[0] - grid.x_range[0]) / oc
        fy = (b[1] - grid.y_range[0]) / oc
        i, j = int(math.floor(fx)), int(math.floor(fy))
        if not (0 <= i < hx and 0 <= j < hy):
            continue
        r = max(min_radius, int(gaussian_radius(b[3] / oc, b[4] / oc)))
        sigma = (2 * r + 1) / 6
        i0, i1, j0, j1 = max(0, i - r), min(hx, i + r + 1), max(0, j - r), min(hy, j + r + 1)
        di = np.arange(i0, i1)[:, None] - i
        dj = np.arange(j0, j1)[None, :] - j
        g = np.exp(-(di * di + dj * dj) / (2 * sigma * sigma)).astype(np.float32)
        np.maximum(heat[i0:i1, j0:j1], g, out=heat[i0:i1, j0:j1])
        rest = (b[2], math.log(b[3]), math.log(b[4]), math.log(b[5]), *yaw_code(b[6], heading))
        for a in range(max(0, i - reg_radius), min(hx, i + reg_radius + 1)):
            for c in range(max(0, j - reg_radius), min(hy, j + reg_radius + 1)):
                if (a, c) == (i, j) or mask[a, c] >= 1.0:
                    continue
                reg[:, a, c] = (fx - a, fy - c, *rest)
                mask[a, c] = math.exp(-((a - i) ** 2 + (c - j) ** 2) / (2 * sigma * sigma))
        centres.append((i, j, (fx - i, fy - j, *rest)))
    # centre cells last: no neighbour of another box overwrites a box's own centre
    for i, j, t in centres:
        reg[:, i, j] = t
        mask[i, j] = 1.0
    return heats, reg, mask


def decode(heat: np.ndarray, reg: np.ndarray, peaks: np.ndarray, grid: Grid,
           score_threshold: float, max_objects: int, heading: str = "axis"):
    """Boxes from the head's outputs at its peak cells.

    Parameters
    ----------
    heat : ndarray (hx, hy) or (G, hx, hy), scores in [0, 1] (one map per size group)
    reg : ndarray (8, hx, hy), :data:`REG_NAMES`
    peaks : ndarray shaped like ``heat``, bool, local maxima of ``heat``
    heading : str
        How the yaw channels were trained (:func:`make_targets`); ``axis`` yaws lie in
        (-pi/2, pi/2].

    Returns
    -------
    boxes : ndarray (K, 7) LiDAR boxes; scores : ndarray (K,), descending
    """
    hx, hy = grid.out_shape
    heat, peaks = heat.reshape(-1, hx * hy), peaks.reshape(-1, hx * hy)
    # a peak of any group's map; the regression map is shared, so the cell is what counts
    cand = np.flatnonzero(peaks.ravel() & (heat.ravel() >= score_threshold))
    s = heat.ravel()[cand]
    order = np.argsort(-s, kind="mergesort")[:max_objects]
    cand, s = cand[order] % (hx * hy), s[order]
    i, j = cand // hy, cand % hy
    r = reg.reshape(len(REG_NAMES), -1)[:, cand].astype(np.float64)
    oc = grid.out_cell
    x = grid.x_range[0] + (i + r[0]) * oc
    y = grid.y_range[0] + (j + r[1]) * oc
    # sizes clamped to what a road object can be, so an untrained head writes valid files.
    # Scalar libm, not numpy's SIMD loops: those round the last bit differently depending on
    # an array's memory alignment, which would make two identical runs write different files.
    logd = np.clip(r[3:6], math.log(0.05), math.log(30.0))
    dims = np.array([[math.exp(v) for v in row] for row in logd]).reshape(3, -1)
    half = 0.5 if heading == "axis" else 1.0
    yaw = np.array([half * math.atan2(s_, c_) for s_, c_ in zip(r[6], r[7])], np.float64)
    boxes = np.column_stack([x, y, r[2], dims[0], dims[1], dims[2], yaw])
    return boxes, s.astype(np.float64)


# ----------------------------------------------------------------------------- augmentation
def aug_matrix(flip: bool, angle: float, scale: float) -> np.ndarray:
    """2x2 map applied to LiDAR x, y: ``scale * R(angle) @ F`` (F mirrors y when flip)."""
    f = np.diag([1.0, -1.0 if flip else 1.0])
    c, s = math.cos(angle), math.sin(angle)
    return scale * np.array([[c, -s], [s, c]]) @ f


def augment(points: np.ndarray, boxes: np.ndarray, flip: bool, angle: float, scale: float):
    """Mirror about the x axis, rotate about z and scale a scan and its boxes together.

    Returns new arrays; the inputs are not modified.
    """
    m = aug_matrix(flip, angle, scale)
    pts = np.array(points[:, :3], np.float64)
    pts[:, :2] = pts[:, :2] @ m.T
    pts[:, 2] *= scale
    b = np.array(boxes, np.float64).reshape(-1, 7)
    b[:, :2] = b[:, :2] @ m.T
    b[:, 2] *= scale
    b[:, 3:6] *= scale
    yaw = -b[:, 6] if flip else b[:, 6]
    b[:, 6] = (yaw + angle + np.pi) % (2 * np.pi) - np.pi
    return pts, b


def fov_mask(grid: Grid, calib: Calib | None, image_size, matrix: np.ndarray | None = None,
             scale: float = 1.0, height: float = -1.0) -> np.ndarray:
    """(hx, hy) float32: 1 where a head cell's centre (at LiDAR z = ``height``) projects into
    the front image. Labels exist only there, so the loss ignores the rest.

    ``matrix``/``scale``: the augmentation applied to the scan (the cell centres are
    mapped back through it before projection). Without calib, everything counts.
    """
    hx, hy = grid.out_shape
    if calib is None or image_size is None:
        return np.ones((hx, hy), np.float32)
    xy = grid.out_cell_centres()
    z = np.full(len(xy), height * scale)
    if matrix is not None:
        xy = xy @ np.linalg.inv(matrix).T
        z = z / scale
    rect = calib.lidar_to_rect(np.column_stack([xy, z]))
    uv, depth = calib.rect_to_image(rect)
    w, h = image_size
    # a margin of a few pixels' worth of cells: boxes at the image edge still teach
    ok = (depth > 0.1) & (uv[:, 0] >= -0.05 * w) & (uv[:, 0] < 1.05 * w)
    return ok.reshape(hx, hy).astype(np.float32)


# ----------------------------------------------------------------------------- gt sampling
def object_database(samples, min_points: int = 5):
    """The labelled boxes of the training frames with the points inside them, what
    :func:`paste_objects` draws from (OpenPCDet's GT database with ``filter_by_min_points``):
    ``(boxes (K, 7), [points (k_i, 3)])``, LiDAR frame, where each object was seen."""
    from ..geometry import points_in_boxes

    boxes, points = [], []
    for s in samples:
        b = s["boxes"]
        if b is None or not len(b):
            continue
        inside = points_in_boxes(s["points"], b)
        for j in range(len(b)):
            p = s["points"][inside[:, j], :3]
            if len(p) >= min_points:
                boxes.append(np.asarray(b[j], np.float64))
                points.append(np.asarray(p, np.float32))
    return np.array(boxes, np.float64).reshape(-1, 7), points


def paste_objects(points, boxes, db_boxes, db_points, total: int, rng: np.random.Generator, tree=None):
    """OpenPCDet's ``gt_sampling`` with ``LIMIT_WHOLE_SCENE``: draw ``total - len(boxes)``
    database objects without replacement, drop every drawn one whose footprint overlaps a
    box of the scene or another drawn one, remove the scene's points inside those kept and
    add theirs, each where it was seen (no road plane). Returns new ``(points, boxes)``.

    ``tree``: a :class:`scipy.spatial.cKDTree` of the scene's x-y, to find the points to
    remove without testing every point against every box."""
    from ..geometry import points_in_boxes
    from ..iou import bev_iou

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    n = min(int(total) - len(boxes), len(db_boxes))
    if n <= 0:
        return points, boxes
    pick = rng.choice(len(db_boxes), size=n, replace=False)
    cand = db_boxes[pick]
    bev = cand[:, [0, 1, 3, 4, 6]]
    with_scene = (bev_iou(bev, boxes[:, [0, 1, 3, 4, 6]]).max(axis=1) if len(boxes) else np.zeros(n))
    among = bev_iou(bev, bev)
    np.fill_diagonal(among, 0.0)
    ok = (with_scene + among.max(axis=1)) == 0
    if not ok.any():
        return points, boxes
    pick, cand = pick[ok], cand[ok]
    if tree is None:
        near = np.arange(len(points))
    else:
        radius = 0.5 * np.hypot(cand[:, 3], cand[:, 4]) + 1e-6
        near = np.unique(np.concatenate([np.asarray(i, np.int64) for i in
                                         tree.query_ball_point(cand[:, :2], radius)] + [np.zeros(0, np.int64)]))
    drop = np.zeros(len(points), bool)
    if len(near):
        drop[near[points_in_boxes(points[near], cand).any(axis=1)]] = True
    pasted = [points[~drop, :3]] + [db_points[i] for i in pick]
    return np.vstack(pasted).astype(points.dtype, copy=False), np.vstack([boxes, cand])
