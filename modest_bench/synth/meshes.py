"""Triangle-mesh primitives and the meshes of mobile objects.

A mesh is a pair ``(vertices (V, 3) float64 metres, faces (F, 3) int32)``. Object
meshes are built in the object's own frame (x along the heading, y left, z up, origin
at the centre of the footprint on the ground), and each is made so that its bounding
box is *exactly* the annotated box: ``[-l/2, l/2] x [-w/2, w/2] x [0, h]``. The GT box
is therefore tight by construction, not fitted afterwards.
"""

from __future__ import annotations

import numpy as np

# Object shapes, one per annotated category group (the writers map them to each
# dataset's category names).
SHAPES = ("car", "truck", "bus", "other_vehicle", "emergency_vehicle", "pedestrian",
          "bicycle", "motorcycle")
# Movable clutter that changes between traversals but is no mobile-object class (wheelie
# bins, traffic cones, road barriers): it makes seeds imperfect, as in real logs.
CLUTTER = ("trash_bin", "traffic_cone", "barrier", "parked_bicycle", "construction_fence")
# Bulky clutter of the day: a builder's skip, portable toilets, a food cart, a wrapped pallet
# of deliveries. On real streets these stand in a parking slot for a day or a week, so they
# are ephemeral across traversals and vehicle-sized: the false seeds the PP score cannot
# reject (MODEST's own failure mode, paper Fig. 7).
BULKY = ("skip", "portable_toilet", "food_cart", "pallet")
# Foliage of one day (meshes.foliage): a porous crown or bush whose leaf clumps lie
# differently on every drive (wind, growth, pruning), so its points persist only partly.
FOLIAGE = ("crown", "bush")


def box(lo, hi):
    """Axis-aligned box from corner ``lo`` (3,) to corner ``hi`` (3,): 8 vertices, 12 faces."""
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    v = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]], [lo[0], hi[1], lo[2]],
                  [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]], [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]])
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], np.int32)
    return v, f


def cylinder(cx, cy, z0, z1, radius, sections: int = 8):
    """Vertical prism with ``sections`` sides approximating a cylinder.

    The polygon's vertices lie on the circle, so the mesh stays inside radius ``radius``.
    """
    a = np.arange(sections) * (2 * np.pi / sections)
    ring = np.stack([cx + radius * np.cos(a), cy + radius * np.sin(a)], 1)
    v = np.concatenate([np.c_[ring, np.full(sections, z0)], np.c_[ring, np.full(sections, z1)],
                        [[cx, cy, z0], [cx, cy, z1]]])
    i = np.arange(sections)
    j = (i + 1) % sections
    side = np.concatenate([np.stack([i, j, j + sections], 1), np.stack([i, j + sections, i + sections], 1)])
    bottom = np.stack([np.full(sections, 2 * sections), j, i], 1)
    top = np.stack([np.full(sections, 2 * sections + 1), i + sections, j + sections], 1)
    return v, np.concatenate([side, bottom, top]).astype(np.int32)


def ellipsoid(centre, radii, rings: int = 6, sections: int = 8):
    """UV ellipsoid with semi-axes ``radii`` (3,); vertices lie on the surface, and with an
    even ``rings`` and ``sections`` a multiple of 4 its extremes are exactly ``centre +- radii``."""
    centre = np.asarray(centre, np.float64)
    radii = np.asarray(radii, np.float64)
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.arange(sections) * (2 * np.pi / sections)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring_v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    v = np.concatenate([[[0, 0, 1]], ring_v, [[0, 0, -1]]]) * radii + centre
    faces = []
    n_r = rings - 1
    top, bottom = 0, 1 + n_r * sections
    for s in range(sections):
        s2 = (s + 1) % sections
        faces.append([top, 1 + s, 1 + s2])
        faces.append([bottom, 1 + (n_r - 1) * sections + s2, 1 + (n_r - 1) * sections + s])
        for r in range(n_r - 1):
            a, b = 1 + r * sections + s, 1 + r * sections + s2
            c, d = a + sections, b + sections
            faces.append([a, c, d])
            faces.append([a, d, b])
    return v, np.asarray(faces, np.int32)


