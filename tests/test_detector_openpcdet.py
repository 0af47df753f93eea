"""The ``openpcdet`` adapter's own logic (labels, config, paths, failures, CLI, selftrain)
with a fake OpenPCDet: a checkout skeleton and a fake ``python`` for its three command
lines. That it meets the real OpenPCDet (infos, GT database, config loading, dataloader,
train.py / test.py argument parsing and output folders) is tested in
``test_openpcdet_real.py`` on OpenPCDet's own code."""

from __future__ import annotations

import json
import os
import stat
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from modest_bench.detectors.base import get_detector
from modest_bench.detectors.openpcdet import PAPER_RANGE, merge_config, output_dir, result_pkl_path
from modest_bench.errors import ConfigError, ContractError, WorkError
from modest_bench.kitti import Labels, read_labels, write_labels

from test_detector_scene import build_scene_data

KITTI_DATASET = """\
DATASET: 'KittiDataset'
DATA_PATH: '../data/kitti'
POINT_CLOUD_RANGE: [0, -40, -3, 70.4, 40, 1]
DATA_SPLIT: {'train': train, 'test': val}
INFO_PATH: {'train': [kitti_infos_train.pkl], 'test': [kitti_infos_val.pkl]}
FOV_POINTS_ONLY: True
DATA_AUGMENTOR:
    DISABLE_AUG_LIST: ['placeholder']
    AUG_CONFIG_LIST:
        - NAME: gt_sampling
          USE_ROAD_PLANE: True
          DB_INFO_PATH: [kitti_dbinfos_train.pkl]
          PREPARE: {filter_by_min_points: ['Car:5', 'Pedestrian:5', 'Cyclist:5'], filter_by_difficulty: [-1]}
          SAMPLE_GROUPS: ['Car:20', 'Pedestrian:15', 'Cyclist:15']
          NUM_POINT_FEATURES: 4
        - NAME: random_world_flip
          ALONG_AXIS_LIST: ['x']
DATA_PROCESSOR:
    - NAME: mask_points_and_boxes_outside_range
    - NAME: transform_points_to_voxels
      VOXEL_SIZE: [0.05, 0.05, 0.1]
"""

POINTRCNN = """\
CLASS_NAMES: ['Car', 'Pedestrian', 'Cyclist']
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/kitti_dataset.yaml
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
        - NAME: sample_points
          NUM_POINTS: {'train': 16384, 'test': 16384}
MODEL:
    NAME: PointRCNN
    POINT_HEAD:
        NAME: PointHeadBox
        TARGET_CONFIG:
            BOX_CODER: PointResidualCoder
            BOX_CODER_CONFIG:
                use_mean_size: True
                mean_size: [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]
OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 80
"""

POINTPILLAR = """\
CLASS_NAMES: ['Car', 'Pedestrian', 'Cyclist']
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/kitti_dataset.yaml
MODEL:
    NAME: PointPillar
    DENSE_HEAD:
        NAME: AnchorHeadSingle
        ANCHOR_GENERATOR_CONFIG: [
            {'class_name': 'Car', 'anchor_sizes': [[3.9, 1.6, 1.56]], 'anchor_rotations': [0, 1.57],
             'anchor_bottom_heights': [-1.78], 'align_center': False, 'feature_map_stride': 2,
             'matched_threshold': 0.6, 'unmatched_threshold': 0.45},
            {'class_name': 'Pedestrian', 'anchor_sizes': [[0.8, 0.6, 1.73]], 'anchor_rotations': [0, 1.57],
             'anchor_bottom_heights': [-0.6], 'align_center': False, 'feature_map_stride': 2,
             'matched_threshold': 0.5, 'unmatched_threshold': 0.35}
        ]
OPTIMIZATION:
    NUM_EPOCHS: 80
"""

