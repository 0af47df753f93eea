"""Converted DATA and the ``openpcdet`` adapter against OpenPCDet's own code.

The snapshots in ``../shared/thirdparty`` (upstream 8caccce and the MODEST authors' fork)
are unpacked once a session with NumPy stand-ins for their compiled ops
(``opcd_standins.py``); everything else runs as it is: the documented
``create_kitti_infos`` command line, ``KittiDataset.__getitem__``, ``cfg_from_yaml_file``,
``build_dataloader``, and ``tools/train.py`` / ``tools/test.py``'s own argument parsing.
Only the CUDA training and testing themselves are faked. OpenPCDet's info builder spends
~30 ms a box in ``scipy.spatial.Delaunay``, so the command runs on views of a few frames
written by the same :func:`write_view` the converter uses (the converter's own full view
is checked file by file).
"""

from __future__ import annotations

import ast
import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import opcd_standins as standins
from modest_bench.converters.openpcdet_view import DONTCARE, VIEW, write_view
from modest_bench.dataset import Dataset
from modest_bench.geometry import labels_to_lidar
from modest_bench.kitti import Labels, read_labels, write_labels

pytestmark = [pytest.mark.skipif(not standins.available(), reason="../shared/thirdparty is absent"),
              pytest.mark.skipif(bool(standins.missing_packages()),
                                 reason=f"OpenPCDet's imports need {standins.missing_packages()} (scripts/install.sh)")]

FORK_INFOS = ("import functools, runpy, yaml; yaml.load = functools.partial(yaml.load, Loader=yaml.SafeLoader); "
              "runpy.run_module('pcdet.datasets.kitti.kitti_dataset', run_name='__main__')")


@pytest.fixture(scope="session")
def opcd(tmp_path_factory):
    base = tmp_path_factory.mktemp("openpcdet")
    return {"upstream": standins.unpack("upstream", base), "fork": standins.unpack("fork", base),
            "shims": standins.shims(base)}


def _env(opcd, root):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(opcd["shims"]), str(root)])
    return env


@pytest.fixture()
def in_process(opcd, monkeypatch):
    """Import ``pcdet`` of one snapshot in this process (modules dropped afterwards)."""
    def use(kind):
        root = opcd[kind]
        for p in (str(opcd["shims"]), str(root)):
            monkeypatch.syspath_prepend(p)
        return root
    yield use
    for name in [m for m in sys.modules if m == "pcdet" or m.startswith(("pcdet.", "torchvision", "av2", "spconv"))]:
        del sys.modules[name]


def _small_data(data: Path, out: Path, n: int, empty=(), no_plane=()) -> Path:
    """DATA seen through links, ImageSets cut to ``n`` frames a split, with ``empty``
    frames' GT emptied and, when ``no_plane`` is given, road planes fitted as the
    converter's ``--planes`` does except for ``no_plane`` (a failed fit)."""
    from modest_bench.reference.ground import fit_ground_plane, plane_to_camera, write_plane_file

    out.mkdir(parents=True)
    for entry in data.iterdir():
        if entry.name not in ("ImageSets", "training", VIEW):
            (out / entry.name).symlink_to(entry.resolve())
    ids = {s: (data / "ImageSets" / f"{s}.txt").read_text().split()[:n] for s in ("train", "test")}
    for s, key in (("train", "train"), ("test", "test"), ("val", "test")):
        (out / "ImageSets").mkdir(exist_ok=True)
        (out / "ImageSets" / f"{s}.txt").write_text("".join(i + "\n" for i in ids[key]))
    (out / "training").mkdir()
    for kind in ("velodyne", "calib", "image_2", "pose", "label_full"):
        (out / "training" / kind).symlink_to((data / "training" / kind).resolve())
    (out / "training" / "label_2").mkdir()
    ds = Dataset(data)
    z_max = -1.3 if ds.meta["source"] == "nuscenes" else -1.5  # the converter's ground candidates
    for i in ids["train"] + ids["test"]:
        dst = out / "training" / "label_2" / f"{i}.txt"
        if i in empty:
            dst.write_text("")
        else:
            dst.symlink_to((data / "training" / "label_2" / f"{i}.txt").resolve())
        if no_plane and i not in no_plane:
            plane = fit_ground_plane(ds.points(i), z_max=z_max, seed=0)
            write_plane_file(out / "training" / "planes" / f"{i}.txt", plane_to_camera(plane, ds.calib(i)))
    return out


