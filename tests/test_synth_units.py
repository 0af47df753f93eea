"""Units of the synthetic world, each against an independent computation."""

from __future__ import annotations

import numpy as np
import pytest

from modest_bench.errors import ConfigError
from modest_bench.synth import make_config
from modest_bench.synth import meshes
from modest_bench.synth.lidar import LidarSpec, RayCaster, scan
from modest_bench.synth.poses import matrix_to_quat, quat_to_matrix, rot_zyx
from modest_bench.synth.scenario import points_in_boxes
from modest_bench.synth.world import Ring


@pytest.mark.parametrize("shape", meshes.SHAPES + meshes.CLUTTER + meshes.BULKY)
def test_object_mesh_bounds_are_the_box(shape):
    rng = np.random.default_rng(3)
    from modest_bench.synth.traffic import object_size

    for _ in range(5):
        l, w, h = object_size(shape, rng)
        v, f = meshes.object_mesh(shape, l, w, h)
        lo, hi = meshes.bounds(v)
        np.testing.assert_allclose(lo, [-l / 2, -w / 2, 0.0], atol=1e-9, err_msg=shape)
        np.testing.assert_allclose(hi, [l / 2, w / 2, h], atol=1e-9, err_msg=shape)
        assert f.min() >= 0 and f.max() < len(v), shape


def test_ring_is_a_closed_unit_speed_curve():
    ring = Ring(130.0, 90.0, 40.0)
    s = np.arange(0.0, ring.perimeter, 0.05)
    x, y, h = ring.point(s)
    step = np.hypot(np.diff(x), np.diff(y))
    np.testing.assert_allclose(step, 0.05, atol=2e-5)  # chord of a 40 m arc: 0.05 m
    x_end, y_end, _ = ring.point(np.array([ring.perimeter - 1e-9]))
    assert abs(x_end[0] - x[0]) < 1e-6 and abs(y_end[0] - y[0]) < 1e-6
    # heading is the direction of motion
    hd = np.arctan2(np.diff(y), np.diff(x))
    err = np.angle(np.exp(1j * (hd - h[:-1])))
    assert np.abs(err).max() < 1e-3
    # a lateral offset moves the point perpendicular to the heading, to the left
    xo, yo, _ = ring.point(s[::50], 5.0)
    np.testing.assert_allclose(np.hypot(xo - x[::50], yo - y[::50]), 5.0, atol=1e-9)
    left = np.cos(h[::50]) * (yo - y[::50]) - np.sin(h[::50]) * (xo - x[::50])
    assert np.all(left > 0)


def test_quaternion_round_trip_against_pyquaternion():
    from pyquaternion import Quaternion

    rng = np.random.default_rng(0)
    for _ in range(20):
        r = rot_zyx(*rng.uniform(-np.pi, np.pi, 3))
        q = matrix_to_quat(r)
        np.testing.assert_allclose(Quaternion(q).rotation_matrix, r, atol=1e-12)
        np.testing.assert_allclose(quat_to_matrix(q), r, atol=1e-12)


def test_scan_of_a_flat_ground_matches_geometry():
    """Noise-free sensor 1.8 m above an infinite-ish plane: every return lies on the
    plane, at the range 1.8 / sin(-elevation) of its beam."""
    v, f = meshes.box([-400, -400, -1.0], [400, 400, 0.0])
    spec = LidarSpec(beams=16, elevation_deg=(5.0, -25.0), azimuth_res_deg=2.0, max_range=300.0,
                     fade_start=299.0, range_noise=0.0, dropout=0.0)
    pts, inten, ring = scan(spec, [RayCaster(v, f)], [np.full(len(f), 0.5)], [0.0, 0.0, 1.8], np.eye(3),
                            np.random.default_rng(0))
    np.testing.assert_allclose(pts[:, 2], -1.8, atol=1e-4)
    elev = np.deg2rad(np.linspace(5.0, -25.0, 16))
    down = elev[elev < 0]
    expected_ranges = np.sort(np.unique(np.round(1.8 / np.sin(-down), 3)))
    got = np.sort(np.unique(np.round(np.linalg.norm(pts, axis=1), 3)))
    # beams with 1.8/sin(-e) beyond the plane's edge see nothing
    expected_ranges = expected_ranges[expected_ranges < 390]
    np.testing.assert_allclose(got, expected_ranges, atol=2e-3)
    # ring 0 is the lowest beam; rays that meet the ground at >= 4.6 deg always return,
    # grazing ones are thinned (weak returns), rays that look up never return
    ring_elev = elev[::-1][ring]
    assert np.all(ring_elev < 0)
    for r in range(16):
        e = elev[::-1][r]
        n = np.count_nonzero(ring == r)
        if np.sin(-e) >= 0.08:
            assert n == 180, (r, n)
        elif e >= 0:
            assert n == 0, (r, n)
        else:
            assert n <= 180
    assert np.all((inten >= 0) & (inten <= 255))