FAKE = r'''#!{python}
"""Fake interpreter for OpenPCDet's tools: honours the adapter's three command lines."""
import argparse, json, os, pickle, re, sys
from pathlib import Path
import numpy as np
import yaml

args = sys.argv[1:]
with open(os.environ["FAKE_OPCD_LOG"], "a") as f:
    f.write(json.dumps({{"cwd": os.getcwd(), "argv": args, "pythonpath": os.environ.get("PYTHONPATH", "")}}) + "\n")
fail = os.environ.get("FAKE_OPCD_FAIL", "")
if args[0] == "-c" and "create_kitti_infos" in args[1]:
    script, cfg, root, cls, workers = args[1:6]
    assert "create_kitti_infos" in script and Path(cfg).is_file()
    root = Path(root)
    for split in ("train", "val", "test"):
        ids = (root / "ImageSets" / f"{{split}}.txt").read_text().split()
        infos = []
        for i in ids:
            assert (root / "training" / "velodyne" / f"{{i}}.bin").is_file()
            assert (root / "training" / "calib" / f"{{i}}.txt").is_file()
            assert (root / "training" / "image_2" / f"{{i}}.png").is_file()
            text = (root / "training" / "label_2" / f"{{i}}.txt").read_text()
            assert text.strip(), "an empty label file crashes OpenPCDet's get_infos"
            infos.append({{"point_cloud": {{"lidar_idx": i}}, "n_lines": len(text.splitlines())}})
        pickle.dump(infos, open(root / f"kitti_infos_{{split}}.pkl", "wb"))
    pickle.dump({{cls: []}}, open(root / "kitti_dbinfos_train.pkl", "wb"))
    sys.exit(0)
assert args[0] == "-c" and "runpy.run_path" in args[1]  # the adapter's boot, then the tool
args = args[2:]
p = argparse.ArgumentParser()
for a in ("--cfg_file", "--ckpt", "--extra_tag", "--eval_tag"):
    p.add_argument(a, default="default" if a in ("--extra_tag", "--eval_tag") else None)
for a in ("--batch_size", "--epochs", "--workers"):
    p.add_argument(a, type=int)
p.add_argument("--fix_random_seed", action="store_true")
p.add_argument("--merge_all_iters_to_one_epoch", action="store_true")
a = p.parse_args(args[1:])
assert Path.cwd().name == "tools" and (Path.cwd() / args[0]).is_file()
cfg = yaml.safe_load(open(a.cfg_file))
data = Path(cfg["DATA_CONFIG"]["DATA_PATH"])
out = Path.cwd().parent / "output" / "/".join(a.cfg_file.split("/")[1:-1]) / Path(a.cfg_file).stem / a.extra_tag
crash = cfg["CLASS_NAMES"] != ["Car"]  # stock KITTI eval: KeyError 'Dynamic', after writing outputs
if args[0] == "train.py":
    assert (data / "kitti_infos_train.pkl").is_file()
    if fail != "train":
        ck = out / "ckpt" / f"checkpoint_epoch_{{a.epochs or cfg['OPTIMIZATION']['NUM_EPOCHS']}}.pth"
        ck.parent.mkdir(parents=True, exist_ok=True)
        ck.write_bytes(b"fake weights")
    print("KeyError: 'Dynamic'" if crash else "done")
    sys.exit(1 if crash or fail == "train" else 0)
if args[0] == "test.py":
    if fail == "test":
        print("CUDA error: no kernel image"); sys.exit(1)
    ids = (data / "ImageSets" / "val.txt").read_text().split()
    nums = re.findall(r"\d+", a.ckpt)
    res = out / "eval" / f"epoch_{{nums[-1] if nums else 'no_number'}}" / cfg["DATA_CONFIG"]["DATA_SPLIT"]["test"] / a.eval_tag
    res.mkdir(parents=True, exist_ok=True)
    annos = []
    for k, i in enumerate(ids):
        n = k % 3
        annos.append({{"frame_id": i, "name": np.array(["Dynamic"] * n), "score": np.linspace(0.9, 0.5, n),
                      "location": np.tile([1.0, 1.7, 10.0 + k], (n, 1)), "dimensions": np.tile([4.0, 1.5, 1.8], (n, 1)),
                      "rotation_y": np.full(n, 0.25), "bbox": np.tile([10.0, 20, 30, 40], (n, 1)),
                      "alpha": np.zeros(n), "truncated": np.zeros(n), "occluded": np.zeros(n),
                      "boxes_lidar": np.zeros((n, 7))}})
    if fail == "pkl":
        annos[1]["dimensions"] = np.tile([-4.0, 1.5, 1.8], (1, 1))
    pickle.dump(annos, open(res / "result.pkl", "wb"))
    sys.exit(1 if crash else 0)
sys.exit(3)
'''