def _link_data_kitti(root: Path, view: Path) -> None:
    (root / "data").mkdir(exist_ok=True)
    link = root / "data" / "kitti"
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(view, target_is_directory=True)


def _infos_command(kind):
    cfg = "tools/cfgs/dataset_configs/kitti_dataset.yaml"
    if kind == "upstream":
        return [sys.executable, "-m", "pcdet.datasets.kitti.kitti_dataset", "create_kitti_infos", cfg]
    return [sys.executable, "-c", FORK_INFOS, "create_kitti_infos", cfg, "../data/kitti", "True"]


# ----------------------------------------------------------------------------- the converter's view
@pytest.mark.parametrize("fixture", ["tiny_lyft_data", "tiny_nuscenes_data"])
def test_converted_data_has_the_openpcdet_view(request, fixture):
    data = request.getfixturevalue(fixture)
    view = data / VIEW
    for s, src in (("train", "train"), ("val", "test"), ("test", "test")):
        assert (view / "ImageSets" / f"{s}.txt").read_text() == (data / "ImageSets" / f"{src}.txt").read_text()
    for split_dir in ("training", "testing"):
        for kind in ("velodyne", "calib", "image_2"):
            link = view / split_dir / kind
            assert link.is_symlink() and not os.path.isabs(os.readlink(link))  # DATA stays movable
            assert link.resolve() == (data / "training" / kind).resolve()
    ids = set((data / "ImageSets" / "train.txt").read_text().split() + (data / "ImageSets" / "test.txt").read_text().split())
    files = sorted((view / "training" / "label_2").iterdir())
    assert {p.stem for p in files} == ids
    for p in files:
        own = data / "training" / "label_2" / p.name
        if own.read_text().strip():
            assert p.is_symlink() and p.resolve() == own.resolve()
        else:
            assert p.read_text() == DONTCARE


# ----------------------------------------------------------------------------- create_kitti_infos
@pytest.mark.parametrize("kind,fixture", [("upstream", "tiny_lyft_data"), ("fork", "tiny_lyft_data"),
                                          ("upstream", "tiny_nuscenes_data"), ("fork", "tiny_nuscenes_data")])