def test_scan_noise_and_dropout_statistics():
    v, f = meshes.box([10.0, -50, -50], [11.0, 50, 50])  # a wall 10 m ahead
    spec = LidarSpec(beams=32, elevation_deg=(10.0, -10.0), azimuth_res_deg=0.5, max_range=120.0,
                     fade_start=100.0, range_noise=0.02, dropout=0.1)
    pts, _, _ = scan(spec, [RayCaster(v, f)], [np.full(len(f), 0.5)], [0, 0, 0], np.eye(3),
                     np.random.default_rng(1))
    # every hit is on the wall's face, up to range noise (projected on x)
    resid = pts[:, 0] - 10.0
    assert abs(resid.mean()) < 0.003 and 0.012 < resid.std() < 0.03
    dirs, _ = spec.directions()
    # rays that meet the wall's face (x = 10, |y|, |z| < 50) at a steep enough angle
    # (cos incidence >= 0.08, below which returns are thinned as weak)
    fwd = np.maximum(dirs[:, 0], 1e-9)
    meets = (dirs[:, 0] >= 0.08) & (np.abs(10 * dirs[:, 1] / fwd) < 50) & (np.abs(10 * dirs[:, 2] / fwd) < 50)
    hits_possible = np.count_nonzero(meets)
    kept = len(pts) / hits_possible
    assert 0.87 < kept < 0.93  # 10 % dropout


def test_points_in_boxes_against_brute_force():
    rng = np.random.default_rng(5)
    pts = rng.uniform([-20, -20, -1], [20, 20, 3], (4000, 3))
    poses = np.c_[rng.uniform(-15, 15, (30, 2)), rng.uniform(-0.5, 0.5, 30), rng.uniform(-np.pi, np.pi, 30)]
    sizes = rng.uniform([0.5, 0.5, 1.0], [6, 3, 3], (30, 3))
    got = points_in_boxes(pts, poses, sizes)
    for k in range(30):
        x, y, z, yaw = poses[k]
        rot = rot_zyx(yaw, 0, 0)
        local = (pts - [x, y, z + sizes[k, 2] / 2]) @ rot
        want = np.count_nonzero(np.all(np.abs(local) <= sizes[k] / 2, axis=1))
        assert got[k] == want, k
    assert got.sum() > 0


@pytest.mark.parametrize("kwargs, needle", [
    ({"beams": 0}, "'beams'"), ({"beams": -3}, "'beams'"), ({"duration_s": 0.1}, "'duration_s'"),
    ({"traversals": 0}, "'traversals'"), ({"sweep_hz": 5}, "'sweep_hz'"), ({"dropout": 1.0}, "'dropout'"),
    ({"no_such_option": 1}, "unknown option"),
])
def test_bad_config_is_one_clear_error(kwargs, needle):
    with pytest.raises(ConfigError, match=needle):
        make_config("tiny", **kwargs)


def test_unknown_preset():
    with pytest.raises(ConfigError, match="'preset'"):
        make_config("huge")


def test_presets_have_three_same_direction_traversals():
    for name in ("tiny", "demo", "bench"):
        cfg = make_config(name)
        assert cfg.traversals >= 3, name


def test_ring_offset_of_inverts_point():
    """offset_of (the rounded rectangle's signed distance) gives back the lateral offset
    that Ring.point put a point at, on straights and corners, inside and outside."""
    ring = Ring(130.0, 90.0, 40.0)
    rng = np.random.default_rng(5)
    s = rng.uniform(0, ring.perimeter, 500)
    off = rng.uniform(-30, 30, 500)
    x, y, _ = ring.point(s, off)
    np.testing.assert_allclose(ring.offset_of(x, y), off, atol=1e-9)


