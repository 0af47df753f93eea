"""``generate``: plan the drives, cast every scan, write a raw Lyft or nuScenes dataset."""

from __future__ import annotations

import json
from pathlib import Path

from .. import __version__
from ..errors import ConfigError
from ..executors import map_frames
from ..io_utils import atomic_dir, owned
from . import lyft, nuscenes
from .camera import front_image_png, map_png
from .presets import DISTRICTS, FORMATS, make_config
from .scenario import frame_jobs, plan, render_frame
from .tables import build_tables

SPECS = {"lyft": lyft.SPEC, "nuscenes": nuscenes.SPEC}
MARKER = "synth.json"
#: synth.json's "kind": the ownership proof ``--overwrite`` checks (io_utils.owned)
MARKER_KIND = "modest-bench synth"


def generate(out, preset: str = "tiny", fmt: str = "lyft", seed: int = 0, overwrite: bool = False, *,
             workers: int | None = None, executor: str = "local", ray_address: str | None = None,
             progress: bool = True, **overrides) -> Path:
    """Write a synthetic multi-traversal raw dataset that the official SDK loads.

    Parameters
    ----------
    out : path of the dataset folder to create (must be absent or empty, unless
        ``overwrite`` and it holds an earlier synthetic dataset)
    preset : "tiny" (tests, seconds), "demo" (the main job, < 1 min), "bench" (thousands
        of keyframes)
    fmt : "lyft" or "nuscenes"
    seed : int; the same seed gives byte-identical tables and point files
    overwrite : replace an existing synthetic dataset at ``out``
    workers, executor, ray_address : where the scans are cast (executors.map_frames)
    progress : show a progress bar
    **overrides : fields of :class:`~modest_bench.synth.presets.SynthConfig`
        (e.g. ``beams=64``, ``duration_s=12``, ``sweep_hz=20``)

    Returns
    -------
    Path of the written dataset. ``out/synth.json`` records the preset, seed, format,
    tables folder (Lyft ``v1.01-train``, nuScenes version ``v1.0-trainval``), counts and
    the full configuration; it is written last, and the folder appears under its name
    only when complete.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"The 'fmt' parameter of generate must be one of {FORMATS}. Got {fmt!r} instead.")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"The 'seed' parameter of generate must be an int >= 0. Got {seed!r} instead.")
    cfg = make_config(preset, **overrides)
    out = Path(out)
    replace = _check_out(out, overwrite)
    spec = SPECS[fmt]
    p = plan(cfg, fmt, seed)
    with atomic_dir(out, overwrite=replace, kind=MARKER_KIND, marker=MARKER, legacy=_legacy_marker) as tmp:
        jobs, index, owner = [], [], []
        for seq in p.sequences:
            log_name = spec.log_name(seq, seq.scans[0].timestamp)
            js, ix = frame_jobs(p, seq, tmp, lambda s, sc, _l=log_name: spec.lidar_file(_l, sc.timestamp, sc.keyframe))
            jobs += js
            index.append(ix)
            owner += [seq.index] * len(js)
        results = map_frames(render_frame, jobs, workers=workers, executor=executor, ray_address=ray_address,
                             desc=f"synth {fmt} scans", progress=progress)
        per_seq = [[] for _ in p.sequences]
        for k, r in zip(owner, results):
            per_seq[k].append(r)
        tables, stats = build_tables(p, spec, list(zip(index, per_seq)))
        image = front_image_png(fmt)
        for rec in tables["sample_data"]:
            if rec["fileformat"] == spec.camera_fileformat:
                path = tmp / rec["filename"]
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(image)
        map_path = tmp / tables["map"][0]["filename"]
        map_path.parent.mkdir(parents=True, exist_ok=True)
        map_path.write_bytes(map_png())
        tdir = tmp / spec.tables_dir
        tdir.mkdir()
        for name in sorted(tables):
            (tdir / f"{name}.json").write_text(json.dumps(tables[name]) + "\n")
        lidar = cfg.lidar(fmt)
        meta = {"kind": MARKER_KIND, "generator": f"modest-bench {__version__} synth", "preset": preset, "seed": seed, "format": fmt,
                "tables": spec.tables_dir, "version": spec.tables_dir if fmt == "nuscenes" else "v1.01",
                "districts": [{"index": i, "centre_xy": list(c)} for i, c in enumerate(DISTRICTS[fmt])],
                "split_rule": ({"axis": "y", "cutoff": 1700.0} if fmt == "lyft" else {"axis": "x", "cutoff": 1500.0}),
                "lidar": {"beams": lidar.beams, "elevation_deg": list(lidar.elevation_deg),
                          "azimuth_res_deg": lidar.azimuth_res_deg, "rays_per_scan": lidar.rays_per_scan,
                          "mount": cfg.lidar_mount(fmt), "range_noise": lidar.range_noise,
                          "max_range": lidar.max_range},
                "counts": stats, "config": cfg.to_dict()}
        (tmp / MARKER).write_text(json.dumps(meta, indent=2) + "\n")
    return out


def _check_out(out: Path, overwrite: bool) -> bool:
    """Refuse to clobber: returns whether an existing folder may be replaced."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder")
    if not out.exists():
        return False
    if not any(out.iterdir()):
        return True
    if not overwrite:
        raise ConfigError(f"{out}: folder is not empty (use --overwrite to replace a synthetic dataset)")
    if not owned(out, MARKER_KIND, MARKER, _legacy_marker):
        raise ConfigError(f"{out}: not a modest-bench synthetic dataset (no {MARKER} of kind "
                          f"{MARKER_KIND!r}); refusing to overwrite it")
    return True


def _legacy_marker(obj: dict) -> bool:
    # synth.json before it had a kind: the generator signature and the full config
    gen = obj.get("generator")
    return isinstance(gen, str) and gen.startswith("modest-bench ") and gen.endswith(" synth") and "config" in obj