@pytest.fixture()
def fake_opcd(tmp_path, monkeypatch):
    root = tmp_path / "OpenPCDet"
    tools = root / "tools"
    (tools / "cfgs" / "kitti_models").mkdir(parents=True)
    (tools / "cfgs" / "dataset_configs").mkdir(parents=True)
    (tools / "train.py").write_text("# OpenPCDet's train.py (run by the fake interpreter)\n")
    (tools / "test.py").write_text("# OpenPCDet's test.py\n")
    (tools / "cfgs" / "dataset_configs" / "kitti_dataset.yaml").write_text(KITTI_DATASET)
    (tools / "cfgs" / "kitti_models" / "pointrcnn.yaml").write_text(POINTRCNN)
    (tools / "cfgs" / "kitti_models" / "pointpillar.yaml").write_text(POINTPILLAR)
    py = tmp_path / "fake_python"
    py.write_text(FAKE.format(python=sys.executable))
    py.chmod(py.stat().st_mode | stat.S_IXUSR)
    log = tmp_path / "calls.jsonl"
    monkeypatch.setenv("FAKE_OPCD_LOG", str(log))
    monkeypatch.delenv("FAKE_OPCD_FAIL", raising=False)
    return root, py, log


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return build_scene_data(tmp_path_factory.mktemp("scene") / "data", n_train=5, n_test=4, seed=3, images=True)


@pytest.fixture()
def seeds(scene, tmp_path):
    """Seeds as the seed generator writes them: type Dynamic, 2D box all zero; one frame empty."""
    out = tmp_path / "seeds"
    out.mkdir()
    for k, f in enumerate((scene / "ImageSets" / "train.txt").read_text().split()):
        lab = read_labels(scene / "training" / "label_2" / f"{f}.txt")
        lab = Labels.from_boxes(lab.loc, lab.dims, lab.ry) if k else Labels.empty()
        write_labels(out / f"{f}.txt", lab)
    return out


def _calls(log):
    return [json.loads(line) for line in log.read_text().splitlines()]


def test_merge_config_follows_openpcdet(fake_opcd):
    root, _, _ = fake_opcd
    tools = root / "tools"
    cfg = merge_config({}, yaml.safe_load((tools / "cfgs/kitti_models/pointrcnn.yaml").read_text()), tools)
    dc = cfg["DATA_CONFIG"]
    assert "_BASE_CONFIG_" not in dc
    assert dc["DATASET"] == "KittiDataset" and dc["DATA_SPLIT"] == {"train": "train", "test": "val"}
    # the model's own DATA_PROCESSOR replaces the dataset's list
    assert [p["NAME"] for p in dc["DATA_PROCESSOR"]] == ["mask_points_and_boxes_outside_range", "sample_points"]
    assert cfg["OPTIMIZATION"] == {"BATCH_SIZE_PER_GPU": 2, "NUM_EPOCHS": 80}


