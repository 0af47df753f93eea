"""Mobile objects of one traversal: moving traffic, parked cars, pedestrians, cyclists.

Every traversal (one drive on one day) draws its own mobile objects, except the
*persistent* parked cars of the district, which stand in the same slot on every day
(the case where ephemerality, and so the PP score, cannot tell them from background).
It also draws the clutter of the day (bins, cones, barriers, parked bicycles, and in some
empty parking slots a skip, portable toilets, a food cart or pallets of deliveries: no
mobile-object class, never annotated as one) and lays out the district's foliage anew
(``meshes.foliage``: same place, other leaf clumps). Pedestrians walk alone or in pairs,
stand alone or in groups of 2-4 (a tenth are children), wait at the crossings;
cyclists ride in the bike lanes and, sharing a slow lane, on the road.

Objects never collide: all objects of one lane (or sidewalk band, or bike lane) move at
that lane's common speed along the ring, spaced at least a few metres apart; the ego
car drives in lane 1 at its lane's speed, so nobody drives through it either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import world as W

# (category, shape, share) of vehicles in the lanes
VEHICLE_MIX = (("car", "car", 0.68), ("other_vehicle", "other_vehicle", 0.1), ("truck", "truck", 0.08),
               ("bus", "bus", 0.05), ("emergency_vehicle", "emergency_vehicle", 0.02),
               ("motorcycle", "motorcycle", 0.07))


def object_size(category: str, rng) -> tuple:
    """(l, w, h) metres of a category, from realistic distributions (PROTOCOL.md)."""
    u = rng.uniform
    if category == "car":
        return W._car_size(rng)
    if category == "truck":
        return float(u(6.0, 10.0)), float(u(2.3, 2.6)), float(u(2.8, 3.4))
    if category == "bus":
        return float(u(11.0, 13.0)), float(u(2.8, 3.0)), float(u(3.2, 3.5))
    if category == "other_vehicle":
        return float(u(5.0, 6.2)), float(u(1.95, 2.2)), float(u(1.9, 2.5))
    if category == "emergency_vehicle":
        return float(u(4.8, 5.6)), float(u(1.9, 2.1)), float(u(1.7, 2.0))
    if category == "pedestrian":
        if rng.random() < 0.1:  # a child
            return float(u(0.35, 0.55)), float(u(0.4, 0.55)), float(u(1.0, 1.45))
        return float(u(0.5, 0.85)), float(u(0.55, 0.8)), float(np.clip(rng.normal(1.72, 0.08), 1.5, 1.92))
    if category == "bicycle":
        return float(u(1.6, 1.9)), float(u(0.55, 0.75)), float(u(1.6, 1.85))
    if category == "motorcycle":
        return float(u(1.9, 2.3)), float(u(0.7, 0.9)), float(u(1.4, 1.7))
    if category == "trash_bin":
        a, b = float(u(0.55, 0.75)), float(u(0.55, 0.75))
        return max(a, b), min(a, b), float(u(0.95, 1.15))
    if category == "traffic_cone":
        d = float(u(0.38, 0.45))
        return d, d, float(u(0.55, 0.8))
    if category == "barrier":
        return float(u(1.2, 2.0)), float(u(0.3, 0.5)), float(u(0.9, 1.1))
    if category == "parked_bicycle":
        return float(u(1.6, 1.8)), float(u(0.45, 0.6)), float(u(0.95, 1.1))
    if category == "construction_fence":
        return float(u(3.3, 3.5)), 0.6, float(u(1.9, 2.1))
    if category == "skip":
        return float(u(3.6, 4.3)), float(u(1.7, 1.9)), float(u(1.1, 1.6))
    if category == "portable_toilet":
        return float(u(1.1, 1.25)), float(u(1.1, 1.2)), float(u(2.2, 2.4))
    if category == "food_cart":
        return float(u(2.6, 3.4)), float(u(1.6, 2.0)), float(u(2.2, 2.6))
    if category == "pallet":
        return float(u(1.15, 1.25)), float(u(0.95, 1.05)), float(u(0.9, 1.7))
    if category == "group":  # the footprint of 2-4 people standing together (draw_actors)
        return float(u(1.4, 2.2)), 0.8, 1.8
    raise ValueError(category)


@dataclass
class Actors:
    """The mobile objects of one traversal, as arrays of length K.

    Motion is along the ring: ``s(t) = s0 + direction * speed * t`` at a fixed lateral
    ``offset``; heading is the road's, turned by pi when ``direction < 0``.
    """

    category: list       # dataset-neutral category names (meshes.SHAPES)
    size: np.ndarray     # (K, 3) l, w, h metres
    s0: np.ndarray       # (K,) metres
    offset: np.ndarray   # (K,) metres
    direction: np.ndarray  # (K,) +1 / -1
    speed: np.ndarray    # (K,) m/s, 0 for parked / standing
    yaw_jitter: np.ndarray  # (K,) radians added to the heading
    persistent: np.ndarray  # (K,) bool: parked in the same place every traversal

    def __len__(self):
        return len(self.category)

    def poses(self, district: W.District, t: float):
        """Local poses at time ``t`` (s): x, y, z (ground under the centre), yaw, each (K,)."""
        s = self.s0 + self.direction * self.speed * t
        x, y, h = district.ring.point(s, self.offset)
        yaw = h + np.where(self.direction < 0, np.pi, 0.0) + self.yaw_jitter
        z = district.ground.height(x, y) + W.lift(self.offset)
        return x, y, z, np.mod(yaw + np.pi, 2 * np.pi) - np.pi


def _fill_lane(rng, perimeter, density, min_gap, categories, keep_out=None):
    """Positions s (sorted) and categories of objects spaced along a loop.

    ``density`` objects per 100 m on average; ``keep_out`` (s, half-length) is a stretch
    left empty at t = 0 (the ego car's place in its own lane).
    """
    out = []
    s = float(rng.uniform(0, 30))
    while True:
        cat = categories(rng)
        l, w, h = object_size(cat, rng)
        s += l / 2 + min_gap + float(rng.exponential(100.0 / max(density, 1e-6)))
        if s + l / 2 + min_gap > perimeter:
            break
        if keep_out is not None:
            d = (s - keep_out[0] + perimeter / 2) % perimeter - perimeter / 2
            if abs(d) < keep_out[1] + l / 2:
                s += l / 2
                continue
        out.append((cat, (l, w, h), s))
        s += l / 2
    return out


def _bulky(rng, s, side):
    """One parking slot's bulky clutter of the day, centred at ``s`` on ``side``."""
    kind = str(rng.choice(["skip", "portable_toilet", "food_cart", "pallet"], p=[0.35, 0.2, 0.2, 0.25]))
    out = []
    n = 2 if kind == "portable_toilet" else int(rng.integers(1, 4)) if kind == "pallet" else 1
    for u in np.linspace(-0.8 * (n - 1), 0.8 * (n - 1), n):
        size = object_size(kind, rng)
        off = side * (W.PARKING + float(rng.uniform(-0.3, 0.3)))
        out.append((kind, size, s + u, off, 1, 0.0, float(rng.normal(0, 0.06)), False))
    return out


def _group(rng, length, s, offset, spread=0.35):
    """2-4 people standing together within ``length`` metres of arc at ``s``, facing
    each other, a little apart across the walkway."""
    n = int(rng.integers(2, 5)) if length > 1.2 else int(rng.integers(1, 3))
    rows = []
    for k, u in enumerate(np.linspace(-0.5, 0.5, n) * max(length - 0.6, 0.0)):
        l, w, h = object_size("pedestrian", rng)
        l, w = min(l, 0.6), min(w, 0.65)
        dy = spread * (k % 2) * np.sign(offset)
        rows.append(("pedestrian", (l, w, h), s + u, offset + dy, 1, 0.0, float(rng.uniform(-np.pi, np.pi)), False))
    return rows


def draw_actors(district: W.District, rng, *, ego_s0: float, ego_direction: int, ego_speed: float,
                vehicle_density: float = 1.2, parked_fraction: float = 0.45, pedestrian_density: float = 0.12,
                standing_density: float = 0.1, cyclist_density: float = 0.2, clutter_density: float = 1.0,
                cone_fraction: float = 0.25, bulky_fraction: float = 0.17) -> Actors:
    """Draw the mobile objects of one traversal.

    Parameters
    ----------
    district : the static world they move in
    rng : numpy Generator (the traversal's own stream)
    ego_s0, ego_direction, ego_speed : where the ego car starts (m), which way it drives
        (+1 / -1) and its speed (m/s); its lane keeps a gap of >= 12 m around it
    vehicle_density : vehicles per 100 m of each lane
    parked_fraction : share of the non-persistent parking slots holding a car today
    pedestrian_density : walking pedestrians per 100 m of each sidewalk band
    standing_density : standing pedestrians per 100 m of each side (near walls, bushes)
    cyclist_density : cyclists per 100 m of each bike lane
    clutter_density : bins and barriers per 100 m of each side, among the standing people
    cone_fraction : half the share of the empty parking slots holding cones, a barrier, a fence
        panel or bins put out for collection
    bulky_fraction : share of the empty parking slots holding bulky clutter of the day
        (meshes.BULKY: a skip, two portable toilets, a food cart, pallets of deliveries),
        taken from the slots without small clutter (so at most 1 - 2 * cone_fraction)

    Clutter (meshes.CLUTTER) changes between traversals like the mobile objects, but it is
    no mobile-object class: each format's writer annotates it only if its taxonomy has
    it (nuScenes cones and barriers), never as a mobile object.
    """
    P = district.ring.perimeter
    # the bulky clutter has its own stream, so its share changes nothing else of the day
    bulky_rng = np.random.default_rng(rng.integers(2 ** 63))
    rows = []  # (category, (l, w, h), s0, offset, direction, speed, yaw_jitter, persistent)
    names = [m[0] for m in VEHICLE_MIX]
    shares = np.array([m[2] for m in VEHICLE_MIX])
    shares = shares / shares.sum()

    def vehicle(r):
        return names[int(r.choice(len(names), p=shares))]

    for direction in (1, -1):
        for lane, centre in enumerate(W.LANE_CENTRES):
            offset = -direction * centre  # right-hand traffic
            own = direction == ego_direction and lane == 0
            speed = ego_speed if own else float(rng.uniform(6.0, 13.0))
            keep = (ego_s0, 12.0 + 2.5) if own else None
            # the outer lane is slow half the time, and then cyclists share it (riding at
            # its right edge, clear of the cars beside them)
            slow = lane == 1 and rng.random() < 0.6
            if slow:
                speed = float(rng.uniform(4.5, 7.0))

            def mixed(r, slow=slow):
                return "bicycle" if slow and r.random() < 0.45 else vehicle(r)

            for cat, size, s in _fill_lane(rng, P, vehicle_density, 6.0, mixed, keep):
                off = -direction * (centre + 1.0) if cat == "bicycle" else offset
                rows.append((cat, size, s, off, direction, speed, 0.0, False))
        speed = float(rng.uniform(3.5, 6.0))
        for cat, size, s in _fill_lane(rng, P, cyclist_density, 8.0, lambda r: "bicycle"):
            rows.append((cat, size, s, -direction * W.BIKE_LANE, direction, speed, 0.0, False))
    for side in (1, -1):
        taken = set()
        for shape, l, w, h, s, pside, jitter in district.persistent_parked:
            if pside == side:
                rows.append((shape, (l, w, h), s, side * W.PARKING, -side, 0.0, jitter, True))
                taken.add(int(s // W.PARKING_SLOT))
        empty = set()
        for k in range(district.parking_slots):
            if district.parking_blocked(side, k * W.PARKING_SLOT, (k + 1) * W.PARKING_SLOT):
                taken.add(k)  # a crossing or a construction zone: nobody parks, no cones
                continue
            if k in taken or rng.random() >= parked_fraction:
                if k not in taken:
                    empty.add(k)
                continue
            cat = "other_vehicle" if rng.random() < 0.12 else "car"
            l, w, h = object_size(cat, rng)
            h = min(h, 2.3)  # tall vans stay under the street trees' crowns
            s = (k + 0.5) * W.PARKING_SLOT + float(rng.uniform(-0.6, 0.6))
            s = min(max(s, k * W.PARKING_SLOT + l / 2 + 0.2), (k + 1) * W.PARKING_SLOT - l / 2 - 0.2)
            # cars park facing the traffic of their side; a few the other way
            facing = -side if rng.random() < 0.9 else side
            rows.append((cat, (l, w, h), s, side * W.PARKING, facing, 0.0, float(rng.uniform(-0.04, 0.04)), False))
        for band, offset in enumerate(W.WALK_BANDS):
            direction = 1 if band == 0 else -1
            speed = float(rng.uniform(0.9, 1.6))
            for cat, size, s in _fill_lane(rng, P, pedestrian_density, 0.8,
                                           lambda r: "group" if r.random() < 0.25 else "pedestrian"):
                if cat == "group":  # two walking one behind the other
                    for u in (-0.45, 0.45):
                        l, w, h = object_size("pedestrian", rng)
                        rows.append(("pedestrian", (min(l, 0.6), w, h), s + u * size[0] / 1.4, side * offset,
                                     direction, speed, 0.0, False))
                    continue
                rows.append((cat, size, s, side * offset, direction, speed, 0.0, False))
        share = standing_density / max(standing_density + clutter_density, 1e-9)

        def standing(r):
            if r.random() < share:
                return "group" if r.random() < 0.35 else "pedestrian"
            return str(r.choice(["trash_bin", "barrier", "parked_bicycle"], p=[0.45, 0.2, 0.35]))

        for cat, size, s in _fill_lane(rng, P, standing_density + clutter_density, 0.5, standing):
            off = side * float(rng.uniform(*W.STANDING))
            if cat == "group":
                rows += _group(rng, size[0], s, off)
                continue
            turn = float(rng.uniform(-np.pi, np.pi)) if cat == "pedestrian" else float(rng.normal(0, 0.1))
            rows.append((cat, size, s, off, 1, 0.0, turn, False))
        # people waiting at the crossings, at the curb
        for c in district.crossings:
            if rng.random() < 0.35:
                rows += _group(rng, float(rng.uniform(0.8, 2.5)), c + float(rng.uniform(-1.5, 1.5)),
                               side * float(rng.uniform(11.5, 11.6)), spread=0.0)
        for k in sorted(empty):
            if rng.random() >= 2 * cone_fraction:
                if bulky_rng.random() < bulky_fraction / max(1.0 - 2 * cone_fraction, 1e-9):
                    rows += _bulky(bulky_rng, (k + 0.5) * W.PARKING_SLOT, side)
                continue
            u0 = rng.random()
            if u0 < 0.4:  # a row of cones along the slot
                for u in np.linspace(-2.2, 2.2, int(rng.integers(2, 5))):
                    size = object_size("traffic_cone", rng)
                    rows.append(("traffic_cone", size, (k + 0.5) * W.PARKING_SLOT + u,
                                 side * (W.PARKING + float(rng.uniform(-0.6, 0.6))), 1, 0.0, 0.0, False))
            elif u0 < 0.7:
                size = object_size("barrier", rng)
                rows.append(("barrier", size, (k + 0.5) * W.PARKING_SLOT, side * W.PARKING, 1, 0.0,
                             float(rng.normal(0, 0.05)), False))
            elif u0 < 0.85:  # roadworks of the day: a fence panel fencing off the slot
                size = object_size("construction_fence", rng)
                rows.append(("construction_fence", size, (k + 0.5) * W.PARKING_SLOT, side * (W.PARKING + 0.3), 1,
                             0.0, float(rng.normal(0, 0.05)), False))
            else:  # collection day: wheelie bins out at the curb
                for u in np.linspace(-1.5, 1.5, int(rng.integers(2, 4))):
                    size = object_size("trash_bin", rng)
                    rows.append(("trash_bin", size, (k + 0.5) * W.PARKING_SLOT + u, side * (W.PARKING + 0.7), 1, 0.0,
                                 float(rng.normal(0, 0.1)), False))
    # the foliage of the day: every crown and loose bush in its place, other clumps
    for shape, l, w, h, s, off in district.foliage:
        j = 1.0 + rng.normal(0.0, 0.02, 3)
        rows.append((shape, (l * j[0], w * j[1], h * j[2]), s, off, 1, 0.0, float(rng.uniform(-np.pi, np.pi)), False))
    return Actors(category=[r[0] for r in rows], size=np.array([r[1] for r in rows], np.float64).reshape(-1, 3),
                  s0=np.array([r[2] for r in rows], np.float64), offset=np.array([r[3] for r in rows], np.float64),
                  direction=np.array([r[4] for r in rows], np.float64),
                  speed=np.array([r[5] for r in rows], np.float64),
                  yaw_jitter=np.array([r[6] for r in rows], np.float64),
                  persistent=np.array([r[7] for r in rows], bool))
