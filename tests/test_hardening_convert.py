"""Issue 16, the converter side, as a user hits it: `modest-bench convert` on hostile or
careless raw tables, `--overwrite` on folders it did not write, umask, a full disk, a raw
file changed in place, nuScenes input. Each test failed before its fix."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli

TABLES = "v1.01-train"


def raw_view(raw: Path, dst: Path, tables: str = TABLES) -> Path:
    """RAW seen through symlinks (the user's own links inside RAW are allowed), with a
    private copy of the table folder to edit."""
    dst.mkdir()
    for entry in raw.iterdir():
        if entry.name == tables:
            shutil.copytree(entry, dst / tables)
        else:
            (dst / entry.name).symlink_to(entry.resolve())
    return dst


def edit_table(raw: Path, name: str, fn, tables: str = TABLES) -> None:
    path = raw / tables / f"{name}.json"
    rows = json.loads(path.read_text())
    fn(rows)
    path.write_text(json.dumps(rows))


def first(rows, **match):
    return next(r for r in rows if all(r.get(k) == v for k, v in match.items()))


def convert(raw, out, capsys, *extra, fmt="lyft"):
    return run_cli(["convert", fmt, "--raw", raw, "--out", out, "--workers", "1", "--quiet", *extra], capsys)


def one_error_line(res, *needles):
    lines = [ln for ln in res.err.splitlines() if ln.strip()]
    assert "Traceback" not in res.err, res.err[-2000:]
    errors = [ln for ln in lines if ln.startswith("Error:")]
    assert len(errors) == 1, res.err[-2000:]
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


# ----------------------------------------------------------------------------- row 1
def test_overwrite_never_deletes_a_folder_it_did_not_write(tiny_lyft_raw, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "meta.json").write_text("{}\n")  # any tool's meta.json
    (out / "thesis.tex").write_text("years of work\n")
    res = convert(tiny_lyft_raw, out, capsys, "--overwrite")
    assert res.code == 2
    one_error_line(res, str(out), "refusing to delete")
    assert (out / "thesis.tex").read_text() == "years of work\n"
    assert sorted(p.name for p in out.iterdir()) == ["meta.json", "thesis.tex"]


# ----------------------------------------------------------------------------- rows 2, 4, 7
def test_a_table_file_name_outside_raw_is_refused(tiny_lyft_raw, tmp_path, capsys):
    raw = raw_view(tiny_lyft_raw, tmp_path / "raw")
    edit_table(raw, "sample_data", lambda rows: first(rows, fileformat="bin").update(
        filename="../../../../../../etc/passwd"))
    res = convert(raw, tmp_path / "data", capsys)
    assert res.code == 2
    one_error_line(res, "etc/passwd", "outside RAW")
    assert not (tmp_path / "data").exists()


def test_a_camera_file_that_is_not_an_image_is_refused(tiny_lyft_raw, tmp_path, capsys):
    raw = raw_view(tiny_lyft_raw, tmp_path / "raw")
    (raw / "fake").mkdir()
    (raw / "fake" / "cam.png").write_text("not a png at all\n")
    (raw / "fake" / "cam.jpeg").write_bytes(os.urandom(300))
    for name in ("fake/cam.png", "fake/cam.jpeg"):
        def bad(rows, name=name):
            for r in rows:
                if r["fileformat"] != "bin":
                    r["filename"] = name  # every camera record: whichever frame comes first fails
        edit_table(raw, "sample_data", bad)
        res = convert(raw, tmp_path / f"data_{Path(name).suffix[1:]}", capsys)
        assert res.code == 2, res.err[-1500:]
        one_error_line(res, name.split("/")[-1], "not a readable image")


def test_a_table_record_with_a_missing_or_wrong_field_is_one_line(tiny_lyft_raw, tmp_path, capsys):
    raw = raw_view(tiny_lyft_raw, tmp_path / "raw")
    edit_table(raw, "calibrated_sensor", lambda rows: rows[0].update(translation="oops"))
    res = convert(raw, tmp_path / "data", capsys)
    assert res.code == 2
    one_error_line(res, "wrong type")


def test_nan_intensity_never_reaches_data(tiny_lyft_raw, tmp_path, capsys):
    raw = raw_view(tiny_lyft_raw, tmp_path / "raw")
    (raw / "bad").mkdir()
    rows = json.loads((raw / TABLES / "sample_data.json").read_text())
    for r in rows:
        if r["fileformat"] == "bin":
            pts = np.fromfile(tiny_lyft_raw / r["filename"], np.float32).reshape(-1, 5)
            pts[7, 3] = np.nan
            name = f"bad/{Path(r['filename']).name}"
            pts.tofile(raw / name)
            r["filename"] = name
    (raw / TABLES / "sample_data.json").write_text(json.dumps(rows))
    res = convert(raw, tmp_path / "data", capsys)
    assert res.code == 2
    one_error_line(res, "point 7", "non-finite intensity")


# ----------------------------------------------------------------------------- nuScenes
def test_nuscenes_file_names_follow_the_same_path_rule(tiny_nuscenes_raw, tmp_path, capsys):
    version = "v1.0-trainval"
    raw = raw_view(tiny_nuscenes_raw, tmp_path / "raw", tables=version)
    edit_table(raw, "sample_data", lambda rows: first(rows, fileformat="pcd").update(
        filename="/etc/hostname"), tables=version)
    res = convert(raw, tmp_path / "data", capsys, "--no-sweeps", fmt="nuscenes")
    assert res.code == 2, res.err[-1500:]
    one_error_line(res, "/etc/hostname", "outside RAW")


# ----------------------------------------------------------------------------- row 5
def modes(root: Path) -> dict:
    return {str(p.relative_to(root)): stat.S_IMODE(p.stat().st_mode)
            for p in [root, *root.rglob("*")] if not p.is_symlink()}


def test_outputs_honour_the_umask(tiny_lyft_raw, tmp_path, capsys):
    old = os.umask(0o022)
    try:
        assert convert(tiny_lyft_raw, tmp_path / "data", capsys).code == 0
        got = modes(tmp_path / "data")
    finally:
        os.umask(old)
    dirs = {k: m for k, m in got.items() if (tmp_path / "data" / k).is_dir()}
    files = {k: m for k, m in got.items() if k not in dirs}
    assert set(dirs.values()) == {0o755}, {k: oct(m) for k, m in dirs.items() if m != 0o755}
    assert set(files.values()) == {0o644}, sorted((k, oct(m)) for k, m in files.items() if m != 0o644)[:5]


# ----------------------------------------------------------------------------- row 10
def test_a_raw_scan_changed_in_place_is_reconverted(tiny_lyft_raw, tmp_path, capsys):
    raw = raw_view(tiny_lyft_raw, tmp_path / "raw")
    (raw / "lidar").unlink()
    shutil.copytree(tiny_lyft_raw / "lidar", raw / "lidar")
    data = tmp_path / "data"
    assert convert(raw, data, capsys).code == 0
    frames = {r["tokens"]["lidar"]: r["id"] for r in map(json.loads, (data / "frames.jsonl").read_text().splitlines())}
    rec = first(json.loads((raw / TABLES / "sample_data.json").read_text()), fileformat="bin")
    fid = frames[rec["token"]]
    src = raw / rec["filename"]
    pts = np.fromfile(src, np.float32).reshape(-1, 5)
    pts[:, 0] += 1.0  # same size, new content: a re-exported log
    with open(src, "r+b") as f:
        f.write(pts.tobytes())
    before = {p.name: p.read_bytes() for p in (data / "training" / "velodyne").iterdir()}
    assert convert(raw, data, capsys).code == 0
    after = {p.name: p.read_bytes() for p in (data / "training" / "velodyne").iterdir()}
    assert [k for k in before if before[k] != after[k]] == [f"{fid}.bin"]
    new = np.frombuffer(after[f"{fid}.bin"], np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    old = np.frombuffer(before[f"{fid}.bin"], np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    # the sensor's x axis moved every point by one metre: the new scan, not the old one
    assert np.allclose(np.linalg.norm(new - old, axis=1), 1.0, atol=1e-4)
    last = json.loads((data / ".convert_last_run.json").read_text())
    assert last["resumed_frames"] == last["frames"] - 1


# ----------------------------------------------------------------------------- a full disk
@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    try:
        rc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)],
                            capture_output=True).returncode
    except FileNotFoundError:
        rc = 1
    if rc != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_disk_that_fills_up_mid_run_is_one_line_and_resumable(tiny_lyft_raw, small_disk, capsys):
    data = small_disk / "data"
    res = convert(tiny_lyft_raw, data, capsys)
    assert res.code == 1
    one_error_line(res, "no space left on device")
    assert not (data / "meta.json").exists()  # nothing that looks finished
    leftovers = [p for p in data.rglob(".*.tmp*")]
    assert leftovers == [], leftovers[:3]


# ----------------------------------------------------------------------------- row 13
def test_label_angles_do_not_depend_on_where_numpy_puts_its_output():
    """The cause of a rerun's other last digits: numpy's SIMD arctan2 is skipped when the
    output buffer sits right after an input's, and the two paths differ in the last bit.
    The converter's angles go through libm, value by value, whatever the layout."""
    import math

    from modest_bench.converters.kitti_writer import world_boxes_to_lidar
    from modest_bench.kitti import Labels, arctan2

    rng = np.random.default_rng(0)
    n = 64
    y, x = rng.normal(size=n) * 20, rng.normal(size=n) * 20
    libm = np.array([math.atan2(a, b) for a, b in zip(y, x)])
    big = np.empty(3 * n)
    big[:n], big[n:2 * n] = y, x
    adjacent = np.arctan2(big[:n], big[n:2 * n], out=big[2 * n:]).copy()
    apart = np.arctan2(y.copy(), x.copy(), out=np.empty(n + 8)[4:4 + n]).copy()
    if np.array_equal(adjacent, apart):
        pytest.skip("this NumPy/CPU has one arctan2 path; the hazard cannot show here")
    assert np.array_equal(arctan2(big[:n], big[n:2 * n]), libm)
    assert np.array_equal(arctan2(y, x), libm)

    loc = np.column_stack([y, np.zeros(n), np.abs(x) + 1])
    lab = Labels.from_boxes(loc, np.ones((n, 3)), np.zeros(n))
    assert np.array_equal(lab.alpha, -np.array([math.atan2(a, b) for a, b in loc[:, [0, 2]]]))
    yaw = rng.uniform(-np.pi, np.pi, n)
    quat = np.column_stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)])
    boxes = world_boxes_to_lidar(rng.normal(size=(n, 3)), np.ones((n, 3)), quat, np.eye(4))
    from modest_bench.converters.kitti_writer import quaternion_matrix

    heading = [quaternion_matrix(q)[:2, 0] for q in quat]
    want = np.array([math.atan2(math.sin(math.atan2(s, c)), math.cos(math.atan2(s, c))) for c, s in heading])
    assert np.array_equal(boxes[:, 6], want)


BOOKKEEPING = {".convert_last_run.json", ".convert_sources.json"}


def tree_bytes(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in BOOKKEEPING}


def test_identical_conversions_write_identical_bytes(tiny_lyft_raw, tmp_path, capsys):
    """Two processes, two worker counts, one answer. Both conversions are this test's own:
    the session dataset gains PP scores and more from other tests."""
    runs = {}
    for workers in ("1", "2"):
        out = tmp_path / f"data{workers}"
        res = run_cli(["convert", "lyft", "--raw", tiny_lyft_raw, "--out", out, "--workers", workers, "--quiet"],
                      capsys)
        assert res.code == 0, res.err[-1500:]
        runs[workers] = tree_bytes(out)
    a, b = runs["1"], runs["2"]
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []
