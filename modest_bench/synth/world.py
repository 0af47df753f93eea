"""The static world of one district: a ring road, uneven ground and background structure.

A district is a rounded-rectangle ring road (a loop, so routes are driven again on other
days, in both directions) in its own local frame (metres, centred on the district;
world = local + ``District.origin``). Positions along the road are the arc length ``s``
of the centre line, counter-clockwise, and a signed lateral ``offset`` (positive = left
of the +s direction = inside the ring).

Cross-section (|offset|, metres), the same on both sides of the centre line::

    0.0-3.5 lane 1 | 3.5-7.0 lane 2 | 7.0-8.5 bike lane | 8.5-11.0 parking | 11.0-11.2 curb
    11.2-11.75 street furniture (poles, signs, bins, hydrants, cabinets, bike racks)
    11.75-13.3 sidewalk (pedestrians walk at 12.3 and 12.95) | 13.35-14.4 trees, bus
    shelters, kiosks, benches | 14.2-15.4 standing room | 15.6+ bushes, hedges, walls,
    fences | 16.5+ building facades with recesses, columns and balconies

The sidewalk is a kerb's height (``SIDEWALK_H``) above the road from the curb to
``SIDEWALK_OUT``, as real sidewalks are: one ground plane no longer holds the whole street.

What stays and what changes (where ephemerality, the PP score, succeeds or fails):
everything in the district mesh (buildings, walls, hedges, trunks, furniture, the
persistent construction zone) is drawn once from the district's seed and is the same on
every traversal; ``foliage`` (crowns, loose bushes) stands in the same place every day
but its leaf clumps are laid out anew on every drive (traffic.py), so it is only partly
persistent; the mobile objects and the clutter of the day (traffic.py; the bulky part of
it, skips and food carts in parking slots, is vehicle-sized and becomes MODEST's false
seeds, as in real logs) change on every drive, except the persistent parked cars. The
mobile objects never intersect the mesh.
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
WALK_BANDS = (12.3, 12.95)   # walking pedestrians: band 0 drives +s, band 1 -s
TREE_OFFSET = 13.9
STANDING = (14.6, 14.9)
BACKDROP = 15.6
FACADE = 16.5
FURNITURE = 11.45
SIDEWALK_H = 0.14
SIDEWALK_OUT = 17.0


def lift(offset):
    """Height of the walking surface above the terrain at a lateral ``offset``: the
    sidewalk band is a kerb's height up, the road is not."""
    a = np.abs(np.asarray(offset, np.float64))
    return np.where((a >= CURB[0]) & (a <= SIDEWALK_OUT), SIDEWALK_H, 0.0)

