"""`modest-bench synth` as a user runs it, determinism, and interrupted runs."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from modest_bench.cli import cli
from modest_bench.synth import generate

# a very small world: one drive per district, 2 s, few beams (seconds to build)
SMALL = dict(duration_s=2.0, traversals=1, reverse_traversals=0, beams=8)


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _invoke(args):
    """Run the console entry point in a fresh process, as a user does."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", "from modest_bench.cli import main; main()", *args],
                          capture_output=True, text=True, timeout=300)


def test_same_seed_same_bytes_any_workers(tmp_path):
    a = generate(tmp_path / "a", fmt="lyft", seed=3, workers=1, progress=False, **SMALL)
    b = generate(tmp_path / "b", fmt="lyft", seed=3, workers=2, progress=False, **SMALL)
    c = generate(tmp_path / "c", fmt="lyft", seed=4, workers=1, progress=False, **SMALL)
    da, db, dc = _digest(a), _digest(b), _digest(c)
    assert da == db
    tables = [k for k in da if k.endswith(".json") and "/" in k]
    assert len(tables) == 13
    assert all(da[k] != dc[k] for k in tables if not k.endswith(("visibility.json", "sensor.json",
                                                                  "category.json", "attribute.json")))


def test_cli_writes_a_dataset_the_sdk_loads(tmp_path):
    out = tmp_path / "raw"
    r = CliRunner().invoke(cli, ["synth", "--preset", "tiny", "--format", "nuscenes", "--out", str(out),
                                 "--seed", "1", "--beams", "8", "--workers", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "wrote" in r.output and "keyframes" in r.output
    meta = json.loads((out / "synth.json").read_text())
    assert meta["lidar"]["beams"] == 8 and meta["seed"] == 1 and meta["format"] == "nuscenes"
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=meta["version"], dataroot=str(out), verbose=False)
    assert len(nusc.sample) == meta["counts"]["samples"] > 0
    rings = set()
    from nuscenes.utils.data_classes import LidarPointCloud
    import numpy as np

    for sd in nusc.sample_data[:5]:
        if sd["fileformat"] == "pcd":
            pts = np.fromfile(out / sd["filename"], np.float32).reshape(-1, 5)
            rings |= set(np.unique(pts[:, 4]).astype(int))
            assert LidarPointCloud.from_file(str(out / sd["filename"])).points.shape[1] == len(pts)
    assert rings <= set(range(8)) and len(rings) > 3


@pytest.mark.parametrize("args, needle", [
    (["--preset", "huge"], "'preset'"),
    (["--beams", "0"], "'beams'"),
    (["--beams", "-4"], "'beams'"),
    (["--format", "kitti"], "'fmt'"),
])
def test_bad_options_one_line_exit_2(tmp_path, args, needle):
    out = tmp_path / "raw"
    r = _invoke(["synth", "--out", str(out), "--quiet", *args])
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_refuses_a_non_empty_out_and_leaves_it_alone(tmp_path):
    out = tmp_path / "raw"
    out.mkdir()
    (out / "mine.txt").write_text("precious")
    r = _invoke(["synth", "--out", str(out), "--quiet"])
    assert r.returncode == 2 and "not empty" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    # --overwrite only replaces an earlier synthetic dataset, never a user's folder
    r = _invoke(["synth", "--out", str(out), "--quiet", "--overwrite"])
    assert r.returncode == 2 and "refusing" in r.stderr
    assert [p.name for p in out.iterdir()] == ["mine.txt"] and (out / "mine.txt").read_text() == "precious"
    f = tmp_path / "file"
    f.write_text("x")
    r = _invoke(["synth", "--out", str(f), "--quiet"])
    assert r.returncode == 2 and "not a folder" in r.stderr and f.read_text() == "x"


def test_overwrite_replaces_an_earlier_synthetic_dataset(tmp_path):
    out = generate(tmp_path / "raw", seed=0, workers=1, progress=False, **SMALL)
    before = json.loads((out / "synth.json").read_text())
    with pytest.raises(Exception, match="not empty"):
        generate(out, seed=1, workers=1, progress=False, **SMALL)
    generate(out, seed=1, overwrite=True, workers=1, progress=False, **SMALL)
    after = json.loads((out / "synth.json").read_text())
    assert before["seed"] == 0 and after["seed"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]


def test_interrupted_run_leaves_no_dataset(tmp_path, monkeypatch):
    """A run killed while writing (here: Ctrl-C raised inside the table writer) leaves
    neither the dataset folder nor its temporary folder behind."""
    import modest_bench.synth.pipeline as G

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(G, "build_tables", interrupted)
    with pytest.raises(KeyboardInterrupt):
        G.generate(tmp_path / "raw", workers=1, progress=False, **SMALL)
    assert list(tmp_path.iterdir()) == []


def test_worker_caches_never_leak_between_datasets(tmp_path):
    """Two datasets with the same seed but other traffic built in one process: the second
    one's scans must be those a fresh process casts (worker caches key on content)."""
    generate(tmp_path / "first", seed=5, workers=1, progress=False, **SMALL)
    inline = generate(tmp_path / "second", seed=5, workers=1, progress=False, parked_fraction=0.9, **SMALL)
    import subprocess
    import sys

    # a new interpreter (forked workers would inherit this process's caches)
    code = (f"from modest_bench.synth import generate; generate({str(tmp_path / 'fresh')!r}, seed=5, workers=1, "
            f"progress=False, parked_fraction=0.9, **{SMALL!r})")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
    assert _digest(inline) == _digest(tmp_path / "fresh")


def test_configurable_mounting_is_written_and_consistent(tmp_path):
    """A LiDAR mounted 2.5 m up and turned 90 deg: the calibration says so, the ground
    lies 2.5 m below the sensor, and the SDK still counts num_lidar_pts in the boxes."""
    import numpy as np
    from lyft_dataset_sdk.lyftdataset import LyftDataset
    from lyft_dataset_sdk.utils.data_classes import LidarPointCloud
    from lyft_dataset_sdk.utils.geometry_utils import points_in_box
    from pyquaternion import Quaternion

    small = dict(SMALL, beams=32)
    out = generate(tmp_path / "raw", seed=2, workers=1, progress=False, mount_height=2.5, mount_yaw_deg=90.0,
                   **small)
    meta = json.loads((out / "synth.json").read_text())
    db = LyftDataset(data_path=out, json_path=out / meta["tables"], verbose=False)
    cs = next(c for c in db.calibrated_sensor if c["camera_intrinsic"] == [])
    assert cs["translation"][2] == 2.5
    assert abs(Quaternion(cs["rotation"]).yaw_pitch_roll[0] - np.pi / 2) < 1e-9
    n = 0
    for sample in db.sample[::4]:
        path, boxes, _ = db.get_sample_data(sample["data"]["LIDAR_TOP"])
        pts = LidarPointCloud.from_file(Path(path)).points[:3]
        r = np.hypot(pts[0], pts[1])
        assert -2.65 < np.median(pts[2, (r > 5) & (r < 9)]) < -2.35
        for b in boxes:
            assert abs(int(points_in_box(b, pts).sum()) - db.get("sample_annotation", b.token)["num_lidar_pts"]) <= 1
            n += 1
    assert n > 20
