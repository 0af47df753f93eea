"""Seeds: the per-frame pipeline on built scenes, generate_seeds on a hand-built dataset
(resume, manifest, skips, errors) and the `modest-bench seeds` command."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from modest_bench.cli import main
from modest_bench.errors import ConfigError, DataError
from modest_bench.geometry import labels_to_lidar
from modest_bench.iou import bev_iou
from modest_bench.kitti import Calib, read_labels, write_calib, write_pose, write_velodyne
from modest_bench.reference.seeds import LEGACY, SeedParams, generate_seeds, read_seeds_manifest, seeds_for_frame

IMAGE = (1920, 1080)


def front_calib():
    """The converted-dataset calibration: axis permutation, camera 1 m behind and 0.5 m
    below the LiDAR, a 1920x1080 pinhole looking forward."""
    tr = np.array([[0, -1, 0, 0], [0, 0, -1, 0.5], [1, 0, 0, 1.0]], float)
    k = np.array([[1000, 0, 960, 0], [0, 1000, 540, 0], [0, 0, 1, 0]], float)
    return Calib(P0=k, P1=k, P2=k, P3=k, Tr_velo_to_cam=tr)


def box_surface(rng, box, n):
    """n points on the sides and top of a LiDAR box (x y z l w h yaw), 2 cm noise."""
    x, y, z, l, w, h, yaw = box
    face = rng.integers(0, 5, n)  # 0/1 front/back, 2/3 left/right, 4 top
    u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n)
    local = np.column_stack([u * l, v * w, rng.uniform(-0.5, 0.5, n) * h])
    local[face == 0, 0], local[face == 1, 0] = l / 2, -l / 2
    local[face == 2, 1], local[face == 3, 1] = w / 2, -w / 2
    local[face == 4, 2] = h / 2
    local += rng.normal(0, 0.02, (n, 3))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([x + local[:, 0] * c - local[:, 1] * s, y + local[:, 0] * s + local[:, 1] * c,
                            z + local[:, 2]])


GROUND_Z = -1.8
MOVING = [(12.0, 3.0, 4.6, 1.9, 1.6, 0.3), (25.0, -4.0, 4.4, 1.8, 1.5, -0.2),
          (18.0, 8.0, 0.7, 0.7, 1.75, 0.0), (35.0, 1.0, 10.0, 2.6, 3.0, 1.4), (-15.0, 2.0, 4.5, 1.9, 1.6, 0.0)]
PARKED = [(20.0, -9.0, 4.5, 1.9, 1.6, 0.05)]


def scene(seed=0):
    """Ground, four moving objects in front (one behind the car: outside the camera), a
    parked car and a wall (persistent: high tau), a floating sign."""
    rng = np.random.default_rng(seed)
    g = rng.uniform([-40, -30], [60, 30], (30000, 2))
    parts = [np.column_stack([g, GROUND_Z + rng.normal(0, 0.02, len(g))])]
    taus = [rng.uniform(0.6, 1.0, len(g))]
    truth = []
    for objs, lo, hi in ((MOVING, 0.0, 0.15), (PARKED, 0.85, 1.0)):
        for x, y, l, w, h, yaw in objs:
            b = (x, y, GROUND_Z + h / 2 + 0.02, l, w, h, yaw)
            pts = box_surface(rng, b, 500)
            parts.append(pts)
            taus.append(rng.uniform(lo, hi, len(pts)))
            truth.append(b)
    wall = np.column_stack([rng.uniform(15, 35, 2000), np.full(2000, 15.0) + rng.normal(0, 0.02, 2000),
                            rng.uniform(GROUND_Z, GROUND_Z + 3, 2000)])
    sign = rng.normal([15, -6, 1.5], 0.15, (200, 3))  # 3.3 m above the road
    parts += [wall, sign]
    taus += [rng.uniform(0.85, 1.0, len(wall)), rng.uniform(0, 0.1, len(sign))]
    pts, tau = np.vstack(parts), np.concatenate(taus)
    order = rng.permutation(len(pts))
    pts4 = np.column_stack([pts[order], rng.uniform(0, 1, len(pts))]).astype(np.float32)
    return pts4, tau[order].astype(np.float32), np.array(truth)


def matched(boxes, truth, thr=0.5):
    if not len(boxes):
        return np.zeros(len(truth), bool)
    iou = bev_iou(truth[:, [0, 1, 3, 4, 6]], boxes[:, [0, 1, 3, 4, 6]])
    return iou.max(1) > thr


def test_modest_finds_moving_objects_only():
    pts, tau, truth = scene(0)
    boxes, info = seeds_for_frame(pts, tau, front_calib(), IMAGE, SeedParams.for_variant("modest"))
    hit = matched(boxes, truth)
    # the four moving objects in front; not the one behind the car, not the parked one
    assert hit.tolist() == [True, True, True, True, False, False], (hit, boxes.round(2), info)
    assert len(boxes) == 4, boxes.round(2)
    assert info["after_fov"] == 4 and info["after_nms"] == 5  # the one behind the car
    np.testing.assert_allclose(info["plane"][3], -GROUND_Z, atol=0.02)
    assert np.all(boxes[:, 3] >= boxes[:, 4])
    # the bottom of every seed is the lowest scan point (ground included) strictly inside
    # its footprint (the authors' rule), brute force here; with 2 cm ground noise, the road
    bottom = boxes[:, 2] - boxes[:, 5] / 2
    p = pts[:, :3].astype(np.float64)
    for k, (x, y, _, l, w, _, yaw) in enumerate(boxes):
        u = (p[:, 0] - x) * np.cos(yaw) + (p[:, 1] - y) * np.sin(yaw)
        v = -(p[:, 0] - x) * np.sin(yaw) + (p[:, 1] - y) * np.cos(yaw)
        assert bottom[k] == pytest.approx(p[(np.abs(u) < l / 2) & (np.abs(v) < w / 2), 2].min(), abs=1e-9)
    np.testing.assert_allclose(bottom, GROUND_Z, atol=0.1)
    # the legacy rule: min(plane, lowest cluster point), i.e. the road within 5 cm
    legacy, _ = seeds_for_frame(pts, tau, front_calib(), IMAGE, SeedParams.for_variant("modest", **LEGACY))
    assert len(legacy) == 4
    np.testing.assert_allclose(legacy[:, 2] - legacy[:, 5] / 2, GROUND_Z, atol=0.05)


def test_modest_pp_keeps_persistent_objects():
    pts, tau, truth = scene(0)
    boxes, info = seeds_for_frame(pts, None, front_calib(), IMAGE, SeedParams.for_variant("modest-pp"))
    hit = matched(boxes, truth)
    assert hit.tolist() == [True, True, True, True, False, True], (hit, boxes.round(2))
    # the wall is a "seed" too: MODEST-PP has no way to tell it from a bus
    assert len(boxes) > hit.sum()


@pytest.mark.parametrize("variant", ["modest", "modest-pp"])
@pytest.mark.parametrize("seed", [1, 2])
def test_fast_equals_reference(variant, seed):
    pts, tau, _ = scene(seed)
    # a smaller frame: the references (sklearn, Python loops) are slow
    keep = np.random.default_rng(seed).random(len(pts)) < 0.5
    pts, tau = pts[keep], tau[keep]
    p = SeedParams.for_variant(variant)
    fast, info_f = seeds_for_frame(pts, tau, front_calib(), IMAGE, p)
    ref, info_r = seeds_for_frame(pts, tau, front_calib(), IMAGE, p, fast=False)
    assert info_f == info_r, f"{variant} seed {seed}"
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-5, err_msg=f"{variant} seed {seed}")


def test_reproducible_and_inputs_untouched():
    pts, tau, _ = scene(3)
    p0, t0 = pts.copy(), tau.copy()
    a, _ = seeds_for_frame(pts, tau, front_calib(), IMAGE, {"seed": 5})
    b, _ = seeds_for_frame(pts, tau, front_calib(), IMAGE, {"seed": 5})
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pts, p0)
    np.testing.assert_array_equal(tau, t0)


def test_frame_bad_inputs():
    pts, tau, _ = scene(4)
    bad = pts.copy()
    bad[123, 1] = np.inf
    with pytest.raises(DataError, match="point 123 has non-finite"):
        seeds_for_frame(bad, tau, front_calib(), IMAGE)
    with pytest.raises(DataError, match="PP scores for"):
        seeds_for_frame(pts, tau[:-1], front_calib(), IMAGE)
    with pytest.raises(DataError, match="needs PP scores"):
        seeds_for_frame(pts, None, front_calib(), IMAGE)
    with pytest.raises(ConfigError, match="unknown seed parameter.*'epss'"):
        seeds_for_frame(pts, tau, front_calib(), IMAGE, {"epss": 0.2})
    with pytest.raises(ConfigError, match="The 'eps' parameter of SeedParams must be a float in"):
        SeedParams(eps=-1.0)
    assert SeedParams.from_dict(SeedParams.for_variant("modest-pp").to_dict()) == SeedParams.for_variant("modest-pp")
    assert json.loads(json.dumps(SeedParams().to_dict())) == SeedParams().to_dict()


# ----------------------------------------------------------------------------- a dataset
def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build_dataset(root, n_frames=4, with_pp=True, skip=("000003",)):
    """A minimal converted dataset (DESIGN.md layout) of built scenes, with PP scores in
    the PP step's format; frame 000003 has no traversals (skipped by the PP step)."""
    (root / "ImageSets").mkdir(parents=True)
    ids = [f"{i:06d}" for i in range(n_frames)]
    (root / "meta.json").write_text(json.dumps({"source": "lyft", "version": "synthetic"}))
    (root / "ImageSets/train.txt").write_text("\n".join(ids) + "\n")
    (root / "ImageSets/test.txt").write_text("")
    rows, trav = [], []
    for i, fid in enumerate(ids):
        pts, tau, _ = scene(10 + i)
        write_velodyne(root / f"training/velodyne/{fid}.bin", pts)
        write_calib(root / f"training/calib/{fid}.txt", front_calib())
        write_pose(root / f"training/pose/{fid}.txt", np.eye(4))
        rows.append({"id": fid, "sequence": "s00", "timestamp": i, "xy": [0, 0], "yaw": 0.0,
                     "split": "train", "image_size": list(IMAGE), "keyframe": True})
        if fid not in skip:
            trav.append({"frame": fid, "traversals": [{"sequence": "s01", "frames": []},
                                                      {"sequence": "s02", "frames": []}]})
        if with_pp and fid not in skip:
            (root / "pp_score").mkdir(exist_ok=True)
            np.save(root / f"pp_score/{fid}.npy", tau)
    (root / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (root / "traversals.jsonl").write_text("".join(json.dumps(r) + "\n" for r in trav))
    if with_pp:
        manifest = {"version": 1, "params": {"radius": 0.3, "window": None,
                                             "traversals_sha256": _sha(root / "traversals.jsonl"),
                                             "meta_sha256": _sha(root / "meta.json")},
                    "frames": {f: 2 for f in ids if f not in skip},
                    "skipped": {f: "no traversals in traversals.jsonl" for f in skip},
                    "complete": True, "last_run": {"computed": n_frames - len(skip)}}
        (root / "pp_score/manifest.json").write_text(json.dumps(manifest))
    return root


@pytest.fixture(scope="module")
def handmade(tmp_path_factory):
    return build_dataset(tmp_path_factory.mktemp("seeds_data") / "data")


def snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_generate_seeds_writes_labels_and_manifest(handmade, tmp_path):
    before = {p: p.stat().st_mtime_ns for p in handmade.rglob("*") if p.is_file()}
    out = generate_seeds(handmade, tmp_path / "seeds", workers=1, progress=False)
    man = read_seeds_manifest(out)
    assert man["complete"] and man["variant"] == "modest" and man["split"] == "train"
    assert sorted(man["frames"]) == ["000000", "000001", "000002"]
    assert "no PP score" in man["skipped"]["000003"] and not (out / "000003.txt").exists()
    assert man["params"]["eps"] == 0.1 and man["params"]["ground_z_max"] == -1.5
    assert man["pp_manifest_sha256"] and man["data_meta_sha256"]
    calib = front_calib()
    for fid, n in man["frames"].items():
        labels = read_labels(out / f"{fid}.txt")
        assert len(labels) == n == 4, (fid, n)
        assert set(labels.type) == {"Dynamic"} and labels.score is None
        lines = (out / f"{fid}.txt").read_text().splitlines()
        assert all(len(line.split()) == 15 for line in lines)
        # the written camera-frame labels are the frame's seeds, to round-trip precision
        from modest_bench.reference.pp_score import load_pp_score
        from modest_bench.kitti import read_velodyne

        pts = read_velodyne(handmade / f"training/velodyne/{fid}.bin")
        boxes, _ = seeds_for_frame(pts, load_pp_score(handmade, fid), calib, IMAGE)
        np.testing.assert_allclose(labels_to_lidar(labels, calib)[:, :6], boxes[:, :6], atol=1e-9)
        assert np.all(labels.bbox[:, 2] > labels.bbox[:, 0])
    # inputs untouched
    assert before == {p: p.stat().st_mtime_ns for p in handmade.rglob("*") if p.is_file()}


def test_resume_skips_and_changed_parameter_redoes(handmade, tmp_path):
    out = tmp_path / "seeds"
    generate_seeds(handmade, out, workers=1, progress=False)
    first = snapshot(out)
    # a finished frame is not recomputed: make it recognisable, rerun, it stays
    (out / "000001.txt").write_text("")
    os.remove(out / "000002.txt")  # as if the run had been killed before this frame
    generate_seeds(handmade, out, workers=1, progress=False)
    assert (out / "000001.txt").read_text() == ""
    assert (out / "000002.txt").read_bytes() == first["000002.txt"]
    # --overwrite redoes everything
    generate_seeds(handmade, out, workers=1, progress=False, overwrite=True)
    assert snapshot(out) == first
    # a changed parameter redoes every frame and says so in the manifest
    (out / "000001.txt").write_text("")
    generate_seeds(handmade, out, workers=1, progress=False, nms_iou=0.5)
    assert read_seeds_manifest(out)["params"]["nms_iou"] == 0.5
    assert (out / "000001.txt").read_bytes() == first["000001.txt"]
    # another variant in the same folder replaces the old seeds (no stale MODEST files)
    generate_seeds(handmade, out, variant="modest-pp", workers=1, progress=False)
    man = read_seeds_manifest(out)
    assert man["variant"] == "modest-pp" and man["pp_manifest_sha256"] is None
    assert sorted(man["frames"]) == ["000000", "000001", "000002", "000003"]  # no PP needed


def test_local_workers_match_inline(handmade, tmp_path):
    a = generate_seeds(handmade, tmp_path / "a", workers=1, progress=False)
    b = generate_seeds(handmade, tmp_path / "b", workers=2, progress=False)
    assert snapshot(a) == snapshot(b)


def test_missing_pp_scores_is_a_clear_error(tmp_path):
    data = build_dataset(tmp_path / "nopp", n_frames=1, with_pp=False, skip=())
    with pytest.raises(DataError, match="PP scores are missing.*modest-bench pp-score"):
        generate_seeds(data, tmp_path / "seeds", workers=1, progress=False)
    assert not (tmp_path / "seeds").exists()  # nothing half-written
    out = generate_seeds(data, tmp_path / "seeds", variant="modest-pp", workers=1, progress=False)
    assert read_seeds_manifest(out)["frames"] == {"000000": 6}  # + the parked car and the wall


def test_refuses_foreign_folder_and_names_bad_frame(handmade, tmp_path):
    foreign = tmp_path / "gt"
    foreign.mkdir()
    (foreign / "000000.txt").write_text("Car 0 0 0 0 0 1 1 1.5 1.6 4 1 1 10 0\n")
    with pytest.raises(ConfigError, match="not a seeds folder"):
        generate_seeds(handmade, foreign, workers=1, progress=False)
    assert (foreign / "000000.txt").read_text().startswith("Car")
    with pytest.raises(ConfigError, match="is a file"):
        generate_seeds(handmade, foreign / "000000.txt", workers=1, progress=False)
    with pytest.raises(ConfigError, match="frame 000009 is not in split 'train'"):
        generate_seeds(handmade, tmp_path / "x", workers=1, progress=False, frames=["000000", "000009"])
    # a NaN in one scan: the error names the frame
    import shutil

    data = tmp_path / "data"
    shutil.copytree(handmade, data)
    pts = np.fromfile(data / "training/velodyne/000002.bin", np.float32).reshape(-1, 4)
    pts[7, 0] = np.nan
    write_velodyne(data / "training/velodyne/000002.bin", pts)
    with pytest.raises(DataError, match="frame 000002: point 7 has non-finite"):
        generate_seeds(data, tmp_path / "s", workers=1, progress=False)


# ----------------------------------------------------------------------------- the CLI
def run_cli(args, capsys):
    with pytest.raises(SystemExit) as e:
        main(args)
        raise SystemExit(0)
    cap = capsys.readouterr()
    return e.value.code, cap.out, cap.err


def test_cli_seeds(handmade, tmp_path, capsys):
    out = tmp_path / "labels"
    code, stdout, err = run_cli(["seeds", "--data", str(handmade), "--out", str(out), "--workers", "1"], capsys)
    assert code == 0, err
    assert "12 modest seeds in 3 frames" in stdout and "1 frames skipped" in stdout
    assert len(list(out.glob("*.txt"))) == 3


def test_cli_bad_input(tmp_path, capsys, handmade):
    data = build_dataset(tmp_path / "nopp", n_frames=1, with_pp=False, skip=())
    code, _, err = run_cli(["seeds", "--data", str(data), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and err.count("\n") == 1 and "PP scores are missing" in err, err
    assert not (tmp_path / "o").exists()
    code, _, err = run_cli(["seeds", "--data", str(data), "--out", str(tmp_path / "o"), "--variant", "pp"], capsys)
    assert code == 2 and "'pp' is not one of" in err
    code, _, err = run_cli(["seeds", "--data", str(tmp_path / "absent"), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "does not exist" in err
    code, _, err = run_cli(["seeds", "--data", str(tmp_path), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "no meta.json" in err
    code, _, err = run_cli(["seeds", "--data", str(handmade), "--out", str(tmp_path / "o"), "--workers", "0"],
                           capsys)
    assert code == 2 and "--workers" in err


def test_console_script_subprocess(tmp_path):
    data = build_dataset(tmp_path / "nopp", n_frames=1, with_pp=False, skip=())
    r = subprocess.run([sys.executable, "-c", "from modest_bench.cli import main; main()", "seeds",
                        "--data", str(data), "--out", str(tmp_path / "o"), "--variant", "modest-pp",
                        "--workers", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "6 modest-pp seeds in 1 frames" in r.stdout


@pytest.mark.slow
def test_ray_executor_matches_local(handmade, tmp_path):
    pytest.importorskip("ray")
    a = generate_seeds(handmade, tmp_path / "local", workers=1, progress=False)
    b = generate_seeds(handmade, tmp_path / "ray", workers=2, executor="ray", progress=False)
    assert snapshot(a) == snapshot(b)


def test_cli_fov_rule_label_2_keeps_the_seeds_label_2_would_hold(tiny_lyft_pp, tiny_lyft_seeds, tmp_path, capsys):
    """``--fov-rule label_2`` on Lyft data: the seeds are the view-free seeds the corners
    rule keeps (the authors' centre rule's seeds among them, and some at the image's edge
    besides); the default's manifest names no rule, so seeds from before it stay valid."""
    from modest_bench.converters.fov import label_2_mask
    from modest_bench.dataset import Dataset

    ds = Dataset(tiny_lyft_pp)
    args = ["seeds", "--data", str(tiny_lyft_pp), "--workers", "1"]
    code, _, err = run_cli(args + ["--out", str(tmp_path / "l2"), "--fov-rule", "label_2"], capsys)
    assert code == 0, err
    generate_seeds(tiny_lyft_pp, tmp_path / "all", workers=1, progress=False, fov=False)
    assert read_seeds_manifest(tmp_path / "l2")["params"]["fov_rule"] == "corners-all"
    assert "fov_rule" not in read_seeds_manifest(tiny_lyft_seeds)["params"]
    extra = 0
    for f in sorted((tmp_path / "all").glob("*.txt")):
        every, calib = read_labels(f), ds.calib(f.stem)
        if not len(every):
            continue
        keep = label_2_mask(labels_to_lidar(every, calib), calib, ds.image_size(f.stem), "corners-all")
        got, centre = read_labels(tmp_path / "l2" / f.name), read_labels(tiny_lyft_seeds / f.name)
        np.testing.assert_allclose(got.loc, every.loc[keep], atol=1e-9, err_msg=f.stem)
        assert {tuple(v) for v in centre.loc.round(4)} <= {tuple(v) for v in got.loc.round(4)}, f.stem
        extra += len(got) - len(centre)
    assert extra > 0
    code, _, err = run_cli(args + ["--out", str(tmp_path / "bad"), "--fov-rule", "middle"], capsys)
    assert code == 2 and "--fov-rule" in err and not (tmp_path / "bad").exists()
    with pytest.raises(ConfigError, match="fov_rule"):
        SeedParams(fov_rule="middle")
