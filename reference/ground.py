"""Ground plane of one scan: seeded RANSAC on low points near the car, least-squares refit.

MODEST removes the ground before clustering (points less than 0.05 m above the plane)
and extends every seed box down to the same plane. One plane is fitted per frame and
every later step receives it, so the cluster filter and the box fitter can never
disagree about where the road is (the peer code re-fitted an unseeded plane inside the
cluster filter, with a hard-coded fallback).

A plane is ``(a, b, c, d)`` with ``a x + b y + c z + d = 0`` in the KITTI LiDAR frame,
unit normal ``(a, b, c)`` pointing up (``c > 0``); ``a x + b y + c z + d`` is then the
signed height above the plane in metres.

The RANSAC hypotheses (three point indices each) are drawn once from
``np.random.default_rng(seed)``; the reference and the numba fast path score exactly
the same hypotheses and keep the first best one, so they return the same plane.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from modest_bench.errors import DataError, check_param

#: defaults (PROTOCOL.md: low points z < -1.5 m for Lyft, -1.3 m for nuScenes)
Z_MAX_LYFT = -1.5
Z_MAX_NUSCENES = -1.3
RADIUS = 30.0  # metres in BEV around the sensor: the road near the car is the flattest part
#: MODEST's fit region (the authors' ``plane_estimate.range``): |x| < 70 m, |y| < 20 m,
#: the road ahead and behind, and ground is removed only inside it
X_MAX = 70.0
Y_MAX = 20.0
ITERATIONS = 200
THRESHOLD = 0.1  # metres: inlier band of a hypothesis (half a kerb)
GROUND_MARGIN = 0.05  # points lower than this above the plane are ground (PROTOCOL.md)


def _check_points(points, owner):
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f"{owner}: points must be an array of shape (N, 3+), got {pts.shape}")
    pts = np.ascontiguousarray(pts[:, :3], dtype=np.float64)
    bad = ~np.isfinite(pts).all(1)
    if bad.any():
        raise DataError(f"{owner}: point {int(np.flatnonzero(bad)[0])} has non-finite coordinates")
    return pts


def in_region(points, x_max=None, y_max=None, radius=None) -> np.ndarray:
    """(N,) bool: strictly inside ``|x| < x_max``, ``|y| < y_max`` (None: unbounded) and
    within ``radius`` (BEV, inclusive; None: unbounded) of the sensor."""
    pts = np.asarray(points)
    ok = np.ones(len(pts), bool)
    if x_max is not None:
        ok &= (pts[:, 0] > -x_max) & (pts[:, 0] < x_max)
    if y_max is not None:
        ok &= (pts[:, 1] > -y_max) & (pts[:, 1] < y_max)
    if radius is not None:
        ok &= pts[:, 0] ** 2 + pts[:, 1] ** 2 <= radius * radius
    return ok


def _candidates(points, z_max, radius=None, x_max=None, y_max=None):
    """Indices of the low points in the fit region that RANSAC may use."""
    return np.flatnonzero((points[:, 2] < z_max) & in_region(points, x_max, y_max, radius))


def draw_hypotheses(n_candidates: int, iterations: int, seed: int) -> np.ndarray:
    """(iterations, 3) int64 indices into the candidate points, three distinct per row."""
    rng = np.random.default_rng(seed)
    out = np.empty((iterations, 3), np.int64)
    for t in range(iterations):
        out[t] = rng.choice(n_candidates, 3, replace=False)
    return out


def _hypothesis_plane(p0, p1, p2):
    """Unit-normal plane through three points, normal up; None when degenerate."""
    n = np.cross(p1 - p0, p2 - p0)
    norm = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    if norm < 1e-9:
        return None
    n = n / norm
    if n[2] < 0:
        n = -n
    return n, -(n[0] * p0[0] + n[1] * p0[1] + n[2] * p0[2])


def ransac_inliers_reference(points, hypotheses, threshold):
    """Best hypothesis by inlier count, pure NumPy.

    Parameters
    ----------
    points : ndarray of shape (M, 3), float64, metres
        Candidate (low, near) points.
    hypotheses : ndarray of shape (T, 3), int64
        Three point indices per hypothesis.
    threshold : float
        Inlier distance to the hypothesis plane, metres.

    Returns
    -------
    best : int
        Index of the first hypothesis with the most inliers (-1 when all are degenerate).
    count : int
        Its inlier count.
    """
    best, best_count = -1, -1
    for t, (i, j, k) in enumerate(hypotheses):
        plane = _hypothesis_plane(points[i], points[j], points[k])
        if plane is None:
            continue
        n, d = plane
        dist = np.abs(points[:, 0] * n[0] + points[:, 1] * n[1] + points[:, 2] * n[2] + d)
        count = int(np.count_nonzero(dist < threshold))
        if count > best_count:
            best, best_count = t, count
    return best, best_count


@njit(cache=True)
def _ransac_inliers_numba(points, hypotheses, threshold):
    best = -1
    best_count = -1
    for t in range(hypotheses.shape[0]):
        p0 = points[hypotheses[t, 0]]
        p1 = points[hypotheses[t, 1]]
        p2 = points[hypotheses[t, 2]]
        u0, u1, u2 = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
        v0, v1, v2 = p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]
        # same operation order as np.cross, so both paths get bit-identical normals
        n0 = u1 * v2 - u2 * v1
        n1 = u2 * v0 - u0 * v2
        n2 = u0 * v1 - u1 * v0
        norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if norm < 1e-9:
            continue
        n0, n1, n2 = n0 / norm, n1 / norm, n2 / norm
        if n2 < 0:
            n0, n1, n2 = -n0, -n1, -n2
        d = -(n0 * p0[0] + n1 * p0[1] + n2 * p0[2])
        count = 0
        for m in range(points.shape[0]):
            if abs(points[m, 0] * n0 + points[m, 1] * n1 + points[m, 2] * n2 + d) < threshold:
                count += 1
        if count > best_count:
            best = t
            best_count = count
    return best, best_count


def _refit(points):
    """Least-squares plane (total least squares: smallest singular vector), normal up."""
    centre = points.mean(0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    n = vt[-1]
    n = n / np.linalg.norm(n)
    if n[2] < 0:
        n = -n
    return np.array([n[0], n[1], n[2], -float(n @ centre)])


def fit_ground_plane(points, z_max: float = Z_MAX_LYFT, radius: float | None = RADIUS,
                     iterations: int = ITERATIONS, threshold: float = THRESHOLD, seed: int = 0,
                     fast: bool = True, x_max: float | None = None, y_max: float | None = None) -> np.ndarray:
    """Fit the road plane of one scan.

    RANSAC over the points lower than ``z_max`` in the fit region (within ``radius``
    (BEV) of the sensor and inside ``|x| < x_max``, ``|y| < y_max``; the seeds use the
    authors' rectangle, :data:`X_MAX` x :data:`Y_MAX`, without a radius), with
    hypotheses drawn from ``np.random.default_rng(seed)``; the best hypothesis's inliers
    are then refitted by least squares.

    Parameters
    ----------
    points : ndarray of shape (N, 3+), metres, KITTI LiDAR frame
        Extra columns (intensity) are ignored. Never modified.
    z_max : float
        Only points with LiDAR z below this take part (-1.5 m Lyft, -1.3 m nuScenes).
    radius : float or None
        BEV distance from the sensor, metres (None: no disc).
    iterations : int
        Number of RANSAC hypotheses.
    threshold : float
        Inlier distance, metres.
    seed : int
        Seed of the hypotheses: same inputs and seed, same plane.
    fast : bool
        Score hypotheses with the numba kernel (True) or the NumPy reference.

    Returns
    -------
    plane : ndarray of shape (4,), float64
        ``(a, b, c, d)``, unit normal, ``c > 0``.

    Raises
    ------
    DataError
        Fewer than 3 candidate points, or all hypotheses degenerate.
    """
    owner = "fit_ground_plane"
    check_param("radius", radius, radius is None or radius > 0, "a float in (0, inf) or None", owner)
    for name, v in (("x_max", x_max), ("y_max", y_max)):
        check_param(name, v, v is None or v > 0, "a float in (0, inf) or None", owner)
    check_param("threshold", threshold, threshold > 0, "a float in (0, inf)", owner)
    check_param("iterations", iterations, isinstance(iterations, (int, np.integer)) and iterations >= 1,
                "an int >= 1", owner)
    pts = _check_points(points, owner)
    cand = pts[_candidates(pts, z_max, radius, x_max, y_max)]
    if len(cand) < 3:
        region = " and ".join(([f"within {radius} m of the sensor"] if radius is not None else [])
                              + ([f"inside |x| < {x_max} m, |y| < {y_max} m"]
                                 if x_max is not None or y_max is not None else [])) or "in the scan"
        raise DataError(f"{owner}: only {len(cand)} points below z = {z_max} m {region}; "
                        f"cannot fit a ground plane")
    hyp = draw_hypotheses(len(cand), int(iterations), seed)
    if fast:
        best, _ = _ransac_inliers_numba(cand, hyp, float(threshold))
    else:
        best, _ = ransac_inliers_reference(cand, hyp, float(threshold))
    if best < 0:
        raise DataError(f"{owner}: every RANSAC hypothesis was degenerate (collinear points)")
    i, j, k = hyp[best]
    n, d = _hypothesis_plane(cand[i], cand[j], cand[k])
    inliers = cand[np.abs(cand @ n + d) < threshold]
    return _refit(inliers) if len(inliers) >= 3 else np.array([n[0], n[1], n[2], d])


def height_above_plane(points, plane) -> np.ndarray:
    """Signed height of points above the plane.

    Parameters
    ----------
    points : ndarray of shape (N, 3+), metres
    plane : array-like of shape (4,), unit normal up

    Returns
    -------
    ndarray of shape (N,), float64, metres (negative below the plane)
    """
    pts = np.asarray(points, np.float64)[:, :3]
    a, b, c, d = np.asarray(plane, np.float64)
    return pts[:, 0] * a + pts[:, 1] * b + pts[:, 2] * c + d


def ground_z(plane, x, y):
    """LiDAR z of the plane below BEV positions ``x, y`` (arrays of the same shape)."""
    a, b, c, d = np.asarray(plane, np.float64)
    return -(a * np.asarray(x, np.float64) + b * np.asarray(y, np.float64) + d) / c


def remove_ground(points, plane, margin: float = GROUND_MARGIN, x_max: float | None = None,
                  y_max: float | None = None) -> np.ndarray:
    """(N,) bool: the points kept for clustering.

    A point is ground (dropped) when it is less than ``margin`` metres above the plane
    and inside the rectangle ``|x| < x_max``, ``|y| < y_max`` (None: everywhere) --
    the authors remove ground only where they fitted it, so that a plane is never
    extrapolated onto hills or ramps far from the car.
    """
    ground = height_above_plane(points, plane) < margin
    if x_max is not None or y_max is not None:
        ground &= in_region(points, x_max, y_max)
    return ~ground


def plane_to_camera(plane, calib) -> np.ndarray:
    """The plane in the rectified camera frame, OpenPCDet road-plane convention.

    OpenPCDet's ``get_road_plane`` reads ``a b c d`` of the camera frame and flips it so
    that ``b < 0`` (camera y points down, so the up normal has negative y).

    Parameters
    ----------
    plane : array-like of shape (4,), LiDAR frame
    calib : modest_bench.kitti.Calib

    Returns
    -------
    ndarray of shape (4,), unit normal with ``b <= 0``
    """
    plane = np.asarray(plane, np.float64)
    # a plane is a covector: pi . [x, 1] = 0 with x_rect = M x_lidar  =>  pi_rect = M^-T pi
    # (inverse, not transpose: KITTI's rounded R0/Tr are not exactly orthonormal)
    rect = np.linalg.inv(calib.velo_to_rect_matrix()).T @ plane
    n_rect, d_rect = rect[:3], rect[3]
    out = np.append(n_rect, d_rect) / np.linalg.norm(n_rect)
    return -out if out[1] > 0 else out


def plane_from_camera(plane_rect, calib) -> np.ndarray:
    """Inverse of :func:`plane_to_camera`: a camera-frame plane -> LiDAR frame, ``c > 0``."""
    plane_rect = np.asarray(plane_rect, np.float64)
    lidar = calib.velo_to_rect_matrix().T @ plane_rect
    n, d = lidar[:3], lidar[3]
    out = np.append(n, d) / np.linalg.norm(n)
    return -out if out[2] < 0 else out


def write_plane_file(path, plane_rect) -> None:
    """Write a camera-frame plane in the KITTI/OpenPCDet ``planes/ID.txt`` layout."""
    from modest_bench.io_utils import write_text

    vals = " ".join(repr(float(v)) for v in np.asarray(plane_rect, np.float64))
    write_text(path, f"# Plane\nWidth 4\nHeight 1\n{vals}\n")
