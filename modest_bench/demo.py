"""The main job: synth -> convert -> pp-score -> seeds -> self-training (MODEST and the
MODEST-PP baseline) -> supervised upper bound -> evaluation -> report.

Every stage writes into its own folder under ``out`` and is resumable on its own terms
(the synthetic world is renamed into place only when complete; the converter, the PP
score, the seeds and the self-training rounds skip finished work whose manifest matches),
so rerunning after a kill continues where it stopped.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .io_utils import write_json, write_text


@dataclass
class DemoConfig:
    preset: str = "demo"
    fmt: str = "lyft"
    rounds: int = 3
    seed: int = 0
    workers: int | None = None
    executor: str = "local"
    ray_address: str | None = None
    detector: str = "bev"
    detector_options: dict = field(default_factory=dict)
    scenes: int = 3  # BEV pictures in the report


def _stage(log, name):
    log(f"== {name}")
    return time.perf_counter()


def seed_frames(seeds_dir) -> list[str]:
    """The frames a seed folder holds labels for (its manifest's ``frames``)."""
    manifest = json.loads((Path(seeds_dir) / "manifest.json").read_text())
    return sorted(manifest["frames"])


def gt_labels_for(data, frames, out) -> Path:
    """Copy the GT ``label_2`` of ``frames`` into ``out`` (atomically, once): the
    supervised row trains on the very frames the seeds cover."""
    out = Path(out)
    src = Path(data) / "training" / "label_2"
    done = out / "frames.json"
    if done.is_file():
        if json.loads(done.read_text()) == list(frames):
            return out
        shutil.rmtree(out)
    for fid in frames:
        write_text(out / f"{fid}.txt", (src / f"{fid}.txt").read_text())
    write_json(done, list(frames))
    return out


def run_demo(out, config: DemoConfig | None = None, log: Callable[[str], None] = lambda s: None) -> Path:
    """Run the whole pipeline into ``out``; returns the path of ``report.md``."""
    from .converters.lyft import convert_lyft
    from .converters.nuscenes import convert_nuscenes
    from .reference.pp_score import compute_pp_scores
    from .reference.seeds import generate_seeds
    from .selftrain import selftrain
    from .synth import generate

    cfg = config or DemoConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = dict(workers=cfg.workers, executor=cfg.executor)
    timings = {}

    t = _stage(log, f"synth: {cfg.preset} world, {cfg.fmt} format")
    raw = out / "raw"
    if not (raw / "synth.json").is_file():
        generate(raw, preset=cfg.preset, fmt=cfg.fmt, seed=cfg.seed, overwrite=raw.exists())
    timings["synth"] = time.perf_counter() - t

    t = _stage(log, "convert: geographic split, KITTI export, traversal index")
    data = out / "data"
    if cfg.fmt == "lyft":
        convert_lyft(raw, data, **run)
    else:
        convert_nuscenes(raw, data, **run)
    timings["convert"] = time.perf_counter() - t

    t = _stage(log, "pp-score: persistence of every train point")
    compute_pp_scores(data, split="train", ray_address=cfg.ray_address, **run)
    timings["pp-score"] = time.perf_counter() - t

    t = _stage(log, "seeds: MODEST and MODEST-PP")
    seeds = {"modest": generate_seeds(data, out / "seeds" / "modest", variant="modest", split="train", **run)}
    # Seeds exist only for frames with >= 2 traversals; the baseline and the supervised
    # upper bound get exactly those frames too, so every row learns from the same scans.
    frames = seed_frames(seeds["modest"])
    seeds["modest-pp"] = generate_seeds(data, out / "seeds" / "modest-pp", variant="modest-pp", split="train",
                                        frames=frames, **run)
    seeds["gt"] = gt_labels_for(data, frames, out / "seeds" / "gt")
    timings["seeds"] = time.perf_counter() - t

    common = dict(detector=cfg.detector, seed=cfg.seed, detector_options=cfg.detector_options or None, **run)
    work = out / "work"
    t = _stage(log, f"self-training: MODEST, R0 + {cfg.rounds} rounds")
    selftrain(data, work / "modest", seeds=seeds["modest"], rounds=cfg.rounds, **common)
    timings["selftrain MODEST"] = time.perf_counter() - t
    t = _stage(log, "training: MODEST-PP (R0)")
    selftrain(data, work / "modest-pp", seeds=seeds["modest-pp"], rounds=0, pp_filter=False, **common)
    timings["train MODEST-PP"] = time.perf_counter() - t
    t = _stage(log, "training: supervised upper bound (GT of the same frames)")
    selftrain(data, work / "supervised", seeds=seeds["gt"], rounds=0, pp_filter=False, **common)
    timings["train supervised"] = time.perf_counter() - t

    t = _stage(log, "report")
    from .report import write_report

    report = write_report(out, data, seeds, work, rounds=cfg.rounds, scenes=cfg.scenes, timings=timings)
    timings["report"] = time.perf_counter() - t
    write_json(out / "timings.json", timings)
    log(f"report: {report}")
    return report