def test_documented_create_kitti_infos(request, opcd, tmp_path, kind, fixture):
    data = request.getfixturevalue(fixture)
    ids = (data / "ImageSets" / "train.txt").read_text().split()
    empty, no_plane = ids[1:2], ids[2:3]
    small = _small_data(data, tmp_path / "DATA", 4, empty=empty, no_plane=no_plane)
    view = write_view(small)
    # the failed fit got the plane of the nearest fitted frame of its sequence, in its own frame
    from modest_bench.reference.ground import plane_from_camera

    ds_small = Dataset(small)
    filled = view / "training" / "planes" / f"{no_plane[0]}.txt"
    assert filled.is_file() and not filled.is_symlink()
    seq = ds_small.frames[no_plane[0]]["sequence"]
    fitted = [f for f in ids[:4] if f not in no_plane and ds_small.frames[f]["sequence"] == seq]
    near = min(fitted, key=lambda f: abs(ds_small.frames[f]["timestamp"] - ds_small.frames[no_plane[0]]["timestamp"]))
    mine = [float(v) for v in filled.read_text().splitlines()[3].split()]  # OpenPCDet reads line 4
    np.testing.assert_allclose(plane_from_camera(mine, ds_small.calib(no_plane[0])),
                               plane_from_camera(ds_small.plane(near), ds_small.calib(near)), atol=1e-9)
    root = opcd[kind]
    _link_data_kitti(root, view)
    r = subprocess.run(_infos_command(kind), cwd=root, env=_env(opcd, root), capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    train = pickle.loads((view / "kitti_infos_train.pkl").read_bytes())
    val = pickle.loads((view / "kitti_infos_val.pkl").read_bytes())
    assert [i["point_cloud"]["lidar_idx"] for i in train] == ids[:4]
    assert [i["point_cloud"]["lidar_idx"] for i in val] == (data / "ImageSets" / "test.txt").read_text().split()[:4]
    if kind == "upstream":  # the split 'test' is read from testing/
        test = pickle.loads((view / "kitti_infos_test.pkl").read_bytes())
        assert [i["point_cloud"]["lidar_idx"] for i in test] == [i["point_cloud"]["lidar_idx"] for i in val]
    ds = Dataset(data)
    db = pickle.loads((view / "kitti_dbinfos_train.pkl").read_bytes())
    n_db = 0
    for k, info in enumerate(train + val):
        fid = info["point_cloud"]["lidar_idx"]
        annos = info["annos"]
        ours = ds.labels(fid) if fid not in empty else Labels.empty()
        keep = annos["name"] != "DontCare"
        assert list(annos["name"][keep]) == list(ours.type)
        # OpenPCDet's own calib + label parsing puts every box on ours
        np.testing.assert_allclose(annos["gt_boxes_lidar"][:, :3], labels_to_lidar(ours, ds.calib(fid))[:, :3],
                                   atol=1e-4)
        assert tuple(info["image"]["image_shape"]) == tuple(ds.image_size(fid))[::-1]
        if k < len(train):
            n_db += len(ours)
    assert sum(len(v) for v in db.values()) == n_db
    for entries in db.values():
        for e in entries:
            pts = np.fromfile(view / e["path"], np.float32).reshape(-1, 4)
            assert len(pts) == e["num_points_in_gt"]
    # the GT database holds exactly the points our box test finds (1 cm margin in x, y)
    e = max((e for v in db.values() for e in v), key=lambda e: e["num_points_in_gt"])
    box = e["box3d_lidar"]
    pts = ds.points(e["image_idx"])[:, :3].astype(np.float64) - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    lx, ly = pts[:, 0] * c + pts[:, 1] * s, -pts[:, 0] * s + pts[:, 1] * c
    inside = (np.abs(lx) < box[3] / 2 + 0.01) & (np.abs(ly) < box[4] / 2 + 0.01) & (np.abs(pts[:, 2]) <= box[5] / 2)
    assert abs(int(inside.sum()) - e["num_points_in_gt"]) <= 1  # float32 vs float64 on the boundary
    assert e["num_points_in_gt"] > 0


# ----------------------------------------------------------------------------- the adapter
# A fake interpreter for the two CUDA processes only: create_kitti_infos goes to the real
# interpreter; for train.py / test.py it runs the adapter's boot code (the sparse-scan
# sampling), the tool's own ``parse_config`` (taken from its source), OpenPCDet's
# ``build_dataloader`` and one batch, then writes what the tool would (a checkpoint; a
# result.pkl made by OpenPCDet's own ``generate_prediction_dicts`` from the GT boxes).
FAKE = r'''#!{python}
import ast, argparse, json, os, pickle, sys
from pathlib import Path
import numpy as np
args = sys.argv[1:]
if args[0] == "-c" and "create_kitti_infos" in args[1]:
    os.execv({python!r}, [{python!r}, *args])
from modest_bench.detectors.openpcdet import RUN_TOOL, SPARSE_SAMPLING
assert args[0] == "-c" and args[1] == SPARSE_SAMPLING + RUN_TOOL
tool, rest = args[2], args[3:]
exec(SPARSE_SAMPLING, {{}})
src = Path(tool).read_text()
for line in ("output_dir = cfg.ROOT_DIR / 'output' / cfg.EXP_GROUP_PATH / cfg.TAG / args.extra_tag",
             "ckpt_dir = output_dir / 'ckpt'" if tool == "train.py" else "eval_output_dir = output_dir / 'eval'"):
    assert line in src, line
import torch
from pcdet.config import cfg, cfg_from_list, cfg_from_yaml_file
from pcdet.datasets import build_dataloader
fn = next(n for n in ast.parse(src).body if isinstance(n, ast.FunctionDef) and n.name == "parse_config")
ns = {{"argparse": argparse, "Path": Path, "np": np, "cfg": cfg, "cfg_from_yaml_file": cfg_from_yaml_file,
      "cfg_from_list": cfg_from_list}}
exec(compile(ast.Module([fn], type_ignores=[]), tool, "exec"), ns)
sys.argv = [tool, *rest]
a, cfg = ns["parse_config"]()
out = cfg.ROOT_DIR / "output" / cfg.EXP_GROUP_PATH / cfg.TAG / a.extra_tag
train = tool == "train.py"
epochs = (a.epochs or cfg.OPTIMIZATION.NUM_EPOCHS) if train else 0
ds, loader, _ = build_dataloader(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES,
                                 batch_size=a.batch_size or cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU, dist=False,
                                 workers=0, training=train, total_epochs=epochs,
                                 merge_all_iters_to_one_epoch=train and a.merge_all_iters_to_one_epoch)
batch = next(iter(loader))
rec = {{"tool": tool, "argv": rest, "out": str(out), "epochs": epochs, "tag": a.extra_tag,
       "points_per_sample": np.bincount(batch["points"][:, 0].astype(int)).tolist(),
       "gt_boxes": list(batch["gt_boxes"].shape) if "gt_boxes" in batch else None, "samples": len(ds),
       "cfg": json.loads(json.dumps(cfg, default=str))}}
with open(os.environ["FAKE_OPCD_LOG"], "a") as f:
    f.write(json.dumps(rec) + "\n")
if train:
    ck = out / "ckpt" / ("checkpoint_epoch_%d.pth" % epochs)
    ck.parent.mkdir(parents=True, exist_ok=True)
    ck.write_bytes(b"weights of the CUDA run")
    sys.exit(0)
from pcdet.utils import box_utils, object3d_kitti
annos = []
for info in ds.kitti_infos:
    fid = info["point_cloud"]["lidar_idx"]
    calib = ds.get_calib(fid)
    objs = object3d_kitti.get_objects_from_label(Path(os.environ["FAKE_OPCD_GT"]) / (fid + ".txt"))
    cam = np.array([[*o.loc, o.l, o.h, o.w, o.ry] for o in objs], np.float32).reshape(-1, 7)
    boxes = box_utils.boxes3d_kitti_camera_to_lidar(cam, calib)
    n = len(boxes)
    pred = [{{"pred_boxes": torch.from_numpy(boxes), "pred_scores": torch.linspace(0.9, 0.5, n),
             "pred_labels": torch.ones(n, dtype=torch.long)}}]
    bd = {{"frame_id": [fid], "calib": [calib], "image_shape": torch.from_numpy(info["image"]["image_shape"][None])}}
    annos += ds.generate_prediction_dicts(bd, pred, cfg.CLASS_NAMES)
nums = __import__("re").findall(r"\d+", a.ckpt)
res = out / "eval" / ("epoch_%s" % nums[-1]) / cfg.DATA_CONFIG.DATA_SPLIT["test"] / a.eval_tag
res.mkdir(parents=True, exist_ok=True)
pickle.dump(annos, open(res / "result.pkl", "wb"))
'''


@pytest.fixture()
def small_world(tiny_lyft_data, tmp_path):
    """tiny Lyft seen as selftrain sees it (6 train, 4 test frames) and seed-like labels:
    GT boxes as type Dynamic with an all-zero 2D box, one frame without any."""
    from modest_bench.selftrain import _data_view

    ds = Dataset(tiny_lyft_data)
    train, test = ds.split("train")[:6], ds.split("test")[:4]
    data = _data_view(ds, tmp_path / "data", train, test)
    seeds = tmp_path / "seeds"
    for k, f in enumerate(train):
        lab = ds.labels(f)
        write_labels(seeds / f"{f}.txt", Labels.from_boxes(lab.loc, lab.dims, lab.ry) if k != 2 else Labels.empty())
    return data, seeds, train, test


def test_adapter_pre_training_path_on_real_openpcdet(opcd, small_world, tmp_path, monkeypatch, in_process):
    from modest_bench.detectors.base import get_detector
    from modest_bench.detectors.openpcdet import AUTHORS, output_dir

    data, seeds, train, test = small_world
    root = opcd["upstream"]
    py = tmp_path / "fake_python"
    py.write_text(FAKE.format(python=sys.executable))
    py.chmod(0o755)
    log = tmp_path / "calls.jsonl"
    monkeypatch.setenv("FAKE_OPCD_LOG", str(log))
    monkeypatch.setenv("FAKE_OPCD_GT", str(data / "training" / "label_2"))
    monkeypatch.setenv("PYTHONPATH", str(opcd["shims"]))
    det = get_detector("openpcdet", openpcdet_root=str(root), python=str(py), workers=0)
    work = tmp_path / "model"
    ckpt = det.train(data, "train", seeds, work, seed=1)
    assert ckpt.name == "checkpoint_epoch_60.pth" and ckpt.read_bytes() == b"weights of the CUDA run"
    rec = json.loads(log.read_text().splitlines()[0])
    # train.py's own parser read what the adapter meant, and the outputs are where the adapter looks
    cfg_file = work.resolve() / "opcd_cfg" / "pointrcnn_modest.yaml"
    assert Path(rec["out"]) == output_dir(root, cfg_file, rec["tag"])
    assert rec["epochs"] == AUTHORS["lyft"]["epochs"] and "--merge_all_iters_to_one_epoch" in rec["argv"]
    # the authors' point count, reached on scans sparser than half of it
    assert rec["points_per_sample"] == [12288, 12288]
    assert rec["samples"] == len(train) * 60  # merge_all_iters_to_one_epoch
    dc = rec["cfg"]["DATA_CONFIG"]
    assert dc["DATA_PATH"] == str((work / "opcd_data").resolve())
    infos = pickle.loads((work / "opcd_data" / "kitti_infos_train.pkl").read_bytes())
    assert [i["point_cloud"]["lidar_idx"] for i in infos] == train
    assert list(infos[2]["annos"]["name"]) == ["DontCare"]  # the frame without seeds
    db = pickle.loads((work / "opcd_data" / "kitti_dbinfos_train.pkl").read_bytes())
    n_seed = sum(len(read_labels(seeds / f"{f}.txt")) for f in train)
    assert list(db) == ["Dynamic"] and len(db["Dynamic"]) == n_seed

    out = tmp_path / "pred"
    det.predict(data, "test", ckpt, out)
    rec = json.loads(log.read_text().splitlines()[1])
    assert rec["tool"] == "test.py" and rec["points_per_sample"] == [12288, 12288]
    ds = Dataset(data)
    for k, f in enumerate(test):
        pred, gt = read_labels(out / f"{f}.txt", require_score=True), ds.labels(f)
        # OpenPCDet's own prediction dicts, read back by the adapter, are the GT boxes
        np.testing.assert_allclose(pred.loc, gt.loc, atol=1e-4)
        np.testing.assert_allclose(pred.dims, gt.dims, atol=1e-5)
        assert set(pred.type) <= {"Dynamic"}


def test_getitem_train_and_test_mode_and_sparse_sampling(opcd, small_world, tmp_path, in_process):
    """KittiDataset.__getitem__ on the adapter's folder and config: GT sampling with road
    planes (one fit missing), augmentation, PointRCNN's sampling; upstream's own sampling
    fails on these scans, the adapter's boot code makes it the fork's."""
    from modest_bench.detectors.base import get_detector
    from modest_bench.detectors.openpcdet import SPARSE_SAMPLING

    data, seeds, train, test = small_world
    small = _small_data(data, tmp_path / "planes_data", 6, no_plane=train[3:4])
    root = in_process("upstream")
    det = get_detector("openpcdet", openpcdet_root=str(root), python=sys.executable, workers=0)
    os.environ["PYTHONPATH"] = str(opcd["shims"])
    try:
        prep = det.prepare_training(small, "train", seeds, tmp_path / "m")
    finally:
        del os.environ["PYTHONPATH"]
    from pcdet.config import cfg, cfg_from_yaml_file
    from pcdet.datasets.kitti.kitti_dataset import KittiDataset

    cfg_from_yaml_file(str(prep["cfg"]), cfg)
    gts = next(a for a in cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST if a.NAME == "gt_sampling")
    assert gts.USE_ROAD_PLANE is True  # every frame has a plane in the view
    ds = KittiDataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True, root_path=Path(cfg.DATA_CONFIG.DATA_PATH))
    np.random.seed(0)
    with pytest.raises(ValueError, match="larger sample than population"):
        ds[0]  # upstream's sample_points on a sparse scan: the crash
    exec(SPARSE_SAMPLING, {})
    ds = KittiDataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True, root_path=Path(cfg.DATA_CONFIG.DATA_PATH))
    for k in range(len(ds)):  # GT sampling (road planes: frame 3's is its neighbour's), augmentation
        item = ds[k]
        assert item["points"].shape == (12288, 4) and item["gt_boxes"].shape[1] == 8
    test_ds = KittiDataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=False, root_path=Path(cfg.DATA_CONFIG.DATA_PATH))
    item = test_ds[0]
    assert item["points"].shape == (12288, 4) and item["frame_id"] == train[0]
    ours = labels_to_lidar(read_labels(seeds / f"{train[0]}.txt"), Dataset(data).calib(train[0]))
    assert len(item["gt_boxes"]) > 0  # boxes outside the range are dropped, the others are ours
    gap = np.linalg.norm(item["gt_boxes"][:, None, :3] - ours[None, :, :3], axis=2).min(axis=1)
    assert gap.max() < 1e-4