# reflectivity of each material, in [0, 1] (drives LiDAR intensity)
REFLECTIVITY = {"ground": 0.22, "curb": 0.4, "building": 0.55, "wall": 0.45, "fence": 0.65,
                "trunk": 0.3, "crown": 0.33, "pole": 0.7, "sign": 0.95, "bush": 0.3, "bollard": 0.6,
                "sidewalk": 0.25, "furniture": 0.5, "glass": 0.15}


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

    def offset_of(self, x, y) -> np.ndarray:
        """Signed lateral offset (positive inside the ring) of local points: minus the
        signed distance to the centre line, a rounded rectangle."""
        qx = np.abs(np.asarray(x, np.float64)) - (self.a - self.r)
        qy = np.abs(np.asarray(y, np.float64)) - (self.b - self.r)
        d = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) + np.minimum(np.maximum(qx, qy), 0.0) - self.r
        return -d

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
    ring: "Ring | None" = None
    camber: float = 0.0  # cross slope of the road, falling from the centre line to the curbs

    def height(self, x, y):
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        z = self.z0 + self.slope[0] * x + self.slope[1] * y
        if self.ring is not None and self.camber:
            # the road's crown: rain runs off to the gutters, 2 % across
            z = z - self.camber * np.minimum(np.abs(self.ring.offset_of(x, y)), CURB[0])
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
    foliage: list = field(default_factory=list)  # (shape, l, w, h, s, offset): redrawn every drive
    crossings: list = field(default_factory=list)  # s of the pedestrian crossings
    no_parking: list = field(default_factory=list)  # (side, s_lo, s_hi): crossings, construction

    def parking_blocked(self, side: int, s_lo: float, s_hi: float) -> bool:
        P = self.ring.perimeter
        mid, half = 0.5 * (s_lo + s_hi), 0.5 * (s_hi - s_lo)
        return any(sd == side and abs((mid - 0.5 * (a + b) + P / 2) % P - P / 2) < half + 0.5 * (b - a)
                   for sd, a, b in self.no_parking)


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
                                for _ in range(2)), ring=ring, camber=float(rng.uniform(0.015, 0.025)))
    parts, refl = [], []

    def add(mesh, material):
        parts.append(mesh)
        refl.append(np.full(len(mesh[1]), REFLECTIVITY[material], np.float32))

    # finer than the crown of the road, so the mesh follows the camber
    add(_ground_mesh(ground, half_size[0] + margin, half_size[1] + margin, min(ground_step, 1.75), 0.012, rng),
        "ground")

    def put(local_mesh, s, offset, material, yaw=0.0, dz=0.0):
        x, y, h = ring.point(s, offset)
        v, f = local_mesh
        z = float(ground.height(x, y)) + float(lift(offset)) + dz
        add((_place(v, float(x), float(y), float(h) + yaw, z), f), material)

    P = ring.perimeter
    foliage = []
    # pedestrian crossings: no furniture, trees or parked cars there, people wait at the curb
    crossings = [float(c) for c in np.arange(float(rng.uniform(20, 60)), P - 20, float(rng.uniform(90, 140)))]

    def near_crossing(s, half=4.0):
        return any(abs((s - c + P / 2) % P - P / 2) < half for c in crossings)

    for side in (1.0, -1.0):
        add(_sidewalk_mesh(ring, ground, side, rng), "sidewalk")
        # curb stones, one piece every 4 m so they follow the corners
        for s in np.arange(0.0, P, 4.0):
            put(meshes.box([-2.0, -0.1, -0.05], [2.0, 0.1, 0.15]), s + 2.0, side * sum(CURB) / 2, "curb", dz=-SIDEWALK_H)
        # backdrop: buildings on straights, walls / fences / hedges / gaps everywhere
        s = float(rng.uniform(0, 10))
        while s < P - 10:
            kind = rng.choice(["building", "wall", "fence", "hedge", "gap"], p=[0.5, 0.13, 0.12, 0.17, 0.08])
            length = float(rng.uniform(12, 40))
            if kind == "building" and not np.all(ring.is_straight(np.linspace(s, s + length, 8))):
                kind = "hedge"
            if kind == "building":
                depth, height = float(rng.uniform(8, 14)), float(rng.uniform(5, 18))
                setback = FACADE + float(rng.uniform(0, 3))
                put(_facade(length, depth, height, side, rng), s + length / 2, side * setback, "building",
                    dz=-SIDEWALK_H)
            elif kind in ("wall", "fence"):
                height = float(rng.uniform(0.6, 2.5)) if kind == "wall" else float(rng.uniform(1.0, 1.8))
                thick = float(rng.uniform(0.2, 0.45)) if kind == "wall" else 0.06
                off = side * (BACKDROP + float(rng.uniform(0.2, 0.8)))
                for u in np.arange(0.0, length, 3.0):
                    piece = min(3.0, length - u)
                    put(meshes.box([-piece / 2, -thick / 2, -0.1], [piece / 2, thick / 2, height]),
                        s + u + piece / 2, off, kind)
                    if kind == "fence":
                        put(meshes.cylinder(0, 0, -0.1, height + 0.1, 0.05, 4), s + u, off, "pole")
                    elif rng.random() < 0.3:  # pillars along a wall
                        put(meshes.box([-0.25, -thick / 2 - 0.1, -0.1], [0.25, thick / 2 + 0.1, height + 0.3]),
                            s + u, off, "wall")
            elif kind == "hedge":
                # trimmed hedges are lumpy and of uneven height; loose bushes are foliage
                hh = float(rng.uniform(0.6, 1.9))
                for u in np.arange(0.0, length, float(rng.uniform(0.8, 1.6))):
                    r = float(rng.uniform(0.4, 0.8))
                    hz = hh * float(rng.uniform(0.8, 1.15))
                    off = side * (BACKDROP + r + float(rng.uniform(0, 0.5)))
                    if rng.random() < 0.35:
                        foliage.append(("bush", 2 * r * 1.3, 2 * r, hz + 0.3, s + u, off))
                    else:
                        put(meshes.ellipsoid([0, 0, hz / 2], [r * 1.2, r, hz / 2 + 0.05], 4, 8), s + u, off, "bush")
            if kind in ("gap", "fence", "hedge") and rng.random() < 0.6:
                # a yard tree behind: a crown down to the ground, a few metres tall
                for u in np.arange(float(rng.uniform(1, 6)), length, float(rng.uniform(6, 14))):
                    a = float(rng.uniform(2.0, 5.0))
                    foliage.append(("bush", a * float(rng.uniform(0.8, 1.2)), a, float(rng.uniform(3.0, 8.0)), s + u,
                                    side * (SIDEWALK_OUT + 0.4 + a / 2 + float(rng.uniform(0, 2)))))
            s += length + float(rng.uniform(1, 6))
        # street trees: a trunk (static) and a crown (foliage, redrawn every drive); the
        # crown's bottom stays above 2.3 m, so pedestrians and parked cars pass under it
        trees = []
        for s in np.arange(float(rng.uniform(0, 8)), P, 12.0):
            if rng.random() < 0.25 or near_crossing(s):
                continue
            s_t = s + float(rng.uniform(-2, 2))
            trees.append(s_t)
            trunk_r, crown = float(rng.uniform(0.12, 0.3)), float(rng.uniform(1.3, 2.6))
            bottom = 2.4 + float(rng.uniform(0, 1.2))
            top = bottom + 2 * 0.9 * crown
            lean = float(rng.uniform(-0.3, 0.3))
            put(meshes.cylinder(0, 0, -0.1, bottom + 0.8, trunk_r, 8), s_t, side * TREE_OFFSET, "trunk")
            if rng.random() < 0.4:  # a fork: a second trunk into the crown
                put(meshes.cylinder(0.2, 0.0, bottom - 0.8, bottom + 1.2, 0.7 * trunk_r, 6), s_t, side * TREE_OFFSET,
                    "trunk")
            foliage.append(("crown", 2 * crown * float(rng.uniform(0.85, 1.2)), 2 * crown, top, s_t + lean,
                            side * TREE_OFFSET))
            if rng.random() < 0.3:  # a shrub bed at the foot of the tree
                foliage.append(("bush", float(rng.uniform(0.8, 1.6)), float(rng.uniform(0.6, 1.0)),
                                float(rng.uniform(0.5, 1.1)), s_t + 1.2, side * (TREE_OFFSET + 0.2)))
        # poles (lights) and signs at the curb, bollards: thin, tall or small clutter
        for s in np.arange(float(rng.uniform(0, 20)), P, 30.0):
            s_p = s + float(rng.uniform(-3, 3))
            if near_crossing(s_p, 2.0):
                continue
            if rng.random() < 0.45:
                panels = [meshes.cylinder(0, 0, -0.1, 3.0, 0.04, 6), meshes.box([-0.02, -0.35, 2.2], [0.02, 0.35, 2.9])]
                if rng.random() < 0.5:  # a second sign below the first
                    panels.append(meshes.box([-0.02, -0.3, 1.6], [0.02, 0.3, 2.1]))
                put(meshes.merge(panels), s_p, side * FURNITURE, "sign", yaw=float(rng.choice([0.0, np.pi])))
            else:
                put(meshes.merge([meshes.cylinder(0, 0, -0.1, float(rng.uniform(6, 9)), 0.1, 8),
                                  meshes.box([-0.15, -0.15, -0.1], [0.15, 0.15, 0.6])]), s_p, side * FURNITURE,
                    "pole")
            if rng.random() < 0.4:
                put(meshes.cylinder(0, 0, -0.05, float(rng.uniform(0.6, 1.0)), 0.12, 8),
                    s_p + float(rng.uniform(4, 10)), side * 11.5, "bollard")
        # street furniture between the trees, which the seed stage sees as objects: bus
        # shelters, kiosks, benches, fixed bins, hydrants, utility cabinets, bike racks
        for s_t in trees:
            s_f = s_t + 6.0 + float(rng.uniform(-0.8, 0.8))
            if near_crossing(s_f):
                continue
            kind = rng.choice(["shelter", "kiosk", "bench", "bin", "cabinet", "hydrant", "planter", "none"],
                              p=[0.08, 0.04, 0.16, 0.14, 0.1, 0.08, 0.1, 0.3])
            off = side * (TREE_OFFSET + 0.0)
            if kind == "shelter":
                put(_shelter(rng), s_f, off, "glass", yaw=0.0 if side > 0 else np.pi)
            elif kind == "kiosk":
                a, b = float(rng.uniform(1.6, 2.6)), float(rng.uniform(0.8, 0.9))
                put(meshes.box([-a / 2, -b / 2, 0.0], [a / 2, b / 2, float(rng.uniform(2.2, 2.8))]), s_f, off, "furniture")
            elif kind == "bench":
                put(_bench(float(rng.uniform(1.5, 2.2))), s_f, off, "furniture", yaw=0.0 if side > 0 else np.pi)
            elif kind == "planter":
                a = float(rng.uniform(0.8, 1.6))
                put(meshes.box([-a / 2, -0.4, 0.0], [a / 2, 0.4, float(rng.uniform(0.4, 0.7))]), s_f, off, "wall")
                foliage.append(("bush", a, 0.8, float(rng.uniform(0.9, 1.5)), s_f, off))
            elif kind in ("bin", "cabinet", "hydrant"):
                a, b, c = {"bin": (0.6, 0.6, 1.1), "cabinet": (0.9, 0.45, 1.4), "hydrant": (0.35, 0.35, 0.8)}[kind]
                jit = float(rng.uniform(0.85, 1.2))
                put(meshes.box([-a * jit / 2, -b / 2, 0.0], [a * jit / 2, b / 2, c * jit]), s_f,
                    side * (FURNITURE + 0.1), "furniture")
        # crossings: a bollard on either side of the walkway
        for c in crossings:
            for u in (-2.3, 2.3):
                put(meshes.cylinder(0, 0, -0.05, 0.9, 0.1, 8), c + u, side * 11.45, "bollard")
    # construction zones, there for weeks (the same on every drive): fence panels in a
    # parking stretch of one side, with barriers and a skip
    no_parking = [(sd, c - 4.0, c + 4.0) for c in crossings for sd in (1, -1)]
    for _ in range(2):
        s_c, side = float(rng.uniform(0, P)), float(rng.choice([-1.0, 1.0]))
        length = float(rng.uniform(8, 20))
        no_parking.append((int(side), s_c - 2.5, s_c + length + 2.5))
        for u in np.arange(0.0, length, 3.5):
            put(meshes.object_mesh("construction_fence", 3.4, 0.6, 2.0), s_c + u, side * (PARKING + 0.4), "fence")
        put(meshes.box([-2.0, -0.9, 0.0], [2.0, 0.9, 1.5]), s_c + 4.0, side * (PARKING - 0.2), "wall")

    vertices, faces = meshes.merge(parts)
    slots = int(P // PARKING_SLOT)
    persistent = []
    blocked = District(index, np.zeros(3), ring, ground, vertices[:0], faces[:0], np.zeros(0),
                       no_parking=no_parking)
    for side in (1, -1):
        for k in range(slots):
            if rng.random() < persistent_parked_fraction and not blocked.parking_blocked(
                    side, k * PARKING_SLOT, (k + 1) * PARKING_SLOT):
                l, w, h = _car_size(rng)
                persistent.append(("car", l, w, h, (k + 0.5) * PARKING_SLOT + float(rng.uniform(-0.5, 0.5)),
                                   side, float(rng.uniform(-0.03, 0.03))))
    return District(index=index, origin=np.asarray(origin, np.float64), ring=ring, ground=ground,
                    vertices=vertices, faces=faces, reflectivity=np.concatenate(refl),
                    persistent_parked=persistent, parking_slots=slots, foliage=foliage, crossings=crossings,
                    no_parking=no_parking)


def _sidewalk_mesh(ring, ground, side, rng, step=1.0):
    """The raised sidewalk of one side: a strip from the curb to SIDEWALK_OUT, SIDEWALK_H
    above the terrain, sampled every ``step`` metres of arc so it follows the corners."""
    s = np.arange(0.0, ring.perimeter + step / 2, step)
    offs = side * np.array([CURB[0], 0.5 * (CURB[0] + SIDEWALK_OUT), SIDEWALK_OUT])
    xs, ys, zs = [], [], []
    for o in offs:
        x, y, _ = ring.point(s, o)
        xs.append(x)
        ys.append(y)
        zs.append(ground.height(x, y) + SIDEWALK_H + rng.normal(0.0, 0.01, len(s)))
    x, y, z = (np.stack(a, 1) for a in (xs, ys, zs))  # (S, 3)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    n = len(offs)
    i = np.arange(len(s) - 1)[:, None] * n + np.arange(n - 1)[None]
    i = i.ravel()
    f = np.concatenate([np.stack([i, i + n, i + n + 1], 1), np.stack([i, i + n + 1, i + 1], 1)])
    return v, f.astype(np.int32)


def _facade(length, depth, height, side, rng):
    """A building block whose road face has recesses (entrances), columns and balconies."""
    lo_y, hi_y = (0.0, depth) if side > 0 else (-depth, 0.0)
    face = lo_y if side > 0 else hi_y          # the face towards the road
    out = -side                                # towards the road
    parts = [meshes.box([-length / 2, lo_y + side * 0.8, -0.2], [length / 2, hi_y, height]) if side > 0 else
             meshes.box([-length / 2, lo_y, -0.2], [length / 2, hi_y - 0.8, height])]
    # the ground floor's face: wall pieces with recessed doorways between them
    u = -length / 2
    while u < length / 2:
        w = min(float(rng.uniform(2.0, 5.0)), length / 2 - u)
        recess = 0.8 if rng.random() < 0.3 else 0.0
        y0 = face + (side * recess)
        y1 = face + side * 0.8
        parts.append(meshes.box([u, min(y0, y1), -0.2], [u + w, max(y0, y1), min(height, 3.5)]))
        u += w
    if height > 3.5:  # upper floors flush with the ground floor's face
        parts.append(meshes.box([-length / 2, min(face, face + side * 0.8), 3.5],
                                [length / 2, max(face, face + side * 0.8), height]))
    # columns in front of the face, balconies on the upper floors
    if rng.random() < 0.4:
        for u in np.arange(-length / 2 + 1.0, length / 2, float(rng.uniform(3.0, 5.0))):
            parts.append(meshes.box([u - 0.2, min(face, face + out * 0.5), -0.2], [u + 0.2, max(face, face + out * 0.5), 3.6]))
    if height > 6 and rng.random() < 0.6:
        for z in np.arange(3.5, height - 1.5, 3.0):
            for u in np.arange(-length / 2 + 1.5, length / 2 - 2.0, float(rng.uniform(4.0, 7.0))):
                parts.append(meshes.box([u, min(face, face + out * 1.1), z], [u + 2.2, max(face, face + out * 1.1),
                                                                               z + 1.0]))
    return meshes.merge(parts)


def _shelter(rng):
    """A bus shelter: roof on four posts, a back and a side pane, a bench inside."""
    a = float(rng.uniform(3.0, 4.0))
    parts = [meshes.box([-a / 2, -0.4, 2.3], [a / 2, 0.5, 2.45]), meshes.box([-a / 2, 0.42, 0.1], [a / 2, 0.48, 2.3]),
             meshes.box([-a / 2, -0.4, 0.1], [-a / 2 + 0.05, 0.48, 2.3]),
             meshes.box([-a / 2 + 0.4, 0.1, 0.4], [a / 2 - 0.4, 0.42, 0.48])]
    for x in (-a / 2, a / 2 - 0.08):
        for y in (-0.4, 0.42):
            parts.append(meshes.box([x, y, 0.0], [x + 0.08, y + 0.08, 2.3]))
    return meshes.merge(parts)


def _bench(a):
    """A park bench: seat, backrest, two legs."""
    return meshes.merge([meshes.box([-a / 2, -0.25, 0.42], [a / 2, 0.25, 0.47]),
                         meshes.box([-a / 2, 0.2, 0.5], [a / 2, 0.25, 0.85]),
                         meshes.box([-a / 2 + 0.1, -0.25, 0.0], [-a / 2 + 0.18, 0.25, 0.42]),
                         meshes.box([a / 2 - 0.18, -0.25, 0.0], [a / 2 - 0.1, 0.25, 0.42])])


def _car_size(rng):
    return (float(np.clip(rng.normal(4.6, 0.3), 3.9, 5.3)), float(np.clip(rng.normal(1.9, 0.1), 1.7, 2.15)),
            float(np.clip(rng.normal(1.6, 0.15), 1.4, 2.0)))