def _clump_template():
    return ellipsoid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 4, 4)


def foliage(shape: str, l: float, w: float, h: float, seed: int):
    """Porous foliage inside an ellipsoid envelope, as leaf clumps laid out from ``seed``.

    ``crown``: the envelope spans heights [0.42 h, h] (a street tree's crown above its
    trunk); ``bush``: [0, h]. Clumps of 0.2-0.45 m fill about half of the envelope's
    volume, so rays go through gaps to clumps behind, as in real leaves.
    """
    rng = np.random.default_rng(seed)
    z0 = 0.42 * h if shape == "crown" else 0.0
    radii = np.array([l / 2, w / 2, (h - z0) / 2])
    centre = np.array([0.0, 0.0, (h + z0) / 2])
    n = int(np.clip(0.5 * np.prod(radii) * 4.19 / 0.12, 6, 160))
    size = rng.uniform(0.2, 0.45, (n, 1)) * rng.uniform(0.7, 1.3, (n, 3))
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    # more clumps near the envelope's surface, where the leaves get the light
    frac = rng.uniform(0.35, 1.0, (n, 1)) ** 0.5
    pos = centre + u * frac * np.maximum(radii - size, 0.05)
    v0, f0 = _clump_template()
    v = (v0[None] * size[:, None, :] + pos[:, None, :]).reshape(-1, 3)
    f = (f0[None] + (np.arange(n) * len(v0))[:, None, None]).reshape(-1, 3)
    return v, f.astype(np.int32)


def merge(parts):
    """Concatenate meshes into one (vertices, faces)."""
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    if not vs:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
    return np.concatenate(vs), np.concatenate(fs).astype(np.int32)


