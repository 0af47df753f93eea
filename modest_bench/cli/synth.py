"""``modest-bench synth``: write a synthetic multi-traversal raw dataset (Lyft or nuScenes)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from .options import executor_options


@click.command("synth")
@click.option("--preset", default="tiny", show_default=True, metavar="tiny|demo|bench",
              help="tiny (tests, seconds), demo (the main job, < 1 min), bench (thousands of keyframes).")
@click.option("--format", "fmt", default="lyft", show_default=True, metavar="lyft|nuscenes",
              help="Raw format to write.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Dataset folder to create (RAW).")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed (same seed, same bytes).")
@click.option("--overwrite", is_flag=True, help="Replace an earlier synthetic dataset at OUT.")
@click.option("--beams", type=int, default=None, help="LiDAR beams (default: the format's real sensor, 40 / 32).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@executor_options
def synth(preset, fmt, out, seed, overwrite, beams, quiet, workers, executor, ray_address):
    """Write a synthetic city driven repeatedly, as a raw Lyft Level 5 or nuScenes dataset
    that the official SDKs load (LiDAR cast with Embree, GT boxes, front camera)."""
    from ..synth import generate

    t0 = time.perf_counter()
    path = generate(out, preset=preset, fmt=fmt, seed=seed, overwrite=overwrite, workers=workers,
                    executor=executor, ray_address=ray_address, progress=not quiet, beams=beams)
    meta = json.loads((path / "synth.json").read_text())
    c = meta["counts"]
    click.echo(f"wrote {path} ({fmt}, preset {preset}, seed {seed}): {c['sequences']} sequences, "
               f"{c['samples']} keyframes, {c['sweeps']} sweeps, {c['annotations']} annotations "
               f"in {time.perf_counter() - t0:.1f} s; tables in {path / meta['tables']}")
