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

pytestmark = pytest.mark.skipif(not standins.available(), reason="../shared/thirdparty is absent")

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