def object_mesh(shape: str, l: float, w: float, h: float):
    """Mesh of a mobile object whose bounding box is exactly ``l x w x h``.

    Parameters
    ----------
    shape : one of :data:`SHAPES`
    l, w, h : float, metres (length along the heading, width, height)

    Returns
    -------
    vertices : ndarray (V, 3), object frame (origin: footprint centre on the ground)
    faces : ndarray (F, 3) int32
    """
    hl, hw = l / 2, w / 2
    if shape in ("car", "emergency_vehicle", "other_vehicle"):
        # wheels, a body with ground clearance, a cabin set back from the bonnet
        wheel_r = min(0.36, 0.22 * h)
        parts = [box([-hl, -hw, 0.55 * wheel_r], [hl, hw, 0.58 * h]),
                 box([-0.42 * l, -0.44 * w, 0.58 * h], [0.16 * l, 0.44 * w, h])]
        for sx in (-0.32 * l, 0.32 * l):
            for sy in (-hw + 0.12, hw - 0.12):
                parts.append(box([sx - wheel_r, sy - 0.11, 0.0], [sx + wheel_r, sy + 0.11, 2 * wheel_r]))
        if shape == "emergency_vehicle":
            parts.append(box([-0.05 * l, -0.3 * w, h - 0.06], [0.05 * l, 0.3 * w, h]))
        return merge(parts)
    if shape in ("truck", "bus"):
        wheel_r = 0.5
        if shape == "truck":
            cab_l = min(2.3, 0.3 * l)
            parts = [box([hl - cab_l, -hw, 0.4], [hl, hw, 0.8 * h]),            # cab
                     box([-hl, -hw, 0.9], [hl - cab_l - 0.25, hw, h]),           # cargo box
                     box([-hl, -0.35 * w, 0.4], [hl, 0.35 * w, 0.9])]            # chassis
        else:
            parts = [box([-hl, -hw, 0.35], [hl, hw, h])]
        for sx in (-hl + 1.5, hl - 1.6):
            for sy in (-hw + 0.18, hw - 0.18):
                parts.append(box([sx - wheel_r, sy - 0.18, 0.0], [sx + wheel_r, sy + 0.18, 2 * wheel_r]))
        return merge(parts)
    if shape == "pedestrian":
        # two legs, torso, arms at the sides, head; widest across the shoulders. Coarse
        # facets (square prisms) keep the triangle count low: ~150 triangles a person.
        leg_h = 0.47 * h
        head_r = min(0.11, 0.065 * h)
        torso_top = h - 2 * head_r - 0.03
        parts = [cylinder(0.0, -0.1 * w, 0.0, leg_h, 0.08, 4), cylinder(0.0, 0.1 * w, 0.0, leg_h, 0.08, 4),
                 ellipsoid([0, 0, (leg_h + torso_top) / 2], [0.5 * l - 0.05, 0.3 * w, (torso_top - leg_h) / 2 + 0.04],
                           4, 8),
                 cylinder(0.0, -hw + 0.06, leg_h + 0.05, torso_top - 0.05, 0.06, 4),
                 cylinder(0.0, hw - 0.06, leg_h + 0.05, torso_top - 0.05, 0.06, 4),
                 ellipsoid([0, 0, h - head_r], [head_r, head_r, head_r], 4, 4),
                 # feet reach the front and back of the box (walking stride)
                 box([-hl, -0.15 * w, 0.0], [hl, 0.15 * w, 0.08])]
        return merge(parts)
    if shape in ("bicycle", "motorcycle"):
        wheel_r = 0.34 if shape == "bicycle" else 0.32
        parts = [box([-hl, -0.03, 0.0], [-hl + 2 * wheel_r, 0.03, 2 * wheel_r]),   # rear wheel
                 box([hl - 2 * wheel_r, -0.03, 0.0], [hl, 0.03, 2 * wheel_r]),      # front wheel
                 box([-hl + wheel_r, -0.05, wheel_r], [hl - wheel_r, 0.05, wheel_r + 0.35]),  # frame
                 box([hl - wheel_r - 0.1, -hw, wheel_r + 0.55], [hl - wheel_r + 0.05, hw, wheel_r + 0.62]),  # bars
                 ellipsoid([-0.1 * l, 0, 0.5 * (wheel_r + 0.4 + h - 0.22)],
                           [0.18, 0.2, 0.5 * (h - 0.22 - wheel_r - 0.4)], 4, 8),      # rider's body
                 ellipsoid([-0.05 * l, 0, h - 0.11], [0.11, 0.11, 0.11], 4, 4)]       # rider's head
        if shape == "motorcycle":
            parts.append(box([-0.25 * l, -0.18, wheel_r - 0.1], [0.25 * l, 0.18, wheel_r + 0.35]))
        return merge(parts)
    if shape == "trash_bin":
        return merge([box([-hl, -hw, 0.05], [hl - 0.03, hw - 0.03, h - 0.06]),      # body
                      box([-hl, -hw + 0.03, h - 0.06], [hl, hw, h]),               # lid
                      cylinder(-hl + 0.1, 0.0, 0.0, 0.1, 0.05, 4)])                 # wheel
    if shape == "parked_bicycle":
        # a bicycle without rider, leaning on its stand
        wheel_r = min(0.34, h / 2)
        return merge([box([-hl, -0.03, 0.0], [-hl + 2 * wheel_r, 0.03, 2 * wheel_r]),
                      box([hl - 2 * wheel_r, -0.03, 0.0], [hl, 0.03, 2 * wheel_r]),
                      box([-hl + wheel_r, -0.04, wheel_r], [hl - wheel_r, 0.04, wheel_r + 0.3]),
                      box([hl - wheel_r - 0.08, -hw, h - 0.06], [hl - wheel_r, hw, h])])
    if shape == "construction_fence":
        # a mesh fence panel on two feet: the mesh wire returns like a sparse surface
        return merge([box([-hl, -0.02, 0.15], [hl, 0.02, h]), box([-hl, -hw, 0.0], [-hl + 0.6, hw, 0.15]),
                      box([hl - 0.6, -hw, 0.0], [hl, hw, 0.15])])
    if shape == "skip":
        # an open-top steel container with rubble heaped inside, short of the rim
        t = 0.06
        return merge([box([-hl, -hw, 0.0], [hl, hw, 0.12]),
                      box([-hl, -hw, 0.12], [hl, -hw + t, h]), box([-hl, hw - t, 0.12], [hl, hw, h]),
                      box([-hl, -hw, 0.12], [-hl + t, hw, h]), box([hl - t, -hw, 0.12], [hl, hw, h]),
                      box([-hl + t, -hw + t, 0.12], [hl - t, hw - t, 0.65 * h])])
    if shape == "portable_toilet":
        return merge([box([-hl, -hw, 0.0], [hl, hw, 0.1]),
                      box([-hl + 0.03, -hw + 0.03, 0.1], [hl - 0.03, hw - 0.03, h - 0.12]),
                      box([-hl, -hw, h - 0.12], [hl, hw, h])])
    if shape == "food_cart":
        # a trailer kiosk on two wheels with a drawbar and a canopy on four posts
        body = [box([-hl + 0.5, -0.8 * hw, 0.35], [hl, 0.8 * hw, 1.05]),
                box([-hl, -0.05, 0.3], [-hl + 0.5, 0.05, 0.38])]
        wheels = [box([0.2 * hl - 0.3, sy - 0.08, 0.0], [0.2 * hl + 0.3, sy + 0.08, 0.6])
                  for sy in (-0.8 * hw + 0.1, 0.8 * hw - 0.1)]
        posts = [box([px - 0.03, py - 0.03, 1.05], [px + 0.03, py + 0.03, h - 0.08])
                 for px in (-hl + 0.55, hl - 0.05) for py in (-0.8 * hw, 0.8 * hw - 0.06)]
        return merge(body + wheels + posts + [box([-hl + 0.45, -hw, h - 0.08], [hl, hw, h])])
    if shape == "pallet":
        return merge([box([-hl, -hw, 0.0], [hl, hw, 0.14]),
                      box([-hl + 0.04, -hw + 0.04, 0.14], [hl - 0.04, hw - 0.04, h])])
    if shape in FOLIAGE:
        # layout from the size itself: the same crown on one drive, another the next day
        seed = int(np.frombuffer(np.array([l, w, h], np.float64).tobytes(), np.uint32).sum()) % (2 ** 31)
        return foliage(shape, l, w, h, seed)
    if shape == "traffic_cone":
        return merge([box([-hl, -hw, 0.0], [hl, hw, 0.04]),
                      cylinder(0.0, 0.0, 0.04, 0.55 * h, 0.4 * min(l, w), 8),
                      cylinder(0.0, 0.0, 0.55 * h, h, 0.2 * min(l, w), 8)])
    if shape == "barrier":
        return merge([box([-hl, -hw, 0.0], [-hl + 0.08, hw, h - 0.3]), box([hl - 0.08, -hw, 0.0], [hl, hw, h - 0.3]),
                      box([-hl, -0.04, h - 0.3], [hl, 0.04, h])])
    raise ValueError(f"unknown object shape {shape!r}")


GLASS = 0.035  # reflectivity of window glass: most of the light goes through


def face_reflectivity(shape: str, n_faces: int, paint: float) -> np.ndarray:
    """Per-face reflectivity of an object mesh of ``shape``: its ``paint``, except the
    cabin's side windows of cars and vans (the 8 side faces of the cabin box, faces 16-23
    of :func:`object_mesh`), which are glass and return little (lidar.DARK)."""
    r = np.full(n_faces, paint, np.float32)
    if shape in ("car", "emergency_vehicle", "other_vehicle"):
        r[16:24] = GLASS
    return r


def bounds(vertices):
    """(lo (3,), hi (3,)) of a vertex array."""
    return vertices.min(0), vertices.max(0)
