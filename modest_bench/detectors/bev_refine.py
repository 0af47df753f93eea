"""Second stage of the ``bev`` detector: each proposal's bottom and top refitted from the
LiDAR points in and around it, as PointRCNN's second stage refines a proposal from its
inner points (here with a few point statistics and a ridge regression, fitted in closed
form, so it costs seconds on a CPU).

Why: the BEV head sees height only through a few slices of counts, so its z and height
regress towards the mean box of its labels. In self-training that mean is what the next
round learns from, so small vertical errors compound round after round (3D AP falls while
BEV AP rises). The points fix both ends of a box: a mobile object stands on the ground
(the lowest returns around it) and reaches at least as high as its highest return. The
regression learns from the labels how the box ends relate to those measurements (GT boxes
reach above the highest return at range; fitted seed boxes end at it), so it does not
impose one world's habits.

No torch here.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

#: ground cells (m) and how far around a box its ground is looked for (m)
GROUND_CELL = 1.0
GROUND_RING = 2.0
#: the frame's ground plane is fitted to the lowest return of the cells within this
#: range (m): beyond it a scan rarely hits the road, so the plane is extrapolated there
PLANE_RANGE = 40.0
#: a cell whose lowest return lies within this of the plane (m) is a ground cell
GROUND_BAND = 0.2
#: around a box, the cells within this of the frame's plane (m) are its ground candidates,
#: and its ground is this percentile of them: at range the extrapolated plane is off by
#: more than GROUND_BAND, and a cell's lowest return is often above the road (a kerb, the
#: object's own lowest returns, clutter), never below it. Measured on the demo world against
#: GT box bottoms (the median of +0.24 m at 50-80 m becomes +0.07 m; 0-50 m within 1 cm).
LOCAL_BAND = 0.4
LOCAL_PERCENTILE = 20.0
#: footprint margin (m) for a box's inner points, and the band above the ground they may
#: occupy (below: ground returns; above: overhanging trees, signs)
INNER_MARGIN = 0.15
INNER_BAND = (0.15, 4.5)
#: ridge penalty and the fewest matched proposals worth a fit
RIDGE = 1.0
MIN_FIT = 20
#: feature names, in order (documented in :func:`box_features`)
FEATURES = ("one", "pred_bottom", "pred_top", "has_points", "points_bottom", "points_top", "log_points",
            "range")
#: features of one box axis for its extent fit (:func:`box_features`)
EXTENT_FEATURES = ("one", "pred_size", "points_extent")


class PointFrame:
    """One scan's points, indexed for per-box queries (ground cells and a BEV k-d tree)."""

    def __init__(self, points: np.ndarray):
        pts = np.asarray(points, np.float64)[:, :3]
        self.points = pts
        if len(pts):
            self.origin = pts[:, :2].min(0)
            ij = np.floor((pts[:, :2] - self.origin) / GROUND_CELL).astype(np.int64)
            self.shape = tuple(ij.max(0) + 1)
            zmin = np.full(self.shape[0] * self.shape[1], np.inf)
            np.minimum.at(zmin, ij[:, 0] * self.shape[1] + ij[:, 1], pts[:, 2])
            self.zmin = zmin.reshape(self.shape)
            self.tree = cKDTree(pts[:, :2])
            self.plane = self._fit_plane()
        else:
            self.tree, self.plane = None, None

    def _fit_plane(self):
        """``(a, b, c)`` of ``z = a + b x + c y`` through the ground cells, or None.

        Starts from the lowest third of the cells' lowest returns (walls and cars stand
        above the road) and refits to the cells within :data:`GROUND_BAND` of the plane."""
        i, j = np.nonzero(np.isfinite(self.zmin))
        xy = self.origin + (np.column_stack([i, j]) + 0.5) * GROUND_CELL
        z = self.zmin[i, j]
        near = np.hypot(xy[:, 0], xy[:, 1]) < PLANE_RANGE
        xy, z = xy[near], z[near]
        if len(z) < 10:
            return None
        a = np.column_stack([np.ones(len(z)), xy])
        use = z <= np.percentile(z, 33.0)
        coef = None
        for _ in range(4):
            if use.sum() < 10:
                break
            coef = np.linalg.lstsq(a[use], z[use], rcond=None)[0]
            use = np.abs(z - a @ coef) < GROUND_BAND
        return None if coef is None else tuple(float(v) for v in coef)

    def plane_z(self, x, y):
        """The frame's road plane at ``x, y`` (scalars or arrays)."""
        return self.plane[0] + self.plane[1] * x + self.plane[2] * y

    def ground(self, box) -> float:
        """Ground height under ``box``: the frame's plane there, moved to the
        :data:`LOCAL_PERCENTILE` of the ground cells around the box (within
        :data:`LOCAL_BAND` of the plane) where there are any: a local slope, a crowned
        road. NaN without a plane."""
        if self.plane is None:
            return math.nan
        g = self.plane_z(box[0], box[1])
        reach = 0.5 * math.hypot(box[3], box[4]) + GROUND_RING
        lo = np.floor((np.asarray(box[:2]) - reach - self.origin) / GROUND_CELL).astype(np.int64)
        hi = np.floor((np.asarray(box[:2]) + reach - self.origin) / GROUND_CELL).astype(np.int64) + 1
        lo, hi = np.maximum(lo, 0), np.minimum(hi, self.shape)
        if np.any(hi <= lo):
            return float(g)
        # each cell against the plane at the cell, so a slope does not bias the percentile
        ii, jj = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
        cx = self.origin[0] + (ii.ravel() + 0.5) * GROUND_CELL
        cy = self.origin[1] + (jj.ravel() + 0.5) * GROUND_CELL
        cells = self.zmin[lo[0]:hi[0], lo[1]:hi[1]].ravel() - self.plane_z(cx, cy)
        cells = cells[np.abs(cells) < LOCAL_BAND]
        return float(g + np.percentile(cells, LOCAL_PERCENTILE)) if len(cells) else float(g)

    def inner_z(self, box, ground: float) -> np.ndarray:
        """z of the returns inside ``box``'s footprint (plus a margin), in the band above ``ground``."""
        return self.inner(box, ground)[2]

    def inner(self, box, ground: float):
        """``(u, v, z)`` of the returns inside ``box``'s footprint (plus a margin), in the
        band above ``ground``: u along the box's heading and v across it, from its centre."""
        empty = (np.zeros(0), np.zeros(0), np.zeros(0))
        if self.tree is None:
            return empty
        # the radius reaches the corners of the footprint grown by the margin on every side
        idx = self.tree.query_ball_point(box[:2], 0.5 * math.hypot(box[3] + 2 * INNER_MARGIN, box[4] + 2 * INNER_MARGIN))
        if not idx:
            return empty
        p = self.points[np.sort(np.asarray(idx, np.int64))]
        c, s = math.cos(box[6]), math.sin(box[6])
        dx, dy = p[:, 0] - box[0], p[:, 1] - box[1]
        u, v = dx * c + dy * s, -dx * s + dy * c
        ok = ((np.abs(u) <= box[3] / 2 + INNER_MARGIN) & (np.abs(v) <= box[4] / 2 + INNER_MARGIN)
              & (p[:, 2] >= ground + INNER_BAND[0]) & (p[:, 2] <= ground + INNER_BAND[1]))
        return u[ok], v[ok], p[ok, 2]


