"""modest-bench against the MODEST authors' own code (../shared/thirdparty snapshot),
where it runs on CPU: their traversal matching (``split_traintest.py``, Lyft and
nuScenes, run as their scripts on our converted worlds), their ``project_to_2d`` rule,
and their ``eval.py`` (its ``rotate_iou`` under numba's CUDA simulator). Skipped when
the snapshot is absent. Their code is unpacked into a temporary folder, never copied
into the project.
"""

from __future__ import annotations

import ast
import json
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from modest_bench.dataset import Dataset

@pytest.fixture(scope="module")
def authors(authors_repo) -> Path:
    return authors_repo


# ----------------------------------------------------------------------------- traversals
def _ego(sdk, lidar_token):
    sd = sdk.get("sample_data", lidar_token)
    return sdk.get("ego_pose", sd["ego_pose_token"])


def _write_oxts(folder: Path, idx: int, ego: dict):
    """Their lyft2kitti / nusc2kitti oxts line: ego translation, then Euler xyz."""
    from scipy.spatial.transform import Rotation

    q = ego["rotation"]
    euler = Rotation.from_quat(list(q[1:]) + [q[0]]).as_euler("xyz")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{idx:06d}.txt").write_text(" ".join(str(x) for x in list(ego["translation"]) + list(euler)))


def _sequences(ds: Dataset) -> dict:
    seqs: dict = {}
    for fid, r in sorted(ds.frames.items(), key=lambda kv: (kv[1]["sequence"], kv[1]["timestamp"], kv[0])):
        seqs.setdefault(r["sequence"], []).append(fid)
    return seqs


def _lyft_sdk(raw):
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    jp = next(p.parent for p in Path(raw).glob("*/sample_data.json"))
    return LyftDataset(data_path=raw, json_path=jp, verbose=False)