@pytest.mark.parametrize("shape", meshes.FOLIAGE)
def test_foliage_stays_in_its_envelope_and_changes_with_the_seed(shape):
    l, w, h = 3.0, 2.6, 6.0
    v, f = meshes.foliage(shape, l, w, h, seed=1)
    z0 = 0.42 * h if shape == "crown" else 0.0
    c = np.array([0.0, 0.0, (h + z0) / 2])
    r = np.array([l / 2, w / 2, (h - z0) / 2])
    # every vertex inside the envelope ellipsoid (clumps are kept off its surface)
    assert (np.sum(((v - c) / r) ** 2, 1) <= 1.0 + 1e-9).all()
    assert f.min() >= 0 and f.max() < len(v)
    v2, _ = meshes.foliage(shape, l, w, h, seed=2)
    assert len(v2) == len(v) and not np.allclose(v2, v)


def test_sidewalk_is_a_kerb_up_and_objects_stand_on_it():
    """The district mesh: a vertical ray onto the sidewalk hits SIDEWALK_H above the
    terrain, onto the parking lane the cambered terrain itself; actors' z agrees."""
    from modest_bench.synth import world as W
    from modest_bench.synth.traffic import draw_actors

    d = W.build_district(0, (0.0, 0.0), seed=0)
    caster = RayCaster(d.vertices, d.faces)
    rng = np.random.default_rng(0)
    s = rng.uniform(0, d.ring.perimeter, 60)
    for off, lifted in ((12.6, True), (-12.6, True), (9.0, False), (-2.0, False)):
        x, y, _ = d.ring.point(s, np.full(60, off))
        origins = np.stack([x, y, np.full(60, 50.0)], 1)
        t, prim, _ = caster.cast(origins, np.tile([0.0, 0.0, -1.0], (60, 1)))
        z = 50.0 - t
        want = d.ground.height(x, y) + (W.SIDEWALK_H if lifted else 0.0)
        free = np.abs(z - want) < 0.05   # most rays; the rest hit furniture, trees, curbs
        assert free.mean() > 0.6, (off, free.mean())
    a = draw_actors(d, rng, ego_s0=0.0, ego_direction=1, ego_speed=10.0)
    x, y, z, _ = a.poses(d, 0.0)
    np.testing.assert_allclose(z - d.ground.height(x, y), W.lift(a.offset))
    assert {"crown", "bush", "pedestrian", "bicycle"} <= set(a.category)


@pytest.mark.parametrize("sensor", ["pandar40p", "hdl32e", "hdl64e", "vlp32c-x2"])
def test_real_beam_patterns_are_cast_as_given(sensor):
    """A real sensor's uneven elevations come out of directions() exactly, ring 0 lowest."""
    from modest_bench.synth.presets import SENSORS

    e = SENSORS[sensor]["elevations"]
    spec = LidarSpec(beams=len(e), elevation_deg=(max(e), min(e)), azimuth_res_deg=5.0, elevations=e)
    dirs, ring = spec.directions()
    elev = np.degrees(np.arcsin(dirs[:, 2]))
    for r in (0, len(e) - 1):
        np.testing.assert_allclose(elev[ring == r], min(e) if r == 0 else max(e), atol=1e-9)
    np.testing.assert_allclose(np.unique(elev.round(6)), np.unique(np.round(e, 6)), atol=1e-6)


def test_glass_returns_about_its_reflectivity_over_dark():
    """Returns of a surface darker than lidar.DARK come in proportion: a glass wall
    (reflectivity 0.035) returns ~35 % of what the same wall in paint returns."""
    from modest_bench.synth.lidar import DARK

    v, f = meshes.box([5.0, -20.0, -5.0], [5.2, 20.0, 5.0])
    spec = LidarSpec(beams=32, elevation_deg=(10.0, -10.0), azimuth_res_deg=0.5, max_range=120.0,
                     fade_start=100.0, range_noise=0.0, dropout=0.0)
    n = {}
    for r in (0.5, meshes.GLASS):
        pts, _, _ = scan(spec, [RayCaster(v, f)], [np.full(len(f), r)], [0, 0, 0], np.eye(3),
                         np.random.default_rng(0))
        n[r] = len(pts)
    assert n[0.5] > 2000
    assert abs(n[meshes.GLASS] / n[0.5] - meshes.GLASS / DARK) < 0.05
