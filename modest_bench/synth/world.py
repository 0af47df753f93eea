"""The static world of one district: a ring road, uneven ground and background structure.

A district is a rounded-rectangle ring road (a loop, so routes are driven again on other
days, in both directions) in its own local frame (metres, centred on the district;
world = local + ``District.origin``). Positions along the road are the arc length ``s``
of the centre line, counter-clockwise, and a signed lateral ``offset`` (positive = left
of the +s direction = inside the ring).

Cross-section (|offset|, metres), the same on both sides of the centre line::

    0.0-3.5 lane 1 | 3.5-7.0 lane 2 | 7.0-8.5 bike lane | 8.5-11.0 parking | 11.0-11.2 curb
    11.2-13.3 sidewalk (pedestrians walk at 12.1 and 12.9) | 13.9 trees | 14.2-15.4 standing room
    15.6+ bushes, walls, fences | 16.5+ building facades

Everything static is drawn once per district from the district's seed, so it is the same
on every traversal; the mobile objects (``traffic.py``) never intersect it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import meshes

LANE_CENTRES = (1.75, 5.25)
BIKE_LANE = 7.75
PARKING = 9.75
PARKING_SLOT = 6.5          # metres of curb per parking slot
CURB = (11.0, 11.2)
WALK_BANDS = (12.1, 12.9)   # walking pedestrians: band 0 drives +s, band 1 -s
TREE_OFFSET = 13.9
STANDING = (14.6, 14.9)
BACKDROP = 15.6
FACADE = 16.5

# reflectivity of each material, in [0, 1] (drives LiDAR intensity)
REFLECTIVITY = {"ground": 0.22, "curb": 0.4, "building": 0.55, "wall": 0.45, "fence": 0.65,
                "trunk": 0.3, "crown": 0.33, "pole": 0.7, "sign": 0.95, "bush": 0.3, "bollard": 0.6}


class Ring:
    """Centre line of a rounded-rectangle loop, parameterised by arc length.

    Parameters
    ----------
    a, b : float
        Half sizes (metres) of the centre line's bounding rectangle along x and y.
    radius : float
        Corner radius, metres.
    """

    def __init__(self, a: float, b: float, radius: float):
        self.a, self.b, self.r = float(a), float(b), float(radius)
        lx, ly = 2 * (a - radius), 2 * (b - radius)
        arc = np.pi * radius / 2
        # (length, kind, start point, start heading): straight or left-turning arc
        pieces, x, y, h = [], -(a - radius), -b, 0.0
        for length in (lx, arc, ly, arc, lx, arc, ly, arc):
            kind = "arc" if length == arc else "line"
            pieces.append((length, kind, x, y, h))
            if kind == "line":
                x, y = x + length * np.cos(h), y + length * np.sin(h)
            else:
                cx, cy = x - radius * np.sin(h), y + radius * np.cos(h)
                h = h + np.pi / 2
                x, y = cx + radius * np.sin(h), cy - radius * np.cos(h)
        self.pieces = pieces
        self.starts = np.cumsum([0.0] + [p[0] for p in pieces])
        self.perimeter = float(self.starts[-1])

    def is_straight(self, s) -> np.ndarray:
        s = np.mod(np.asarray(s, np.float64), self.perimeter)
        k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, 7)
        return np.array([self.pieces[i][1] == "line" for i in np.atleast_1d(k)]).reshape(np.shape(s))

    def point(self, s, offset=0.0):
        """Position and heading on the road.

        Parameters
        ----------
        s : array_like, metres of arc length (taken modulo the perimeter)
        offset : array_like, metres, positive to the left of the +s direction

        Returns
        -------
        x, y : ndarray, local metres
        heading : ndarray, radians, direction of +s
        """
        s = np.mod(np.asarray(s, np.float64), self.perimeter)
        offset = np.broadcast_to(np.asarray(offset, np.float64), s.shape)
        x = np.empty(s.shape)
        y = np.empty(s.shape)
        h = np.empty(s.shape)
        k = np.clip(np.searchsorted(self.starts, s, side="right") - 1, 0, 7)
        for i, (length, kind, x0, y0, h0) in enumerate(self.pieces):
            m = k == i
            if not np.any(m):
                continue
            u = s[m] - self.starts[i]
            if kind == "line":
                x[m], y[m], h[m] = x0 + u * np.cos(h0), y0 + u * np.sin(h0), h0
            else:
                cx, cy = x0 - self.r * np.sin(h0), y0 + self.r * np.cos(h0)
                hh = h0 + u / self.r
                x[m], y[m], h[m] = cx + self.r * np.sin(hh), cy - self.r * np.cos(hh), hh
        x = x - offset * np.sin(h)
        y = y + offset * np.cos(h)
        return x, y, h


@dataclass
class Ground:
    """Gently sloped, undulating terrain: a plane plus two long-wave undulations.

    ``height(x, y)`` is smooth (objects stand on it); the ground *mesh* adds a few cm of
    roughness on top, as real asphalt and LiDAR ranging give.
    """

    z0: float
    slope: tuple
    waves: tuple  # ((amplitude m, wavelength x m, wavelength y m, phase), ...)

    def height(self, x, y):
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        z = self.z0 + self.slope[0] * x + self.slope[1] * y
        for amp, lx, ly, ph in self.waves:
            z = z + amp * np.sin(2 * np.pi * x / lx + ph) * np.cos(2 * np.pi * y / ly + 0.5 * ph)
        return z

    def gradient(self, x, y, eps: float = 0.5):
        gx = (self.height(x + eps, y) - self.height(x - eps, y)) / (2 * eps)
        gy = (self.height(x, y + eps) - self.height(x, y - eps)) / (2 * eps)
        return gx, gy


@dataclass
class District:
    """One district: ring road, ground, static meshes and the persistent parked cars.

    ``vertices`` (V, 3) float64 and ``faces`` (F, 3) int32 are local metres;
    ``reflectivity`` (F,) float32 in [0, 1]; ``persistent_parked`` lists
    ``(shape, l, w, h, s, side, yaw_jitter)`` of cars parked in the same slot every day.
    """

    index: int
    origin: np.ndarray
    ring: Ring
    ground: Ground
    vertices: np.ndarray
    faces: np.ndarray
    reflectivity: np.ndarray
    persistent_parked: list = field(default_factory=list)
    parking_slots: int = 0


def _place(v, x, y, heading, z):
    """Rotate object-frame vertices by ``heading`` and move them to (x, y, z)."""
    c, s = np.cos(heading), np.sin(heading)
    out = np.empty_like(v)
    out[:, 0] = x + c * v[:, 0] - s * v[:, 1]
    out[:, 1] = y + s * v[:, 0] + c * v[:, 1]
    out[:, 2] = z + v[:, 2]
    return out


def _ground_mesh(ground: Ground, half_x, half_y, step, roughness, rng):
    xs = np.arange(-half_x, half_x + step / 2, step)
    ys = np.arange(-half_y, half_y + step / 2, step)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    gz = ground.height(gx, gy) + rng.normal(0.0, roughness, gx.shape)
    v = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)
    nx, ny = len(xs), len(ys)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    b, c, d = a + ny, a + ny + 1, a + 1
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)
    return v, f


def build_district(index: int, origin, seed: int, *, half_size=(130.0, 90.0), corner_radius=40.0,
                   z0: float = 0.0, ground_step: float = 2.5, margin: float = 90.0,
                   persistent_parked_fraction: float = 0.15) -> District:
    """Draw a district's static world from ``seed`` (deterministic).

    Parameters
    ----------
    index : district number (part of the random stream)
    origin : (2,) or (3,) world position of the local origin, metres
    seed : int
    half_size : (a, b) half sizes of the ring's centre line, metres
    corner_radius : metres
    z0 : ground height at the origin, metres (local; world z adds origin[2])
    ground_step : ground mesh spacing, metres
    margin : ground extends this far beyond the ring, metres
    persistent_parked_fraction : share of parking slots holding the same car every day
    """
    rng = np.random.default_rng([seed, 7001, index])
    ring = Ring(half_size[0], half_size[1], corner_radius)
    ground = Ground(z0=z0, slope=(float(rng.uniform(-0.012, 0.012)), float(rng.uniform(-0.012, 0.012))),
                    waves=tuple((float(rng.uniform(0.2, 0.5)), float(rng.uniform(150, 260)),
                                 float(rng.uniform(150, 260)), float(rng.uniform(0, 2 * np.pi)))
                                for _ in range(2)))
    parts, refl = [], []

    def add(mesh, material):
        parts.append(mesh)
        refl.append(np.full(len(mesh[1]), REFLECTIVITY[material], np.float32))

    add(_ground_mesh(ground, half_size[0] + margin, half_size[1] + margin, ground_step, 0.012, rng), "ground")

    def put(local_mesh, s, offset, material, yaw=0.0, dz=0.0):
        x, y, h = ring.point(s, offset)
        v, f = local_mesh
        add((_place(v, float(x), float(y), float(h) + yaw, float(ground.height(x, y)) + dz), f), material)

    P = ring.perimeter
    for side in (1.0, -1.0):
        # curb stones, one piece every 4 m so they follow the corners
        for s in np.arange(0.0, P, 4.0):
            put(meshes.box([-2.0, -0.1, -0.05], [2.0, 0.1, 0.15]), s + 2.0, side * sum(CURB) / 2, "curb")
        # backdrop: buildings on straights, walls / fences / hedges / gaps everywhere
        s = float(rng.uniform(0, 10))
        while s < P - 10:
            kind = rng.choice(["building", "wall", "fence", "hedge", "gap"], p=[0.55, 0.12, 0.12, 0.13, 0.08])
            length = float(rng.uniform(12, 40))
            if kind == "building" and not np.all(ring.is_straight(np.linspace(s, s + length, 8))):
                kind = "hedge"
            if kind == "building":
                depth, height = float(rng.uniform(8, 14)), float(rng.uniform(5, 18))
                setback = FACADE + float(rng.uniform(0, 3))
                # local frame: x along the road, y towards the road's left; the facade faces the road
                lo_y, hi_y = (0.0, depth) if side > 0 else (-depth, 0.0)
                put(meshes.box([-length / 2, lo_y, -0.2], [length / 2, hi_y, height]), s + length / 2,
                    side * setback, "building")
            elif kind in ("wall", "fence"):
                height = float(rng.uniform(1.2, 2.5)) if kind == "wall" else float(rng.uniform(1.0, 1.6))
                thick = 0.3 if kind == "wall" else 0.06
                off = side * (BACKDROP + float(rng.uniform(0.2, 0.8)))
                for u in np.arange(0.0, length, 3.0):
                    piece = min(3.0, length - u)
                    put(meshes.box([-piece / 2, -thick / 2, -0.1], [piece / 2, thick / 2, height]),
                        s + u + piece / 2, off, kind)
                    if kind == "fence":
                        put(meshes.cylinder(0, 0, -0.1, height + 0.1, 0.05, 4), s + u, off, "pole")
            elif kind == "hedge":
                for u in np.arange(0.0, length, float(rng.uniform(1.2, 2.4))):
                    r = float(rng.uniform(0.35, 0.8))
                    put(meshes.ellipsoid([0, 0, r * 0.8], [r, r, r * 0.9], 4, 8), s + u,
                        side * (BACKDROP + r + float(rng.uniform(0, 0.6))), "bush")
            s += length + float(rng.uniform(1, 6))
        # street trees: trunk + crown; the crown's bottom stays above 2.3 m, so pedestrians
        # and parked cars pass under it
        for s in np.arange(float(rng.uniform(0, 8)), P, 12.0):
            if rng.random() < 0.3:
                continue
            s_t = s + float(rng.uniform(-2, 2))
            trunk_r, crown = float(rng.uniform(0.12, 0.25)), float(rng.uniform(1.3, 2.4))
            centre_z = 2.3 + 0.9 * crown + float(rng.uniform(0, 0.8))
            put(meshes.cylinder(0, 0, -0.1, centre_z, trunk_r, 8), s_t, side * TREE_OFFSET, "trunk")
            put(meshes.ellipsoid([0, 0, centre_z], [crown, crown, 0.9 * crown]), s_t, side * TREE_OFFSET, "crown")
        # poles (lights) and signs at the curb, bollards: thin, tall or small clutter
        for s in np.arange(float(rng.uniform(0, 20)), P, 30.0):
            s_p = s + float(rng.uniform(-3, 3))
            if rng.random() < 0.35:
                put(meshes.merge([meshes.cylinder(0, 0, -0.1, 2.9, 0.04, 6),
                                  meshes.box([-0.02, -0.35, 2.2], [0.02, 0.35, 2.9])]), s_p, side * 11.45,
                    "sign", yaw=float(rng.choice([0.0, np.pi])))
            else:
                put(meshes.cylinder(0, 0, -0.1, float(rng.uniform(6, 9)), 0.1, 8), s_p, side * 11.45, "pole")
            if rng.random() < 0.4:
                put(meshes.cylinder(0, 0, -0.05, float(rng.uniform(0.6, 1.0)), 0.12, 8),
                    s_p + float(rng.uniform(4, 10)), side * 11.5, "bollard")

    vertices, faces = meshes.merge(parts)
    slots = int(P // PARKING_SLOT)
    persistent = []
    for side in (1, -1):
        for k in range(slots):
            if rng.random() < persistent_parked_fraction:
                l, w, h = _car_size(rng)
                persistent.append(("car", l, w, h, (k + 0.5) * PARKING_SLOT + float(rng.uniform(-0.5, 0.5)),
                                   side, float(rng.uniform(-0.03, 0.03))))
    return District(index=index, origin=np.asarray(origin, np.float64), ring=ring, ground=ground,
                    vertices=vertices, faces=faces, reflectivity=np.concatenate(refl),
                    persistent_parked=persistent, parking_slots=slots)


def _car_size(rng):
    return (float(np.clip(rng.normal(4.6, 0.3), 3.9, 5.3)), float(np.clip(rng.normal(1.9, 0.1), 1.7, 2.15)),
            float(np.clip(rng.normal(1.6, 0.15), 1.4, 2.0)))