def test_train_and_predict_through_fake_openpcdet(fake_opcd, scene, seeds, tmp_path):
    root, py, log = fake_opcd
    det = get_detector("openpcdet", openpcdet_root=str(root), python=str(py), epochs=3, batch_size=2, workers=1)
    work = tmp_path / "model"
    ckpt = det.train(scene, "train", seeds, work, seed=5)
    assert ckpt == work.resolve() / "checkpoint_epoch_3.pth" and ckpt.read_bytes() == b"fake weights"
    # the layout OpenPCDet's KITTI loader reads
    d = work / "opcd_data"
    train = (scene / "ImageSets" / "train.txt").read_text().split()
    assert (d / "ImageSets" / "train.txt").read_text().split() == train
    assert (d / "ImageSets" / "val.txt").read_text().split() == train[:1]
    for kind in ("velodyne", "calib", "image_2"):
        assert (d / "training" / kind).is_symlink()
        assert (d / "training" / kind).resolve() == (scene / "training" / kind).resolve()
    assert (d / "training" / "label_2" / f"{train[0]}.txt").read_text().startswith("DontCare ")
    lab = read_labels(d / "training" / "label_2" / f"{train[1]}.txt")
    src = read_labels(seeds / f"{train[1]}.txt")
    assert set(lab.type) == {"Dynamic"} and len(lab) == len(src)
    np.testing.assert_array_equal(lab.loc, src.loc)
    gt = read_labels(scene / "training" / "label_2" / f"{train[1]}.txt")  # its 2D boxes are projections
    np.testing.assert_allclose(lab.bbox, gt.bbox, atol=1e-6)
    # the config
    cfg = yaml.safe_load((work / "opcd_cfg" / "pointrcnn_modest.yaml").read_text())
    assert cfg["CLASS_NAMES"] == ["Dynamic"]
    assert cfg["DATA_CONFIG"]["POINT_CLOUD_RANGE"] == list(PAPER_RANGE)
    assert cfg["DATA_CONFIG"]["DATA_PATH"] == str(d.resolve())
    assert cfg["OPTIMIZATION"]["NUM_EPOCHS"] == 3
    # PointRCNN keeps OpenPCDet's mean sizes, as the authors' configs do
    assert cfg["MODEL"]["POINT_HEAD"]["TARGET_CONFIG"]["BOX_CODER_CONFIG"]["mean_size"] == \
        [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]
    assert cfg["DATA_CONFIG"]["DATA_PROCESSOR"][1]["NUM_POINTS"] == {"train": 12288, "test": 12288}
    gts = cfg["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"][0]
    assert gts["PREPARE"] == {"filter_by_min_points": ["Dynamic:5"], "filter_by_difficulty": []}
    assert gts["SAMPLE_GROUPS"] == ["Dynamic:40"]
    assert gts["USE_ROAD_PLANE"] is False  # the scene has no planes/
    # the command lines
    calls = _calls(log)
    assert len(calls) == 2
    assert "create_kitti_infos" in calls[0]["argv"][1] and calls[1]["argv"][2] == "train.py"
    tr = calls[1]
    assert Path(tr["cwd"]) == root / "tools" and tr["pythonpath"].split(os.pathsep)[0] == str(root)
    argv = tr["argv"]
    assert argv[argv.index("--epochs") + 1] == "3" and argv[argv.index("--batch_size") + 1] == "2"
    assert "--fix_random_seed" in argv and "--merge_all_iters_to_one_epoch" in argv
    meta = json.loads((work / "openpcdet.json").read_text())
    assert meta["train_exit_code"] == 1  # the stock KITTI eval failing on 'Dynamic' is tolerated

    out = tmp_path / "pred"
    det.predict(scene, "test", ckpt, out)
    test = (scene / "ImageSets" / "test.txt").read_text().split()
    assert sorted(p.stem for p in out.glob("*.txt")) == sorted(test)
    for k, f in enumerate(test):
        lab = read_labels(out / f"{f}.txt", require_score=True)
        assert len(lab) == k % 3
        if len(lab):
            np.testing.assert_allclose(lab.dims[0], [1.5, 1.8, 4.0])  # l h w -> h w l
            np.testing.assert_allclose(lab.loc[0], [1.0, 1.7, 10.0 + k])
            assert lab.score[0] == pytest.approx(0.9)
    te = _calls(log)[-1]["argv"]
    assert te[2] == "test.py" and te[te.index("--ckpt") + 1] == str(ckpt)
    pred_cfg = yaml.safe_load(Path(te[te.index("--cfg_file") + 1]).read_text()) if Path(
        te[te.index("--cfg_file") + 1]).exists() else None
    assert pred_cfg is None  # the prediction workspace is removed after success
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".pred")]


def test_anchor_model_config(fake_opcd, scene, seeds, tmp_path):
    root, py, _ = fake_opcd
    det = get_detector("openpcdet", openpcdet_root=str(root), python=str(py), model="pointpillar", epochs=2,
                       class_name="Car")
    det.train(scene, "train", seeds, tmp_path / "m", seed=0)
    cfg = yaml.safe_load((tmp_path / "m" / "opcd_cfg" / "pointpillar_modest.yaml").read_text())
    anchors = cfg["MODEL"]["DENSE_HEAD"]["ANCHOR_GENERATOR_CONFIG"]
    assert len(anchors) == 1 and anchors[0]["class_name"] == "Car"
    assert anchors[0]["anchor_sizes"] == [[2.0, 1.0, 1.7]] and anchors[0]["feature_map_stride"] == 2
    assert anchors[0]["anchor_bottom_heights"] == [-1.6] and anchors[0]["matched_threshold"] == 0.5
    assert json.loads((tmp_path / "m" / "openpcdet.json").read_text())["train_exit_code"] == 0