def test_lyft_traversals_equal_the_authors_split_traintest(authors, tiny_lyft_raw, tiny_lyft_data, tmp_path):
    ds, sdk = Dataset(tiny_lyft_data), _lyft_sdk(tiny_lyft_raw)
    seqs = _sequences(ds)
    names = sorted(seqs)
    track_list = [[int(f) for f in seqs[s]] for s in names]
    for fid, r in ds.frames.items():
        _write_oxts(tmp_path / "kitti" / "training" / "oxts", int(fid), _ego(sdk, r["tokens"]["lidar"]))
    (tmp_path / "tracks.pkl").write_bytes(pickle.dumps(track_list))
    meta = tmp_path / "meta"
    meta.mkdir()
    script = authors / "data_preprocessing" / "lyft" / "split_traintest.py"
    r = subprocess.run([sys.executable, str(script), "--track_list_file", str(tmp_path / "tracks.pkl"),
                        "--data_root", str(tmp_path / "kitti"), "--save_root", str(meta)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    theirs_tracks = pickle.loads((meta / "fw70_2m_train_track_list.pkl").read_bytes())
    valid = pickle.loads((meta / "fw70_2m_valid_train_idx_info.pkl").read_bytes())
    expect = {f"{o:06d}": sorted((names[track_list.index(theirs_tracks[s])],
                                  [f"{theirs_tracks[s][int(k)]:06d}" for k in idx]) for s, idx in trav)
              for o, (_, _, trav) in valid.items()}
    got = {o: sorted((t.sequence, list(t.frames)) for t in ts) for o, ts in ds.traversals.items()}
    assert len(got) > 10 and got == expect
    # their train list (the frames with traversals) and full test list are our splits
    assert sorted((meta / "fw70_2m_train_idx.txt").read_text().split()) == sorted(ds.split("train"))
    test = (meta / "fw70_2m_full_test_idx.txt").read_text().split()
    assert sorted(test) == sorted(ds.split("test"))


def test_nuscenes_traversals_and_test_set_equal_the_authors(authors, tiny_nuscenes_raw, tiny_nuscenes_data, tmp_path):
    from nuscenes.nuscenes import NuScenes

    version = next(p.name for p in Path(tiny_nuscenes_raw).iterdir() if p.name.startswith("v1.0-"))
    sdk = NuScenes(version=version, dataroot=str(tiny_nuscenes_raw), verbose=False)
    ds = Dataset(tiny_nuscenes_data)
    seqs = _sequences(ds)
    names = sorted(seqs)
    track_list = [[int(f) for f in seqs[s]] for s in names]
    token_seq = {}
    for fid, r in ds.frames.items():
        token_seq[int(fid)] = r["tokens"]["lidar"]
        _write_oxts(tmp_path / "20hz" / "training" / "oxts", int(fid), _ego(sdk, r["tokens"]["lidar"]))
    keyframes = {s: [int(f) for f in seqs[s] if ds.frames[f]["keyframe"]] for s in names}
    meta = tmp_path / "meta"
    meta.mkdir()
    (meta / "track_infos.pkl").write_bytes(pickle.dumps((track_list, token_seq)))
    (meta / "labeled_tokens.pkl").write_bytes(pickle.dumps({k: token_seq[k] for ks in keyframes.values() for k in ks}))
    (meta / "sequence_mapping.pkl").write_bytes(pickle.dumps(keyframes))
    (meta / "scenes_tokens.pkl").write_bytes(pickle.dumps(names))
    script = authors / "data_preprocessing" / "nuscenes" / "split_traintest.py"
    r = subprocess.run([sys.executable, str(script), "--mata_file_root", str(meta), "--data_20hz_root",
                        str(tmp_path / "20hz"), "--save_root", str(meta)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    valid = pickle.loads((meta / "valid_idx_info.pkl").read_bytes())
    train = set(ds.split("train"))
    expect = {f"{o:06d}": sorted((names[s], [f"{track_list[s][int(k)]:06d}" for k in idx]) for s, idx in trav)
              for o, (_, _, trav) in valid.items() if f"{o:06d}" in train}
    got = {o: sorted((t.sequence, list(t.frames)) for t in ts) for o, ts in ds.traversals.items()}
    assert len(got) > 5 and got == expect
    assert sorted((meta / "train_idx.txt").read_text().split()) == sorted(ds.split("train"))
    # the test set: the test keyframes with >= 2 traversals (their test_idx.txt)
    test = (meta / "test_idx.txt").read_text().split()
    assert test and sorted(test) == sorted(ds.split("test"))


# ----------------------------------------------------------------------------- label_2 rule
def _their_function(path: Path, name: str, namespace: dict):
    """Their function's own source, compiled alone (their modules import CLI packages)."""
    tree = ast.parse(path.read_text())
    node = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == name)
    exec(compile(ast.Module([node], []), str(path), "exec"), namespace)
    return namespace[name]


def _authors_setup(calib):
    """Their camera: Tr with the real camera rotation and P = [K | 0] (RQ of our P2)."""
    from scipy.linalg import rq

    K, R = rq(calib.P2[:, :3])
    sign = np.diag(np.sign(np.diag(K)))
    K, R = K @ sign, sign @ R
    tr = calib.Tr_velo_to_cam
    return R @ tr[:, :3], R @ tr[:, 3], np.column_stack([K, np.zeros(3)])


def _random_boxes(rng, n):
    """LiDAR boxes around the camera's field of view's edges, behind and very near it."""
    x = rng.uniform(-8, 60, n)
    y = x * rng.uniform(-1.2, 1.2, n) + rng.normal(0, 2, n)
    z = rng.uniform(-1.5, 0.5, n)
    lwh = np.column_stack([rng.uniform(0.5, 14, n), rng.uniform(0.5, 3, n), rng.uniform(1, 4, n)])
    return np.column_stack([x, y, z, lwh, rng.uniform(-math.pi, math.pi, n)])


@pytest.mark.parametrize("fmt,rule", [("lyft", "corners-all"), ("nuscenes", "corners-front")])
def test_label_2_rule_equals_their_project_to_2d(authors, fmt, rule, request):
    # the lidar -> camera box move as their conversion makes it (KittiDB; this
    # lyft_dataset_sdk has no kitti module, its Box has the same methods)
    from nuscenes.utils.kitti import KittiDB

    from modest_bench.converters.fov import label_2_mask
    from modest_bench.geometry import labels_to_lidar

    if fmt == "lyft":
        from lyft_dataset_sdk.utils.data_classes import Box
        from lyft_dataset_sdk.utils.geometry_utils import view_points
        src = authors / "data_preprocessing" / "lyft" / "lyft2kitti.py"
    else:
        from nuscenes.utils.data_classes import Box
        from nuscenes.utils.geometry_utils import view_points
        src = authors / "data_preprocessing" / "nuscenes" / "nusc2kitti_boston.py"
    project_to_2d = _their_function(src, "project_to_2d", {"np": np, "view_points": view_points})
    ds = Dataset(request.getfixturevalue(f"tiny_{fmt}_data"))
    rng = np.random.default_rng(0)
    kept = checked = 0
    for fid in ds.split("train")[::4] + ds.split("test")[::4]:
        calib = ds.calib(fid)
        w, h = ds.image_size(fid)
        boxes = np.vstack([labels_to_lidar(ds.labels(fid, "label_full"), calib), _random_boxes(rng, 40)])
        rot, trans, p_left = _authors_setup(calib)
        theirs = []
        for b in boxes:
            box = Box(b[:3], [b[4], b[3], b[5]], Quaternion(axis=[0, 0, 1], angle=b[6]))
            cam = KittiDB.box_nuscenes_to_kitti(box, Quaternion(matrix=rot), trans, Quaternion(),
                                                kitti_to_nu_lidar_inv=Quaternion())
            out = project_to_2d(cam, p_left, h, w)
            theirs.append(bool(out["valid"]) if fmt == "lyft" else out is not None)
        ours = label_2_mask(boxes, calib, (w, h), rule)
        assert ours.tolist() == theirs, fid
        kept += int(ours.sum())
        checked += len(boxes)
    assert 0.1 * checked < kept < 0.9 * checked


# ----------------------------------------------------------------------------- eval.py
RUN_THEIR_EVAL = r'''
import json, pickle, sys
sys.path.insert(0, sys.argv[1])
from kitti_object_eval_python import eval as their_eval
out = []
for gt, dt in pickle.load(open(sys.argv[2], "rb")):
    _, ret = their_eval.get_range_eval_result(gt, dt, ["Dynamic"])
    out.append({k: float(v) for k, v in ret.items()})
print(json.dumps(out))
'''


def _anno(labels, score=None):
    n = len(labels)
    return {"name": np.array(["Dynamic"] * n), "truncated": labels.truncated, "occluded": labels.occluded,
            "alpha": labels.alpha, "bbox": labels.bbox, "dimensions": labels.dims[:, [2, 0, 1]].reshape(-1, 3),
            "location": labels.loc.reshape(-1, 3), "rotation_y": labels.ry,
            "score": labels.score if labels.score is not None else np.zeros(n)}


def test_evaluator_equals_their_eval_py(authors, tmp_path):
    """Three random worlds (ties, range boundaries, empty frames) in one run of theirs."""
    pytest.importorskip("numba.cuda")
    from test_eval_slow import random_world

    from modest_bench.evaluation import evaluate

    worlds = [random_world(seed, n_frames=8, max_gt=5, max_fp=3) for seed in range(3)]
    annos = [([_anno(gt[f]) for f in frames], [_anno(pred[f]) for f in frames]) for gt, pred, frames in worlds]
    (tmp_path / "annos.pkl").write_bytes(pickle.dumps(annos))
    pkg = authors / "downstream" / "OpenPCDet" / "pcdet" / "datasets" / "kitti"
    env = {**os.environ, "NUMBA_ENABLE_CUDASIM": "1"}
    r = subprocess.run([sys.executable, "-c", RUN_THEIR_EVAL, str(pkg), str(tmp_path / "annos.pkl")],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    results = json.loads(r.stdout.strip().splitlines()[-1])
    compared = 0
    for k, ((gt, pred, frames), theirs) in enumerate(zip(worlds, results)):
        ours = evaluate({"m": pred}, gt_dir=_write_gt(gt, tmp_path / f"gt{k}"), frames=frames)["methods"]["m"]
        for kind, metric in (("bev", "ap_bev_r40"), ("3d", "ap_3d_r40")):
            # their keys say "iou0.7"/"iou0.5"; for the class Dynamic those are IoU 0.5 / 0.25
            for key, iou in (("iou0.7", "0.5"), ("iou0.5", "0.25")):
                for lo, hi in ((0, 30), (30, 50), (50, 80), (0, 80)):
                    want = theirs[f"Dynamic_{kind}_{key}/{lo:02d}-{hi:02d}_R40"]
                    assert ours[metric][iou][f"{lo}-{hi}"] == pytest.approx(want, abs=1e-9), (k, kind, iou, lo, hi)
                    compared += want > 0
    assert compared >= 24, "the random worlds score too few non-zero APs to compare"


def _write_gt(gt, folder: Path) -> Path:
    from modest_bench.kitti import write_labels

    folder.mkdir(parents=True)
    for f, labels in gt.items():
        write_labels(folder / f"{f}.txt", labels)
    return folder
