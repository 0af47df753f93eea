"""A spinning multi-beam LiDAR, cast with Embree.

Rays are traced with Embree through embreex, the binding trimesh's
``trimesh.ray.ray_pyembree.RayMeshIntersector`` wraps; we call the scene directly
because we need the hit distance and the geometric normal of the first hit in one
pass. Meshes are kept in a district's local frame (hundreds of metres at most) so the
float32 that Embree works in loses nothing that matters (< 0.1 mm).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

MISS = 1e30
DARK = 0.1  # reflectivity below which a surface returns in proportion (glass ~0.03)


@dataclass(frozen=True)
class LidarSpec:
    """Sensor model.

    Attributes
    ----------
    beams : number of lasers
    elevation_deg : (top, bottom) elevation of the first and last beam, degrees; beams
        are evenly spaced between them
    azimuth_res_deg : horizontal step, degrees (one firing per beam per step)
    max_range : metres; nothing returns beyond
    fade_start : metres; returns thin out linearly from here to ``max_range``
    range_noise : standard deviation of the range, metres
    dropout : probability that any return is lost
    elevations : explicit per-beam elevations, degrees (a real sensor's uneven pattern,
        see presets.SENSORS); when given, ``beams`` and ``elevation_deg`` must agree with it
    weak_return : returns of dark surfaces far away are lost as on a real sensor: the
        chance of a return is ``min(1, reflectivity * cos / weak_return * (50 / range)^2)``;
        0 disables it
    """

    beams: int = 40
    elevation_deg: tuple = (15.0, -25.0)
    azimuth_res_deg: float = 0.2
    max_range: float = 120.0
    fade_start: float = 100.0
    range_noise: float = 0.02
    dropout: float = 0.03
    elevations: tuple | None = None
    weak_return: float = 0.0

    def directions(self):
        """Unit ray directions in the sensor frame and their beam (ring) index.

        Returns
        -------
        dirs : ndarray (beams * steps, 3) float64
        ring : ndarray (beams * steps,) int; 0 is the lowest beam (as nuScenes counts)
        """
        return _directions(self)

    @property
    def rays_per_scan(self) -> int:
        return self.beams * int(round(360.0 / self.azimuth_res_deg))


@lru_cache(maxsize=8)
def _directions(spec: LidarSpec):
    if spec.elevations is not None:
        elev = np.deg2rad(np.sort(np.asarray(spec.elevations, np.float64))[::-1])
    else:
        elev = np.deg2rad(np.linspace(spec.elevation_deg[0], spec.elevation_deg[1], spec.beams))
    steps = int(round(360.0 / spec.azimuth_res_deg))
    az = np.arange(steps) * (2 * np.pi / steps)
    e, a = np.meshgrid(elev, az, indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    ring = np.repeat(np.arange(spec.beams)[::-1], steps)
    # shared between calls: callers must not write into them
    dirs.flags.writeable = False
    ring.flags.writeable = False
    return dirs, ring


class RayCaster:
    """First-hit ray casting against one triangle mesh.

    Parameters
    ----------
    vertices : ndarray (V, 3), metres
    faces : ndarray (F, 3) int
    """

    def __init__(self, vertices, faces):
        self.n_faces = len(faces)
        self.scene = None
        if self.n_faces:
            self.scene = rtcore_scene.EmbreeScene()
            TriangleMesh(scene=self.scene, vertices=np.ascontiguousarray(vertices, np.float32),
                         indices=np.ascontiguousarray(faces, np.int32))

    def cast(self, origins, dirs):
        """Distance (N,) to the first hit (MISS if none), face index (N,) (-1), normal (N, 3)."""
        n = len(dirs)
        if self.scene is None:
            return np.full(n, MISS), np.full(n, -1, np.int64), np.zeros((n, 3), np.float32)
        out = self.scene.run(np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(dirs, np.float32),
                             output=1)
        t = out["tfar"].astype(np.float64)
        prim = out["primID"].astype(np.int64)
        t[prim < 0] = MISS
        return t, prim, out["Ng"]


def scan(spec: LidarSpec, casters, reflectivities, origin, rotation, rng, labels: bool = False):
    """One sweep of the sensor, free of ego motion (all rays from one pose).

    Parameters
    ----------
    spec : LidarSpec
    casters : list of RayCaster (static world, mobile objects): the nearest hit wins
    reflectivities : list of ndarray (F,), per-face reflectivity of each caster
    origin : (3,) sensor position in the casters' frame, metres
    rotation : (3, 3) sensor-to-casters'-frame rotation
    rng : numpy Generator for noise and dropout
    labels : also return what each point hit

    Returns
    -------
    points : ndarray (N, 3) float64, sensor frame, metres
    intensity : ndarray (N,) float64, 0-255
    ring : ndarray (N,) int
    hit : (caster index (N,), face index (N,)), only with ``labels``
    """
    dirs_s, ring = spec.directions()
    dirs_w = dirs_s @ np.asarray(rotation, np.float64).T
    origins = np.broadcast_to(np.asarray(origin, np.float64), dirs_w.shape)
    best_t = np.full(len(dirs_w), MISS)
    best_refl = np.zeros(len(dirs_w))
    best_cos = np.zeros(len(dirs_w))
    best_caster = np.full(len(dirs_w), -1, np.int64)
    best_prim = np.full(len(dirs_w), -1, np.int64)
    for ci, (caster, refl) in enumerate(zip(casters, reflectivities)):
        t, prim, normal = caster.cast(origins, dirs_w)
        nearer = t < best_t
        if not np.any(nearer):
            continue
        best_t[nearer] = t[nearer]
        best_caster[nearer] = ci
        best_prim[nearer] = prim[nearer]
        best_refl[nearer] = refl[prim[nearer]]
        nrm = normal[nearer].astype(np.float64)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        best_cos[nearer] = np.abs(np.einsum("ij,ij->i", nrm, dirs_w[nearer]))
    # fading: the chance of a return falls linearly to 0 between fade_start and max_range
    keep_p = np.clip((spec.max_range - best_t) / max(spec.max_range - spec.fade_start, 1e-6), 0.0, 1.0)
    keep_p *= 1.0 - spec.dropout
    # grazing returns are weak and mostly lost
    keep_p *= np.clip(best_cos / 0.08, 0.0, 1.0)
    # surfaces darker than DARK (glass, black paint) return only now and then
    keep_p *= np.clip(best_refl / DARK, 0.0, 1.0)
    if spec.weak_return > 0:
        # the echo weakens with range squared: dark, oblique surfaces far away drop out
        echo = best_refl * best_cos / spec.weak_return * (50.0 / np.maximum(best_t, 1.0)) ** 2
        keep_p *= np.clip(echo, 0.0, 1.0)
    u = rng.random(len(best_t))
    keep = (best_t < spec.max_range) & (u < keep_p)
    r = best_t[keep] + rng.normal(0.0, spec.range_noise, int(keep.sum()))
    points = dirs_s[keep] * r[:, None]
    # a Lambertian return that weakens with range, plus speckle
    inten = 255.0 * best_refl[keep] * (0.35 + 0.65 * best_cos[keep]) * np.exp(-r / 150.0)
    inten = np.clip(inten * rng.uniform(0.85, 1.15, len(r)), 0.0, 255.0)
    if labels:
        return points, np.round(inten), ring[keep], (best_caster[keep], best_prim[keep])
    return points, np.round(inten), ring[keep]