def box_features(frame: PointFrame, boxes: np.ndarray):
    """Per box: the ground under it, the features of :data:`FEATURES` and, per axis (length,
    width), those of :data:`EXTENT_FEATURES`, from one look at its inner returns. Heights are
    relative to that ground (so a hill or a sensor mounted higher changes nothing).

    ``pred_bottom``/``pred_top``: the proposal's own ends; ``points_bottom``/``points_top``:
    lowest/highest inner return (the proposal's ends where there is none, with
    ``has_points`` 0); ``log_points``: log1p of their count; ``range``: BEV distance / 50 m.
    ``pred_size``: the proposal's size on the axis; ``points_extent``: the extent of its
    inner returns along it (the proposal's size where it holds fewer than two). The extent
    fit takes these two, not counts or range: they are what say how long a box is.

    Returns ``(ground (K,), features (K, F), extents (K, 2, 3))``; a box without ground
    near it gets NaN ground and zero rows.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    ground = np.full(len(boxes), np.nan)
    feats = np.zeros((len(boxes), len(FEATURES)))
    extents = np.zeros((len(boxes), 2, len(EXTENT_FEATURES)))
    for k, b in enumerate(boxes):
        g = frame.ground(b)
        ground[k] = g
        if not math.isfinite(g):
            continue
        bottom, top = b[2] - b[5] / 2 - g, b[2] + b[5] / 2 - g
        u, v, z = frame.inner(b, g)
        has = len(z) > 0
        feats[k] = (1.0, bottom, top, float(has), (z.min() - g) if has else bottom, (z.max() - g) if has else top,
                    math.log1p(len(z)), math.hypot(b[0], b[1]) / 50.0)
        spread = len(u) > 1
        extents[k, 0] = (1.0, b[3], (u.max() - u.min()) if spread else b[3])
        extents[k, 1] = (1.0, b[4], (v.max() - v.min()) if spread else b[4])
    return ground, feats, extents


def fit_extents(extents: np.ndarray, sizes: np.ndarray, groups: np.ndarray) -> list:
    """Per footprint group (:func:`~.bev_data.size_group`: 0 large, 1 small, so the cars'
    intercept does not widen the cyclists), ridge fits of (length, width) from the extents
    of :func:`box_features`; ``None`` for a group with too few samples (its proposals keep
    their size)."""
    out = []
    for g in (0, 1):
        k = groups == g
        fits = [fit(extents[k, a], sizes[k, a:a + 1]) for a in (0, 1)]
        out.append(None if any(c is None for c in fits) else [fits[0][0], fits[1][0]])
    return out


def refine_extents(boxes: np.ndarray, ground: np.ndarray, extents: np.ndarray, coef, groups=None,
                   floor: bool = True) -> np.ndarray:
    """Boxes with length and width from the fitted extents (centre and heading kept);
    unchanged where a box's group has no fit or it has no ground. Sizes stay >= 0.2 m.

    ``coef``: :func:`fit_extents`' list, one entry per group (``groups``: each box's, all 0
    when omitted), or None. ``floor``: no side ends shorter than the extent of the box's
    inner returns along it (:func:`box_features`' ``points_extent``; a box holding fewer
    than two keeps at least its proposal's size). Why: the fit is unbiased against the
    labels it learns from, so it hands their shortness on, and in self-training each round's
    labels are the last round's boxes: they shortened round after round (demo, labels at
    0-30 m -0.22 m against GT in the seeds, -0.62 m at R10). A box shorter than its own
    returns is wrong whatever the labels say; the floor stops that compounding.
    """
    out = np.array(boxes, np.float64).reshape(-1, 7)
    if coef is None or not len(out):
        return out
    groups = np.zeros(len(out), np.int64) if groups is None else np.asarray(groups)
    for g, w in enumerate(coef):
        if w is None:
            continue
        ok = np.isfinite(ground) & (groups == g)
        w = np.asarray(w, np.float64)
        for a in (0, 1):
            size = np.maximum(extents[ok, a] @ w[a], 0.2)
            out[ok, 3 + a] = np.maximum(size, extents[ok, a, 2]) if floor else size
    return out


def contain(frame: PointFrame, boxes: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """Boxes moved along their own axes, by the least distance, so that each holds its inner
    returns (:meth:`PointFrame.inner`: the footprint plus :data:`INNER_MARGIN`); sizes,
    heights and headings kept. An axis along which the returns spread wider than the box
    (no extent floor) is left alone, as is a box with fewer than two returns or no ground.

    Why: the network learns from its labels where a box's centre lies behind the faces it
    sees, and each round it put the centre a few centimetres further from the sensor than
    its labels did (bench preset, cars at 0-30 m, across their width: +0.02-0.04 m a round
    on its own training frames), so by R10 the near boxes sat 0.2 m too far, the side they
    show outside them. Whatever the labels say, a box that leaves its own returns out is
    wrong; moving it back costs its size nothing and stops that compounding.
    """
    out = np.array(boxes, np.float64).reshape(-1, 7)
    for k, b in enumerate(out):
        if not math.isfinite(ground[k]):
            continue
        u, v, _ = frame.inner(b, ground[k])
        if len(u) < 2:
            continue
        shift = []
        for d, size in ((u, b[3]), (v, b[4])):
            lo, hi = d.max() - size / 2, d.min() + size / 2
            # the least move that puts [min, max] inside [-size/2, size/2]: 0 when it is
            shift.append(min(max(0.0, lo), hi) if lo <= hi else 0.0)
        c, s = math.cos(b[6]), math.sin(b[6])
        out[k, 0] += shift[0] * c - shift[1] * s
        out[k, 1] += shift[0] * s + shift[1] * c
    return out


#: :func:`recentre`: the reach of a small box's returns around its centre (m), the band of
#: them above the ground (m), the mean-shift steps, the least returns a step needs, and how
#: far behind their centroid, away from the sensor, the centre is put (m): a LiDAR sees
#: the near half of a person, whose returns' centroid lies in front of the body's axis
RECENTRE_RADIUS = 0.6
RECENTRE_BAND = (0.2, 2.2)
RECENTRE_STEPS = 3
RECENTRE_MIN_POINTS = 3
RECENTRE_BACK = 0.1


def recentre(frame: PointFrame, boxes: np.ndarray, ground: np.ndarray, small: np.ndarray) -> np.ndarray:
    """The ``small`` boxes moved onto their returns: from the box's centre,
    :data:`RECENTRE_STEPS` mean-shift steps over the returns within :data:`RECENTRE_RADIUS`
    (BEV) in :data:`RECENTRE_BAND` above the ground, then :data:`RECENTRE_BACK` further along
    the ray from the sensor. A box whose step finds fewer than :data:`RECENTRE_MIN_POINTS`
    returns, or that has no ground, stays; sizes, heights and headings are kept.

    Why: a head cell is 1 m and a pedestrian 0.6 m, so a centre regressed 0.3 m off misses
    IoU 0.25; the returns say where the person is (supervised, bench preset: pedestrians'
    max recall 28.4 -> 33.3 %).
    """
    out = np.array(boxes, np.float64).reshape(-1, 7)
    if frame.tree is None:
        return out
    for k in np.flatnonzero(np.asarray(small, bool)):
        if not math.isfinite(ground[k]):
            continue
        c = out[k, :2].copy()
        for _ in range(RECENTRE_STEPS):
            idx = frame.tree.query_ball_point(c, RECENTRE_RADIUS)
            p = frame.points[np.sort(np.asarray(idx, np.int64))] if idx else np.zeros((0, 3))
            p = p[(p[:, 2] > ground[k] + RECENTRE_BAND[0]) & (p[:, 2] < ground[k] + RECENTRE_BAND[1])]
            if len(p) < RECENTRE_MIN_POINTS:
                break
            c = p[:, :2].mean(0)
        else:
            r = math.hypot(c[0], c[1])
            out[k, :2] = c + (RECENTRE_BACK / r) * c if r > 0 else c
    return out


def fit(features: np.ndarray, targets: np.ndarray) -> list | None:
    """Ridge fits of each target column (e.g. bottom and top above the ground); ``None``
    when too few samples.

    ``features`` (M, F), ``targets`` (M, T). The intercept is not penalised. Returns T
    lists of F coefficients (plain floats, so they live in a weights-only checkpoint).
    """
    x, y = np.asarray(features, np.float64), np.asarray(targets, np.float64)
    if len(x) < MIN_FIT:
        return None
    pen = np.full(x.shape[1], RIDGE)
    pen[0] = 0.0
    a = x.T @ x + np.diag(pen)
    coef = np.linalg.solve(a, x.T @ y)
    return [[float(v) for v in coef[:, t]] for t in range(coef.shape[1])]


def refine(boxes: np.ndarray, ground: np.ndarray, features: np.ndarray, coef, on_ground: bool = True) -> np.ndarray:
    """Boxes with z and height from the fitted ends; unchanged where ``coef`` is None or a
    box has no ground. Heights stay >= 0.2 m.

    ``on_ground``: the bottom is the ground itself, not the fitted bottom. A mobile object
    stands on the road, in every dataset; what the labels say about bottoms is the least
    trustworthy thing they hold (a fitted seed ends at its lowest return, which at range is
    well above the road), and a learnt bottom passes that float on to the next round."""
    out = np.array(boxes, np.float64).reshape(-1, 7)
    if coef is None or not len(out):
        return out
    ok = np.isfinite(ground)
    w = np.asarray(coef, np.float64)
    bottom = np.zeros(int(ok.sum())) if on_ground else features[ok] @ w[0]
    top = np.maximum(features[ok] @ w[1], bottom + 0.2)
    out[ok, 2] = ground[ok] + (bottom + top) / 2
    out[ok, 5] = top - bottom
    return out


def match(proposals: np.ndarray, labels: np.ndarray, max_dist: float = 1.0) -> np.ndarray:
    """For each proposal, the index of the nearest label centre within ``max_dist`` (BEV),
    or -1; each label is taken at most once, nearest first."""
    p, q = np.asarray(proposals).reshape(-1, 7), np.asarray(labels).reshape(-1, 7)
    out = np.full(len(p), -1, np.int64)
    if not len(p) or not len(q):
        return out
    d = np.linalg.norm(p[:, None, :2] - q[None, :, :2], axis=2)
    used = np.zeros(len(q), bool)
    for flat in np.argsort(d, axis=None, kind="mergesort"):
        i, j = divmod(int(flat), len(q))
        if d[i, j] > max_dist:
            break
        if out[i] < 0 and not used[j]:
            out[i], used[j] = j, True
    return out