@pytest.mark.parametrize("kind", ["upstream", "fork"])
@pytest.mark.parametrize("fixture,authors", [("tiny_lyft_data", "lyft_models"),
                                             ("tiny_nuscenes_data", "nuscenes_boston_models")])
def test_default_config_is_the_authors(request, opcd, in_process, tmp_path, monkeypatch, kind, fixture, authors):
    """The adapter's default PointRCNN config, read by OpenPCDet's cfg_from_yaml_file, equals
    the authors' own config of the fork for that source, key by key, but for the data path."""
    from easydict import EasyDict

    from modest_bench.detectors.base import get_detector

    data = request.getfixturevalue(fixture)
    root = in_process(kind)
    det = get_detector("openpcdet", openpcdet_root=str(root))
    ours = det.write_config(tmp_path / "pointrcnn_modest.yaml", tmp_path / "d", use_planes=True, ds=Dataset(data))
    from pcdet.config import cfg_from_yaml_file

    theirs_file = opcd["fork"] / "tools" / "cfgs" / authors / "pointrcnn_dynamic_obj.yaml"
    monkeypatch.chdir(opcd["fork"] / "tools")  # _BASE_CONFIG_ is relative to tools/
    theirs = cfg_from_yaml_file(str(theirs_file), EasyDict())
    monkeypatch.chdir(root / "tools")
    mine = cfg_from_yaml_file(str(ours), EasyDict())
    assert mine.DATA_CONFIG.pop("DATA_PATH") == str((tmp_path / "d").resolve())
    theirs.DATA_CONFIG.pop("DATA_PATH")
    theirs.DATA_CONFIG.pop("_BASE_CONFIG_")  # OpenPCDet keeps the key; ours is resolved already
    flat = lambda d, p="": {k2: v2 for k, v in d.items() for k2, v2 in  # noqa: E731
                            (flat(v, f"{p}{k}.").items() if isinstance(v, dict) else [(f"{p}{k}", v)])}
    mine, theirs = flat(json.loads(json.dumps(mine))), flat(json.loads(json.dumps(theirs)))
    assert {k: (mine.get(k), theirs.get(k)) for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k)} == {}
