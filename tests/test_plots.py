"""Figures: what they draw is checked against independent computations."""

import json

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import Delaunay

from helpers import run_cli
from modest_bench.dataset import Dataset
from modest_bench.geometry import corners_lidar, labels_to_lidar
from modest_bench.plots import plot_ap_vs_round, plot_bev, pp_object_background
from modest_bench.reference.pp_score import load_pp_score


def _is_picture(path):
    img = np.asarray(Image.open(path).convert("L"))
    return img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 5


def _frames_with_pp(ds):
    return sorted(p.stem for p in (ds.root / "pp_score").glob("*.npy"))


def test_pp_object_background_matches_hull_test(tiny_lyft_pp):
    ds = Dataset(tiny_lyft_pp)
    fid = _frames_with_pp(ds)[0]
    obj, bg = pp_object_background(ds, [fid], gt="label_full", min_height=0.3)
    pts, tau = ds.points(fid), load_pp_score(ds.root, fid)
    boxes = labels_to_lidar(ds.labels(fid, "label_full"), ds.calib(fid))
    inside = np.zeros(len(pts), bool)
    for c in corners_lidar(boxes):
        inside |= Delaunay(c).find_simplex(pts[:, :3]) >= 0
    ground = pts[:, 2] < np.percentile(pts[:, 2], 10) + 0.3
    np.testing.assert_array_equal(np.sort(obj), np.sort(tau[inside]))
    np.testing.assert_array_equal(np.sort(bg), np.sort(tau[~inside & ~ground]))
    # the paper's Fig. 4, over every frame with scores (one frame may hold a skip or a food
    # cart of the day, whose points are ephemeral background): mobile-object points are far
    # less persistent than background
    obj, bg = pp_object_background(ds, _frames_with_pp(ds), gt="label_full", min_height=0.3)
    assert obj.mean() < bg.mean() - 0.2


def test_plot_bev_draws_every_box(tiny_lyft_pp, tiny_lyft_seeds, tmp_path):
    ds = Dataset(tiny_lyft_pp)
    fid = _frames_with_pp(ds)[0]
    drawn = plot_bev(ds, fid, tmp_path / "bev.png", label_dirs={"seeds": tiny_lyft_seeds})
    assert drawn == {"GT": len(ds.labels(fid)), "seeds": len(list(open(tiny_lyft_seeds / f"{fid}.txt")))}
    assert _is_picture(tmp_path / "bev.png")




def test_plot_cli(tiny_lyft_pp, tiny_lyft_seeds, tmp_path, capsys):
    ds = Dataset(tiny_lyft_pp)
    fid = _frames_with_pp(ds)[0]
    assert run_cli(["plot", "bev", "--data", str(ds.root), "--frame", fid, "--labels", f"seeds={tiny_lyft_seeds}",
              "--out", str(tmp_path / "a.png")]).code == 0 and _is_picture(tmp_path / "a.png")
    assert run_cli(["plot", "pp-hist", "--data", str(ds.root), "--out", str(tmp_path / "h.png")]).code == 0
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert stats["object_mean"] < stats["background_mean"] and _is_picture(tmp_path / "h.png")
    # a label folder without the frame's file: one line, exit 2, no picture
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run_cli(["plot", "bev", "--data", str(ds.root), "--frame", fid, "--labels", f"x={empty}",
              "--out", str(tmp_path / "b.png")]).code == 2 and not (tmp_path / "b.png").exists()
    assert fid in capsys.readouterr().err
    assert run_cli(["plot", "bev", "--data", str(ds.root), "--frame", fid, "--labels", "nonsense",
              "--out", str(tmp_path / "c.png")]).code == 2


def test_ap_vs_round_picture(tmp_path):
    plot_ap_vs_round({"MODEST": [40.0, 45.0, 50.0]}, tmp_path / "r.png", reference={"supervised": 66.0})
    assert _is_picture(tmp_path / "r.png")
