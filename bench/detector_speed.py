"""Speed of the built-in ``bev`` detector on CPU: training and inference frames/s.

Usage::

    python bench/detector_speed.py --data DATA [--frames 40] [--epochs 2] [--threads 2] [-o KEY=VALUE ...]

Trains on the first ``--frames`` train frames of DATA (its ``label_2``) for ``--epochs``
epochs and predicts on as many test frames, with ``--threads`` torch threads and, side by
side, with 1 thread (the baseline); prints a Markdown table with the ratio. Each figure
is the whole call (loading, rasterising, network, decoding, writing), so it is what a
self-training round costs per frame (the second stage's fit and refinement included).
``-o`` passes detector options (e.g. ``-o cell=0.25`` to price a finer grid).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

from modest_bench.cli.train import parse_detector_options
from modest_bench.dataset import Dataset
from modest_bench.detectors.base import get_detector
from modest_bench.io_utils import write_text


def _subset(data: Path, frames: int, tmp: Path) -> Path:
    """A DATA view restricted to the first ``frames`` frames of each split (symlinks)."""
    ds = Dataset(data)
    out = tmp / "data"
    out.mkdir()
    for name in ("meta.json", "frames.jsonl", "training"):
        (out / name).symlink_to((ds.root / name).resolve())
    for split in ("train", "test"):
        write_text(out / "ImageSets" / f"{split}.txt", "".join(f + "\n" for f in ds.split(split)[:frames]))
    return out


def measure(data: Path, threads: int, epochs: int, tmp: Path, options: dict | None = None) -> dict:
    ds = Dataset(data)
    n_train, n_test = len(ds.split("train")), len(ds.split("test"))
    det = get_detector("bev", threads=threads, epochs=epochs, progress=False, **(options or {}))
    t = time.perf_counter()
    ckpt = det.train(data, "train", data / "training" / "label_2", tmp / f"m{threads}", seed=0)
    train_s = time.perf_counter() - t
    t = time.perf_counter()
    det.predict(data, "test", ckpt, tmp / f"p{threads}")
    pred_s = time.perf_counter() - t
    return {"threads": threads, "train_fps": n_train * epochs / train_s, "predict_fps": n_test / pred_s,
            "train_s": train_s, "predict_s": pred_s}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2, help="Runs of each setting; the fastest counts.")
    ap.add_argument("-o", "--option", action="append", default=[], metavar="KEY=VALUE")
    a = ap.parse_args(argv)
    options = parse_detector_options(a.option)
    tmp = Path(tempfile.mkdtemp(prefix="bev_speed_"))
    try:
        data = _subset(a.data, a.frames, tmp)
        warm = tmp / "warm"  # one short run first: torch's kernel selection and the file cache
        warm.mkdir()
        measure(_subset(a.data, 4, warm), a.threads, 1, warm, options)
        runs = {1: [], a.threads: []}
        for _ in range(a.repeat):  # interleaved, so a change in machine load hits both alike
            for t in runs:
                runs[t].append(measure(data, t, a.epochs, tmp, options))
        rows = [{"threads": t, "train_fps": max(r["train_fps"] for r in rs),
                 "predict_fps": max(r["predict_fps"] for r in rs)} for t, rs in runs.items()]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = rows[0]
    print(f"bev detector, options {options or 'default'}, {a.frames} frames, {a.epochs} epochs")
    print("| threads | train frames/s | predict frames/s | train x | predict x |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['threads']} | {r['train_fps']:.2f} | {r['predict_fps']:.2f} | "
              f"{r['train_fps'] / base['train_fps']:.2f} | {r['predict_fps'] / base['predict_fps']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