def test_openpcdet_output_paths():
    root = Path("/o")
    cfg = Path("/w/r/model/opcd_cfg/pointrcnn_modest.yaml")
    assert output_dir(root, cfg, "t") == Path("/o/output/w/r/model/opcd_cfg/pointrcnn_modest/t")
    assert result_pkl_path(root, cfg, "t", Path("/w/round_03/model/checkpoint_epoch_60.pth")) == \
        Path("/o/output/w/r/model/opcd_cfg/pointrcnn_modest/t/eval/epoch_60/val/default/result.pkl")


@pytest.mark.parametrize("fail,err,match", [("train", WorkError, r"train.py \(exit code 1\) wrote no .*checkpoint_epoch_2"),
                                            ("test", WorkError, r"test.py \(exit code 1\) wrote no .*result.pkl"),
                                            ("pkl", ContractError, r"result.pkl: entry 1 .*non-positive size")])
def test_failures_are_clear(fake_opcd, scene, seeds, tmp_path, monkeypatch, fail, err, match):
    root, py, _ = fake_opcd
    det = get_detector("openpcdet", openpcdet_root=str(root), python=str(py), epochs=2)
    if fail == "train":
        monkeypatch.setenv("FAKE_OPCD_FAIL", fail)
        with pytest.raises(err, match=match):
            det.train(scene, "train", seeds, tmp_path / "m", seed=0)
        assert not (tmp_path / "m" / "checkpoint_epoch_2.pth").exists()
        return
    ckpt = det.train(scene, "train", seeds, tmp_path / "m", seed=0)
    monkeypatch.setenv("FAKE_OPCD_FAIL", fail)
    with pytest.raises(err, match=match):
        det.predict(scene, "test", ckpt, tmp_path / "pred")
    assert not (tmp_path / "pred").exists()


def test_bad_options(fake_opcd, tmp_path):
    root, py, _ = fake_opcd
    with pytest.raises(ConfigError, match="needs --openpcdet-root"):
        get_detector("openpcdet")
    with pytest.raises(ConfigError, match="tools/train.py"):
        get_detector("openpcdet", openpcdet_root=str(tmp_path))
    with pytest.raises(ConfigError, match="nosuch.yaml does not exist"):
        get_detector("openpcdet", openpcdet_root=str(root), model="nosuch")
    with pytest.raises(ConfigError, match="point_cloud_range"):
        get_detector("openpcdet", openpcdet_root=str(root), point_cloud_range=[0, 1])


def test_selftrain_r0_with_fake_openpcdet(fake_opcd, scene, seeds, tmp_path):
    from modest_bench.selftrain import selftrain

    root, py, _ = fake_opcd
    res = selftrain(scene, tmp_path / "w", seeds=seeds, detector="openpcdet", rounds=0, workers=1, progress=False,
                    detector_options={"openpcdet_root": str(root), "python": str(py), "epochs": 1})
    assert res["rounds"][0]["eval"]["counts"]["frames"] == 4
    assert (tmp_path / "w" / "round_00" / "DONE").is_file()


def test_cli_openpcdet_root(fake_opcd, scene, seeds, tmp_path):
    from click.testing import CliRunner

    from modest_bench.cli import cli

    root, py, _ = fake_opcd
    base = ["train", "--data", str(scene), "--labels", str(seeds), "--work", str(tmp_path / "m"),
            "--openpcdet-root", str(root), "-o", f"python={py}", "-o", "epochs=1"]
    r = CliRunner().invoke(cli, base + ["--detector", "openpcdet"])
    assert r.exit_code == 0, r.output
    assert r.output.strip().endswith("checkpoint_epoch_1.pth")
    r = CliRunner().invoke(cli, base + ["--detector", "bev"])
    assert r.exit_code == 2 and "only applies to --detector openpcdet" in r.output
