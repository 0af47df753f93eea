"""Self-training (MODEST, Sec. 3.3): R0 trains a detector on the seed labels; each
following round takes the previous round's predictions on the train split, keeps the
boxes that pass the PP-percentile filter (+ empty-box removal + NMS), and retrains on
them (from scratch, as in the paper, unless ``warm_start``). Every round predicts on the
test split and is evaluated.

Workspace (DESIGN.md)::

    WORK/round_XX/labels/       training labels of the round (R0: a copy of the seeds)
    WORK/round_XX/model/        checkpoint(s)
    WORK/round_XX/pred_train/   predictions on train (-> next round's labels)
    WORK/round_XX/pred_test/    predictions on test
    WORK/round_XX/eval.json     the evaluator's result on pred_test
    WORK/round_XX/DONE          written last: hashes of the round's inputs and outputs
    WORK/summary.md, WORK/ap_vs_round.png

The detectors and the filter read ``WORK/data``: DATA through symlinks, with the train split
restricted to the frames that have R0 labels.

Resuming: a round whose ``DONE`` matches its inputs (labels, data meta and splits, detector
config, seed, warm start and filter settings) is skipped; the first round that does not
match is recomputed, and so is every round after it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

from tqdm.auto import tqdm

from .dataset import Dataset
from .errors import ConfigError, ContractError, ModestBenchError, WorkError
from .io_utils import atomic_dir, write_json, write_text

DONE_VERSION = 1


# ----------------------------------------------------------------------------- hashing
def _sha(*parts: bytes) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(len(p).to_bytes(8, "little"))
        h.update(p)
    return h.hexdigest()


def hash_label_dir(path, frames) -> str:
    """sha256 over the label files of ``frames`` (name and bytes, in frame order)."""
    path = Path(path)
    parts = []
    for f in frames:
        p = path / f"{f}.txt"
        parts += [f.encode(), p.read_bytes()]
    return _sha(*parts)


def hash_data(ds: Dataset, pp: bool) -> str:
    """What of DATA a round depends on: meta, the splits, and (with the PP filter) the PP
    manifest."""
    parts = [(ds.root / "meta.json").read_bytes()]
    for split in ("train", "test"):
        parts.append((ds.root / "ImageSets" / f"{split}.txt").read_bytes())
    manifest = ds.root / "pp_score" / "manifest.json"
    if pp and manifest.is_file():
        parts.append(manifest.read_bytes())
    return _sha(*parts)


def _hash_json(obj) -> str:
    return _sha(json.dumps(obj, sort_keys=True, default=str).encode())


def _hash_file_or_dir(path) -> str:
    path = Path(path)
    if path.is_file():
        return _sha(path.read_bytes())
    parts = []
    for p in sorted(path.rglob("*")):
        if p.is_file():
            parts += [str(p.relative_to(path)).encode(), p.read_bytes()]
    return _sha(*parts)


# ----------------------------------------------------------------------------- helpers
@contextmanager
def _step(r: int, step: str):
    """Prefix any expected failure with the round and step, keeping its class (exit code)."""
    try:
        yield
    except ModestBenchError as e:
        e.args = (f"round {r:02d} ({step}): {e}",)
        raise


def _copy_labels(src: Path, dst: Path, frames) -> None:
    if not src.is_dir():
        raise ContractError("label folder is missing", src)
    with atomic_dir(dst, overwrite=True) as tmp:
        for f in frames:
            p = src / f"{f}.txt"
            if not p.is_file():
                raise ContractError(f"frame {f}: label file is missing", p)
            shutil.copyfile(p, tmp / f"{f}.txt")


def _read_done(path: Path) -> dict | None:
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return d if isinstance(d, dict) and d.get("version") == DONE_VERSION else None


def _data_view(ds: Dataset, view: Path, train_frames, test_frames) -> Path:
    """``WORK/data``: DATA seen through symlinks, with ``ImageSets/train.txt`` holding only the
    frames that have R0 labels (DATA itself is never modified)."""
    view.mkdir(parents=True, exist_ok=True)
    for entry in ds.root.iterdir():
        if entry.name == "ImageSets":
            continue
        link = view / entry.name
        target = entry.resolve()
        if link.is_symlink() and Path(os.readlink(link)) == target:
            continue
        if link.is_symlink() or link.is_file():
            link.unlink()
        elif link.exists():
            shutil.rmtree(link)
        link.symlink_to(target, target_is_directory=entry.is_dir())
    for split, frames in (("train", train_frames), ("test", test_frames), ("val", test_frames)):
        text = "".join(f + "\n" for f in frames)
        p = view / "ImageSets" / f"{split}.txt"
        if not p.is_file() or p.read_text() != text:
            write_text(p, text)
    return view


def _default_protocol(ds: Dataset) -> str:
    return ds.protocol


# ----------------------------------------------------------------------------- main loop
def selftrain(data, work, *, seeds=None, detector="bev", rounds: int = 10, supervised: bool = False,
              pp_filter: bool = True, warm_start: bool = False, seed: int = 0, detector_options: dict | None = None,
              workers: int | None = None, executor: str = "local", ray_address: str | None = None,
              protocol=None, filter_options: dict | None = None, progress: bool = True) -> dict:
    """Run (or resume) R0..R``rounds`` of self-training in ``work``.

    Parameters
    ----------
    data : path
        Converted dataset (with ``pp_score/`` for the PP filter when ``rounds > 0``).
    work : path
        The workspace; reused rounds are those whose ``DONE`` matches.
    seeds : path, optional
        R0's training labels, ``ID.txt`` per train frame. Train frames without a file (the
        seed generator skips frames without traversals) are left out of every round: the
        detectors see ``WORK/data``, a symlinked view of DATA whose train split lists only
        the seeded frames. Required unless ``supervised``.
    detector : str or detector object
        A registered name (``bev``, ``openpcdet``, ``command``, plug-ins) or an instance.
    rounds : int
        Self-training rounds after R0 (0 = R0 only).
    supervised : bool
        Train R0 on the ground truth ``label_2`` instead of seeds (the upper bound).
    pp_filter : bool
        Apply the PP-percentile filter to pseudo-labels (False: the ablation).
    warm_start : bool
        Fine-tune each round from the previous checkpoint instead of from scratch.
    seed : int
        Detector seed (the same for every round).
    detector_options : dict, optional
        Keyword options of the detector.
    workers, executor, ray_address :
        Where the per-frame pseudo-label filtering runs.
    protocol : optional
        Evaluation protocol (default: ``modest-nuscenes`` for nuScenes data, else ``modest-lyft``).
    filter_options : dict, optional
        Extra keyword options of ``filter_pseudo_labels`` (percentile, gamma, nms_iou, min_score).
        ``min_score`` defaults to the detector's ``pseudo_label_min_score`` attribute (bev: 0.3;
        0 when absent).

    Returns
    -------
    dict
        ``{"work", "rounds": [{"round", "skipped", "seconds", "eval"}], "summary"}``.
    """
    from .detectors.base import detector_config, get_detector, supports_init_checkpoint

    if not isinstance(rounds, int) or isinstance(rounds, bool) or rounds < 0:
        raise ConfigError(f"The 'rounds' parameter of selftrain must be an int >= 0. Got {rounds!r} instead.")
    if supervised and seeds is not None:
        raise ConfigError("selftrain: give either seeds or supervised=True, not both")
    if not supervised and seeds is None:
        raise ConfigError("selftrain: seed labels are missing (pass seeds, or supervised=True to train on GT)")
    source_ds = Dataset(data)
    all_train, test_frames = source_ds.split("train"), source_ds.split("test")
    if not all_train or not test_frames:
        raise ConfigError(f"selftrain needs frames in both splits of {source_ds.root} "
                          f"(train {len(all_train)}, test {len(test_frames)})")
    work = Path(work)
    with _step(0, "labels"):
        src = source_ds.root / "training" / "label_2" if supervised else Path(seeds)
        if not src.is_dir():
            raise ContractError("seed label folder is missing", src)
        # seeds exist only where the PP score could be computed (frames with traversals);
        # self-training uses exactly those train frames, as MODEST does
        train_frames = [f for f in all_train if (src / f"{f}.txt").is_file()]
        if supervised and len(train_frames) != len(all_train):
            f = next(f for f in all_train if f not in set(train_frames))
            raise ContractError(f"frame {f}: label file is missing", src / f"{f}.txt")
        if not train_frames:
            raise ContractError(f"no label file for any of the {len(all_train)} train frames", src)
        r0_hash = hash_label_dir(src, train_frames)
    work.mkdir(parents=True, exist_ok=True)
    ds = Dataset(_data_view(source_ds, work / "data", train_frames, test_frames))
    det = detector if hasattr(detector, "train") else get_detector(detector, **(detector_options or {}))
    if warm_start and not supports_init_checkpoint(det):
        raise ConfigError(f"detector {getattr(det, 'name', det)!r} cannot warm-start (its train() takes no "
                          "init_checkpoint)")
    det_hash = _hash_json(detector_config(det))
    data_hash = hash_data(ds, pp_filter and rounds > 0)
    protocol = protocol or _default_protocol(ds)
    # a detector's scores need not be calibrated like PointRCNN's: it may name the score
    # below which its predictions are too unreliable to become pseudo-labels
    filter_options = {"min_score": float(getattr(det, "pseudo_label_min_score", 0.0)), **(filter_options or {})}
    write_json(work / "selftrain.json", {"data": str(source_ds.root.resolve()),
                                         "seeds": None if seeds is None else str(seeds),
                                         "train_frames": len(train_frames), "train_frames_in_data": len(all_train),
                                         "supervised": supervised, "rounds": rounds, "pp_filter": pp_filter,
                                         "warm_start": warm_start, "seed": seed, "detector": detector_config(det),
                                         "filter_options": filter_options, "protocol": str(protocol)})

    results, prev, invalid = [], None, False
    bar = tqdm(range(rounds + 1), desc="selftrain", unit="round", disable=not progress, leave=False)
    for r in bar:
        rd = work / f"round_{r:02d}"
        # what this round is made of; labels come from seeds (R0) or the previous round
        source = ({"kind": "supervised" if supervised else "seeds", "labels": r0_hash} if r == 0 else
                  {"kind": "pseudo", "pred_train": prev["outputs"]["pred_train"], "pp_filter": pp_filter,
                   "filter_options": filter_options})
        inputs = {"source": source, "data": data_hash, "detector": det_hash, "seed": int(seed),
                  "warm_start": bool(warm_start) and r > 0,
                  "init": prev["outputs"]["model"] if warm_start and r > 0 else None,
                  "protocol": _hash_json(str(protocol))}
        done = _read_done(rd / "DONE")
        if not invalid and done is not None and done.get("inputs") == inputs and _outputs_intact(rd, done):
            prev = done
            results.append({"round": r, "skipped": True, "seconds": 0.0,
                            "eval": json.loads((rd / "eval.json").read_text())})
            continue
        invalid = True  # this round is recomputed, so every later one is too
        for later in sorted(work.glob("round_*")):
            if later.name >= rd.name and (later / "DONE").exists():
                (later / "DONE").unlink()
        t0 = time.perf_counter()
        bar.set_postfix(round=r)
        with _step(r, "labels"):
            if r == 0:
                _copy_labels(src, rd / "labels", train_frames)
            else:
                from .reference.pseudo_labels import filter_pseudo_labels

                filter_pseudo_labels(ds.root, work / f"round_{r - 1:02d}" / "pred_train", rd / "labels",
                                     split="train", use_pp=pp_filter, workers=workers, executor=executor,
                                     ray_address=ray_address, overwrite=True, progress=progress, **filter_options)
        with _step(r, "train"):
            kwargs = {}
            if warm_start and r > 0:
                kwargs["init_checkpoint"] = work / prev["checkpoint"]
            if (rd / "model").exists():
                shutil.rmtree(rd / "model")
            ckpt = det.train(ds.root, "train", rd / "labels", rd / "model", seed, **kwargs)
            if ckpt is None or not Path(ckpt).exists():
                raise WorkError(f"detector returned checkpoint {ckpt!r}, which does not exist")
        for split, frames in (("train", train_frames), ("test", test_frames)):
            with _step(r, f"predict {split}"):
                out = rd / f"pred_{split}"
                det.predict(ds.root, split, ckpt, out)
                _check_predictions(out, frames, det)
        with _step(r, "eval"):
            from .evaluation import evaluate

            result = evaluate({f"R{r}": rd / "pred_test"}, data=ds.root, split="test", protocol=protocol)
            write_json(rd / "eval.json", result)
        ckpt = Path(ckpt).resolve()
        done = {"version": DONE_VERSION, "round": r, "inputs": inputs,
                "labels": hash_label_dir(rd / "labels", train_frames),
                "checkpoint": str(ckpt.relative_to(work.resolve())) if ckpt.is_relative_to(work.resolve()) else str(ckpt),
                "outputs": {"model": _hash_file_or_dir(ckpt), "pred_train": hash_label_dir(rd / "pred_train", train_frames),
                            "pred_test": hash_label_dir(rd / "pred_test", test_frames)},
                "seconds": round(time.perf_counter() - t0, 3)}
        write_json(rd / "DONE", done)
        prev = done
        results.append({"round": r, "skipped": False, "seconds": done["seconds"], "eval": result})
        write_summary(work)
    bar.close()
    summary = write_summary(work)
    return {"work": work, "rounds": results, "summary": summary}


def _outputs_intact(rd: Path, done: dict) -> bool:
    """A DONE is trusted only while the files it vouches for are still there."""
    ckpt = Path(done.get("checkpoint", ""))
    ckpt = ckpt if ckpt.is_absolute() else rd.parent / ckpt
    return ckpt.exists() and all((rd / p).exists() for p in ("labels", "pred_train", "pred_test", "eval.json"))


def _check_predictions(out: Path, frames, det) -> None:
    from .detectors.base import validate_prediction_dir

    try:
        validate_prediction_dir(out, frames)
    except ContractError as e:
        raise WorkError(f"detector {getattr(det, 'name', type(det).__name__)!r} wrote malformed predictions: {e}") from None


# ----------------------------------------------------------------------------- summary
RANGES = ("0-30", "30-50", "50-80", "0-80")


def _round_results(work: Path) -> list[tuple[int, dict]]:
    out = []
    for d in sorted(Path(work).glob("round_*")):
        if not (d / "DONE").is_file() or not (d / "eval.json").is_file():
            continue
        res = json.loads((d / "eval.json").read_text())
        out.append((int(d.name.split("_")[1]), next(iter(res["methods"].values()))))
    return out


def summary_markdown(work) -> str:
    """The R0..RK table: AP_BEV / AP_3D (R40) at IoU 0.25 and 0.5 for each range."""
    rows = _round_results(work)
    lines = ["# Self-training summary", "", f"Workspace: `{Path(work)}`. AP R40 in percent, BEV / 3D.", ""]
    for iou in ("0.25", "0.5"):
        lines += [f"## IoU {iou}", "", "| round | " + " | ".join(f"{r} m" for r in RANGES) + " |",
                  "|---|" + "---|" * len(RANGES)]
        for r, m in rows:
            cells = [f"{m['ap_bev_r40'][iou][k]:.1f} / {m['ap_3d_r40'][iou][k]:.1f}" for k in RANGES]
            lines.append(f"| R{r} | " + " | ".join(cells) + " |")
        lines.append("")
    if rows:
        lines += ["![AP vs round](ap_vs_round.png)", ""]
    return "\n".join(lines)


def write_summary(work) -> Path:
    """Write ``WORK/summary.md`` and ``WORK/ap_vs_round.png`` from the finished rounds."""
    work = Path(work)
    rows = _round_results(work)
    if rows:
        from .plots import plot_ap_vs_round

        curves = {f"AP_BEV {k} m": [m["ap_bev_r40"]["0.25"][k] for _, m in rows] for k in RANGES}
        plot_ap_vs_round(curves, work / "ap_vs_round.png", ylabel="AP BEV @ IoU 0.25 (R40)")
    path = work / "summary.md"
    write_text(path, summary_markdown(work))
    return path
