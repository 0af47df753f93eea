"""The tiny synthetic datasets, read back with the real Lyft and nuScenes SDKs (no mocks)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from modest_bench.synth import make_config
from modest_bench.synth.pipeline import SPECS
from modest_bench.synth.scenario import cast_frame, frame_jobs, plan


def _lyft(raw):
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    meta = json.loads((raw / "synth.json").read_text())
    return LyftDataset(data_path=Path(raw), json_path=Path(raw) / meta["tables"], verbose=False)


def _nusc(raw):
    from nuscenes.nuscenes import NuScenes

    meta = json.loads((raw / "synth.json").read_text())
    return NuScenes(version=meta["version"], dataroot=str(raw), verbose=False)


@pytest.fixture(scope="module")
def lyft(tiny_lyft_raw):
    return _lyft(tiny_lyft_raw)


@pytest.fixture(scope="module")
def nusc(tiny_nuscenes_raw):
    return _nusc(tiny_nuscenes_raw)


def _sdk(fmt, lyft_db, nusc_db):
    if fmt == "lyft":
        from lyft_dataset_sdk.utils.data_classes import LidarPointCloud
        from lyft_dataset_sdk.utils.geometry_utils import points_in_box

        return lyft_db, (lambda p: LidarPointCloud.from_file(Path(p))), points_in_box
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    return nusc_db, (lambda p: LidarPointCloud.from_file(str(p))), points_in_box


@pytest.fixture(params=["lyft", "nuscenes"])
def fmt(request):
    return request.param


@pytest.fixture
def db(fmt, request):
    return request.getfixturevalue("lyft" if fmt == "lyft" else "nusc")


def _world_points(db, sd_token, pts3):
    from pyquaternion import Quaternion

    sd = db.get("sample_data", sd_token)
    cs = db.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = db.get("ego_pose", sd["ego_pose_token"])
    p = pts3.T @ Quaternion(cs["rotation"]).rotation_matrix.T + cs["translation"]
    return p @ Quaternion(ep["rotation"]).rotation_matrix.T + ep["translation"]


def test_tables_and_files_are_complete(fmt, db, tiny_lyft_raw, tiny_nuscenes_raw):
    raw = tiny_lyft_raw if fmt == "lyft" else tiny_nuscenes_raw
    meta = json.loads((raw / "synth.json").read_text())
    assert meta["preset"] == "tiny" and meta["seed"] == 0 and meta["format"] == fmt
    tables = sorted(p.stem for p in (raw / meta["tables"]).glob("*.json"))
    assert tables == sorted(["attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
                             "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility"])
    assert meta["counts"]["samples"] == len(db.sample) and meta["counts"]["annotations"] == len(db.sample_annotation)
    assert {r["token"] for r in db.log} == set(db.map[0]["log_tokens"])
    assert (raw / db.map[0]["filename"]).is_file()
    for sd in db.sample_data:
        assert (raw / sd["filename"]).is_file(), sd["filename"]
    if fmt == "nuscenes":
        assert {r["location"] for r in db.log} == {"boston-seaport"}
        assert meta["version"].startswith("v1.0-") and (raw / meta["version"]).is_dir()
    # LIDAR_TOP mounted like the real car: Lyft turned 180 deg about z, nuScenes -90 deg
    from pyquaternion import Quaternion

    cs = next(c for c in db.calibrated_sensor if c["camera_intrinsic"] == [])
    yaw = Quaternion(cs["rotation"]).yaw_pitch_roll[0]
    assert abs(abs(yaw) - (np.pi if fmt == "lyft" else np.pi / 2)) < 0.02
    assert 1.8 < cs["translation"][2] < 1.9
    # points are in the sensor frame: the road around the car lies ~1.83 m below the sensor
    sample = db.sample[len(db.sample) // 2]
    sd = db.get("sample_data", sample["data"]["LIDAR_TOP"])
    pts = np.fromfile(raw / sd["filename"], np.float32).reshape(-1, 5)
    r = np.hypot(pts[:, 0], pts[:, 1])
    ground = np.median(pts[(r > 4) & (r < 8), 2])
    # (the road's 2 % crown, the car's roll on it and the 14 cm sidewalk lift it a few cm)
    assert -1.95 < ground < -1.65, ground
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 255))
    assert np.all(pts[:, 4] == 1) if fmt == "lyft" else set(np.unique(pts[:, 4])) <= set(range(32))


def test_links_and_instances_are_consistent(db):
    for scene in db.scene:
        tok, n = scene["first_sample_token"], 0
        prev = ""
        while tok:
            s = db.get("sample", tok)
            assert s["prev"] == prev and s["scene_token"] == scene["token"]
            prev, tok, n = tok, s["next"], n + 1
        assert n == scene["nbr_samples"] and prev == scene["last_sample_token"]
    for inst in db.instance:
        tok, n, last = inst["first_annotation_token"], 0, None
        while tok:
            a = db.get("sample_annotation", tok)
            assert a["instance_token"] == inst["token"]
            last, tok, n = tok, a["next"], n + 1
        assert n == inst["nbr_annotations"] and last == inst["last_annotation_token"]
    for a in db.sample_annotation:
        w, l, h = a["size"]
        assert l > 0 and w > 0 and h > 0 and abs(np.linalg.norm(a["rotation"]) - 1) < 1e-9
        assert l >= w or a["category_name"] in ("pedestrian", "human.pedestrian.adult")
        assert a["num_lidar_pts"] >= 1


def test_sdk_boxes_hold_num_lidar_pts(fmt, lyft, nusc):
    """num_lidar_pts equals the SDK's own count: points read by LidarPointCloud.from_file,
    boxes from get_sample_data (world -> ego -> sensor through the logged poses)."""
    db, load, points_in_box = _sdk(fmt, lyft, nusc)
    checked = exact = 0
    for sample in db.sample[::7]:
        path, boxes, _ = db.get_sample_data(sample["data"]["LIDAR_TOP"])
        pts = load(path).points[:3]
        assert len(boxes) == len(sample["anns"]) > 0
        for box in boxes:
            ann = db.get("sample_annotation", box.token)
            n = int(points_in_box(box, pts).sum())
            assert abs(n - ann["num_lidar_pts"]) <= 1, (box.name, n, ann["num_lidar_pts"])
            checked += 1
            exact += n == ann["num_lidar_pts"]
    assert checked > 100 and exact >= 0.99 * checked


def test_objects_points_lie_in_their_boxes(fmt, lyft, nusc, tiny_lyft_raw, tiny_nuscenes_raw):
    """Replay the plan to learn which object each point hit (independent of the boxes),
    check the replay reproduces the written file bit for bit, then check that every
    well-seen object's points lie inside one SDK box."""
    raw = tiny_lyft_raw if fmt == "lyft" else tiny_nuscenes_raw
    db, load, points_in_box = _sdk(fmt, lyft, nusc)
    p = plan(make_config("tiny"), fmt, 0)
    seen = inside = clutter_seen = 0
    for seq in p.sequences[::3]:
        scene = db.scene[seq.index]
        sd_tokens = []
        tok = db.get("sample", scene["first_sample_token"])["data"]["LIDAR_TOP"]
        while tok:
            sd_tokens.append(tok)
            tok = db.get("sample_data", tok)["next"]
        jobs, _ = frame_jobs(p, seq, raw, lambda s, sc: "unused")
        for i in range(0, len(jobs), 5):
            sd = db.get("sample_data", sd_tokens[i])
            if not sd["is_key_frame"]:
                continue
            pts, _, _, source = cast_frame(jobs[i])
            written = load(raw / sd["filename"]).points[:3].T
            np.testing.assert_array_equal(written, pts.astype(np.float32))
            _, boxes, _ = db.get_sample_data(sd_tokens[i])
            shapes = list(jobs[i].fixed[0]) + list(jobs[i].moving[0])
            for obj in np.unique(source[source >= 0]):
                mine = pts[source == obj]
                if len(mine) < 10 or np.linalg.norm(mine, axis=1).mean() > 90:
                    continue
                if shapes[obj] not in SPECS[fmt].category_of:
                    # foliage and the clutter this taxonomy has no class for: no box, and must have none
                    assert max((points_in_box(b, mine.T).mean() for b in boxes), default=0.0) < 0.5
                    clutter_seen += 1
                    continue
                seen += 1
                best = max((points_in_box(b, mine.T).mean() for b in boxes), default=0.0)
                inside += best >= 0.95
    assert seen > 50
    assert inside >= 0.97 * seen, (inside, seen)
    assert clutter_seen > 0


def _scene_tracks(db):
    """scene token -> (positions (K, 2), headings (K,)) of its keyframes' ego poses."""
    from pyquaternion import Quaternion

    out = {}
    for scene in db.scene:
        xy, hd = [], []
        tok = scene["first_sample_token"]
        while tok:
            s = db.get("sample", tok)
            ep = db.get("ego_pose", db.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])
            xy.append(ep["translation"][:2])
            hd.append(Quaternion(ep["rotation"]).yaw_pitch_roll[0])
            tok = s["next"]
        out[scene["token"]] = (np.array(xy), np.array(hd))
    return out


def test_places_are_driven_three_times_in_both_districts(fmt, db):
    axis, cutoff = (1, 1700.0) if fmt == "lyft" else (0, 1500.0)
    tracks = _scene_tracks(db)
    for side in (0, 1):
        scenes = [t for t, (xy, _) in tracks.items() if ((xy[:, axis] >= cutoff).all() if side else
                                                          (xy[:, axis] < cutoff).all())]
        assert len(scenes) >= 3
        ref_xy, ref_hd = tracks[scenes[0]]
        # the middle of the reference drive is passed by >= 3 drives in its direction
        for q, h in zip(ref_xy[len(ref_xy) // 4: 3 * len(ref_xy) // 4], ref_hd[len(ref_hd) // 4: 3 * len(ref_hd) // 4]):
            same = 0
            for t in scenes:
                xy, hd = tracks[t]
                d = np.hypot(*(xy - q).T)
                k = int(np.argmin(d))
                same += d[k] < 3.0 and abs(np.angle(np.exp(1j * (hd[k] - h)))) < np.pi / 4
            assert same >= 3
        # and some drive passes the same road the other way
        opposite = 0
        for t in scenes:
            xy, hd = tracks[t]
            d = np.hypot(*(xy - ref_xy[len(ref_xy) // 2]).T)
            k = int(np.argmin(d))
            opposite += d[k] < 8.0 and abs(np.angle(np.exp(1j * (hd[k] - ref_hd[len(ref_hd) // 2])))) > 3 * np.pi / 4
        assert opposite >= 1


def test_static_world_stays_mobile_objects_change(fmt, lyft, nusc):
    """Two traversals of the same place on different days: background points re-appear
    (they have a neighbour in the other traversal), points of moving objects do not;
    moving objects' boxes differ, while persistent parked cars stand in the same place."""
    db, load, points_in_box = _sdk(fmt, lyft, nusc)
    tracks = _scene_tracks(db)
    a_tok, b_tok = [t for t in tracks][:2]  # the first two forward drives of district 0
    a_scene, b_scene = db.get("scene", a_tok), db.get("scene", b_tok)
    a_samples = []
    tok = a_scene["first_sample_token"]
    while tok:
        a_samples.append(db.get("sample", tok))
        tok = a_samples[-1]["next"]
    b_samples = []
    tok = b_scene["first_sample_token"]
    while tok:
        b_samples.append(db.get("sample", tok))
        tok = b_samples[-1]["next"]
    b_xy = tracks[b_tok][0]
    bg_hit, bg_n, mov_hit, mov_n = 0, 0, 0, 0
    moving_same, moving_n, parked_same = 0, 0, 0
    for i in range(0, len(a_samples), max(1, len(a_samples) // 5)):
        sa = a_samples[i]
        j = int(np.argmin(np.hypot(*(b_xy - tracks[a_tok][0][i]).T)))
        sb = b_samples[j]
        pa_path, boxes_a, _ = db.get_sample_data(sa["data"]["LIDAR_TOP"])
        pb_path, boxes_b, _ = db.get_sample_data(sb["data"]["LIDAR_TOP"])
        pa = load(pa_path).points[:3]
        pb = load(pb_path).points[:3]
        in_a = np.zeros(pa.shape[1], bool)
        moving = np.zeros(pa.shape[1], bool)
        for box in boxes_a:
            m = points_in_box(box, pa, wlh_factor=1.2)
            in_a |= m
            ann = db.get("sample_annotation", box.token)
            attrs = {db.get("attribute", t)["name"] for t in ann["attribute_tokens"]}
            if attrs & {"object_action_driving_straight_forward", "vehicle.moving"}:
                moving |= points_in_box(box, pa)
        wa = _world_points(db, sa["data"]["LIDAR_TOP"], pa)
        wb = _world_points(db, sb["data"]["LIDAR_TOP"], pb)
        tree = cKDTree(wb)
        rng_a = np.linalg.norm(pa, axis=0)
        near = rng_a < 30
        bg = ~in_a & near & (pa[2] > -1.0)  # above the ground, off every box
        d_bg, _ = tree.query(wa[bg], distance_upper_bound=0.3)
        d_mv, _ = tree.query(wa[moving & near], distance_upper_bound=0.3)
        bg_hit += np.isfinite(d_bg).sum()
        bg_n += bg.sum()
        mov_hit += np.isfinite(d_mv).sum()
        mov_n += (moving & near).sum()
        anns_a = [db.get("sample_annotation", t) for t in sa["anns"]]
        anns_b = [db.get("sample_annotation", t) for t in sb["anns"]]
        cb = np.array([a["translation"] for a in anns_b])
        for ann in anns_a:
            d = np.linalg.norm(cb - ann["translation"], axis=1).min()
            attrs = {db.get("attribute", t)["name"] for t in ann["attribute_tokens"]}
            if attrs & {"object_action_driving_straight_forward", "vehicle.moving", "object_action_walking",
                        "pedestrian.moving"}:
                moving_n += 1
                moving_same += d < 0.5
            if attrs & {"object_action_parked", "vehicle.parked"}:
                parked_same += d < 0.25  # the same spot, up to localization noise
    assert bg_n > 500 and mov_n > 100
    # "background" here is every unannotated point, so it includes what changes by design:
    # the clutter of the day (bins, cones, skips, food carts) and the foliage's leaf clumps
    assert bg_hit / bg_n > 0.6, bg_hit / bg_n
    assert mov_hit / mov_n < 0.3, mov_hit / mov_n
    assert bg_hit / bg_n > mov_hit / mov_n + 0.4
    assert moving_n > 20 and moving_same / moving_n < 0.1
    assert parked_same >= 3  # the persistent parked cars


def test_test_side_has_enough_gt_in_front(fmt, db):
    """>= 41 GT boxes ahead of the car (0-80 m) across the test side's keyframes, so R40
    can reach 100 for perfect predictions."""
    from pyquaternion import Quaternion

    axis, cutoff = (1, 1700.0) if fmt == "lyft" else (0, 1500.0)
    ahead = 0
    for s in db.sample:
        ep = db.get("ego_pose", db.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])
        if ep["translation"][axis] < cutoff:
            continue
        rot = Quaternion(ep["rotation"]).rotation_matrix
        for t in s["anns"]:
            c = rot.T @ (np.array(db.get("sample_annotation", t)["translation"]) - ep["translation"])
            ahead += 0 < c[0] <= 80 and abs(c[1]) < c[0]
    assert ahead >= 41


def test_nuscenes_sweeps(nusc, tiny_nuscenes_raw):
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    sweeps = [sd for sd in nusc.sample_data if not sd["is_key_frame"]]
    meta = json.loads((tiny_nuscenes_raw / "synth.json").read_text())
    assert len(sweeps) == meta["counts"]["sweeps"] > 0
    assert all(sd["filename"].startswith("sweeps/LIDAR_TOP/") for sd in sweeps)
    sample_ts = {s["token"]: s["timestamp"] for s in nusc.sample}
    total = 0
    for sd in sweeps[::10]:
        # a sweep belongs to the next keyframe's sample
        assert sd["timestamp"] < sample_ts[sd["sample_token"]]
        path, boxes, _ = nusc.get_sample_data(sd["token"])
        pts = LidarPointCloud.from_file(path).points[:3]
        counts = [int(points_in_box(b, pts).sum()) for b in boxes]
        assert len(boxes) > 0
        total += sum(counts)
    assert total > 100
