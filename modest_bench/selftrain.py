"""Self-training (MODEST, Sec. 3.3): R0 trains a detector on the seed labels; each
following round takes the previous round's predictions on the train split, keeps the
boxes that pass the PP-percentile filter (+ empty-box removal, NMS and the camera-view
filter), and retrains on them (from scratch, as in the paper, unless ``warm_start``).
Every round predicts on the test split and is evaluated.

Each round is four steps (:func:`selftrain`): its labels come from a *label source*
(:mod:`modest_bench.rounds`: the seed folder for R0, :class:`~modest_bench.rounds.PseudoLabels`
after), then train, predict (self-training frames and test), eval.

Workspace (DESIGN.md; :class:`~modest_bench.rounds.RoundDir` owns the layout)::

    WORK/round_XX/labels/       training labels of the round (R0: a copy of the seeds)
    WORK/round_XX/model/        checkpoint(s)
    WORK/round_XX/pred_train/   predictions on the self-training frames (-> next round's labels)
    WORK/round_XX/pred_test/    predictions on test
    WORK/round_XX/eval.json     the evaluator's result on pred_test
    WORK/round_XX/DONE          written last: hashes of the round's inputs and outputs
    WORK/selftrain.json, WORK/summary.md, WORK/ap_vs_round.png

The detectors and the filter read ``WORK/data``: DATA through symlinks, with the train
split restricted to the self-training frames -- by default the frames that have R0
labels; with ``train_scenes`` the frames of that fraction of the train scenes, and R0
then trains on ``WORK/data_r0`` (train split: the frames with R0 labels).

Resuming: a round whose ``DONE`` matches its inputs (its label source's config, the
frames, data meta and splits, detector config, seed, warm start) is skipped; the first
round that does not match is recomputed, and so is every round after it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from tqdm.auto import tqdm

from .dataset import Dataset
from .errors import ConfigError, ContractError, ModestBenchError, WorkError
from .io_utils import write_json, write_text
from .rounds import FolderLabels, PseudoLabels, RoundDir, label_source_from_config
from .subsets import scene_subset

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
@dataclass
class _Context:
    """What every round step of one :func:`selftrain` run shares."""

    work: Path
    data: Path            # WORK/data: train split = the self-training frames
    r0_data: Path         # the view R0 trains on: train split = the frames with R0 labels
    train_frames: list    # self-training frames (R0 predicts on them, rounds >= 1 train on them)
    r0_frames: list       # frames with R0 labels
    test_frames: list
    det: object
    protocol: object
    workers: int | None
    executor: str
    ray_address: str | None
    progress: bool


def selftrain(data, work, *, seeds=None, detector="bev", rounds: int = 10, supervised: bool = False,
              pp_filter: bool = True, warm_start: bool = False, seed: int = 0, detector_options: dict | None = None,
              workers: int | None = None, executor: str = "local", ray_address: str | None = None,
              protocol=None, filter_options: dict | None = None, progress: bool = True,
              label_source: PseudoLabels | None = None, train_scenes: float | None = None) -> dict:
    """Run (or resume) R0..R``rounds`` of self-training in ``work``.

    Parameters
    ----------
    data : path
        Converted dataset (with ``pp_score/`` for the PP filter when ``rounds > 0``).
    work : path
        The workspace; reused rounds are those whose ``DONE`` matches.
    seeds : path, optional
        R0's training labels, ``ID.txt`` per train frame. R0 trains on the train frames
        that have a file (the seed generator skips frames without traversals). Required
        unless ``supervised``.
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
        Fields of :class:`~modest_bench.rounds.PseudoLabels` (percentile, gamma, nms_iou,
        min_score, min_score_small, min_height_small, length_prior, length_prior_rounds, quota_round,
        quota_min_score, fov, fov_rule). ``min_score`` defaults to the detector's
        ``pseudo_label_min_score`` attribute (bev: 0.4; 0 when absent), ``min_score_small``
        (footprints under 1.5 m^2) to its ``pseudo_label_min_score_small`` (bev: 0.3; None
        when absent: the same floor), ``quota_round`` (after that round, each depth band and
        footprint group keeps at least that round's count of labels) to its
        ``pseudo_label_quota_round`` (bev: 1; None when absent), ``min_height_small`` (small
        footprints lower than it are dropped) to its ``pseudo_label_min_height_small`` (bev:
        1.2; None when absent: no height prior), ``length_prior`` (far car-wide labels get the
        near ones' median length) to its ``pseudo_label_length_prior`` (bev: False; False when
        absent), ``length_prior_rounds`` (with the length prior: rounds 1 to this one get it,
        the later ones not) to None (every round), ``fov_rule`` (which boxes are in the camera
        view) to its ``pseudo_label_fov_rule`` (bev: ``centre``; ``centre`` when absent),
        ``quota_min_score`` to 0.1.
    label_source : PseudoLabels, optional
        Where rounds >= 1 take their labels from, instead of ``pp_filter`` + ``filter_options``.
    train_scenes : float in (0, 1], optional
        Self-train over this fraction of DATA's train scenes, every frame of them
        (:func:`~modest_bench.subsets.scene_subset`; 1.0: the whole train split): R0
        predicts on them and every later round trains on them, whichever frames the
        seeds cover (paper Table 8: seeds from 5% of the scenes, self-training over
        100%). None (default): the frames that have R0 labels.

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
    if label_source is not None and (filter_options or not pp_filter):
        raise ConfigError("selftrain: give either label_source or pp_filter/filter_options, not both")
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
        r0_source = FolderLabels(src, "supervised" if supervised else "seeds")
        # seeds exist only where the PP score could be computed (frames with traversals)
        r0_frames = [f for f in all_train if (src / f"{f}.txt").is_file()]
        if supervised and len(r0_frames) != len(all_train):
            f = next(f for f in all_train if f not in set(r0_frames))
            raise ContractError(f"frame {f}: label file is missing", src / f"{f}.txt")
        if not r0_frames:
            raise ContractError(f"no label file for any of the {len(all_train)} train frames", src)
        r0_config = r0_source.config(r0_frames)
    # self-training frames: as MODEST does, the seeded frames, unless a scene fraction is given
    train_frames = r0_frames if train_scenes is None else scene_subset(source_ds, all_train, train_scenes)
    # the detector is checked before WORK is touched: a typo leaves nothing behind
    det = detector if hasattr(detector, "train") else get_detector(detector, **(detector_options or {}))
    if warm_start and not supports_init_checkpoint(det):
        raise ConfigError(f"detector {getattr(det, 'name', det)!r} cannot warm-start (its train() takes no "
                          "init_checkpoint)")
    work.mkdir(parents=True, exist_ok=True)
    view = _data_view(source_ds, work / "data", train_frames, test_frames)
    r0_view = view if r0_frames == train_frames else _data_view(source_ds, work / "data_r0", r0_frames,
                                                                   test_frames)
    if label_source is None:
        # a detector's scores need not be calibrated like PointRCNN's: it may name the score
        # below which its predictions are too unreliable to become pseudo-labels
        options = {"min_score": float(getattr(det, "pseudo_label_min_score", 0.0)),
                   "min_score_small": getattr(det, "pseudo_label_min_score_small", None),
                   "quota_round": getattr(det, "pseudo_label_quota_round", None),
                   "min_height_small": getattr(det, "pseudo_label_min_height_small", None),
                   "length_prior": bool(getattr(det, "pseudo_label_length_prior", False)),
                   "fov_rule": getattr(det, "pseudo_label_fov_rule", "centre"), **(filter_options or {})}
        label_source = PseudoLabels.from_options(pp_filter, **options)
    ctx = _Context(work, view, r0_view, train_frames, r0_frames, test_frames, det,
                   protocol or _default_protocol(source_ds), workers, executor, ray_address, progress)
    det_hash = _hash_json(detector_config(det))
    data_hash = hash_data(Dataset(view), label_source.needs_pp and rounds > 0)
    write_json(work / "selftrain.json", {"data": str(source_ds.root.resolve()),
                                         "seeds": None if seeds is None else str(seeds),
                                         "r0_frames": len(r0_frames), "train_frames": len(train_frames),
                                         "train_frames_in_data": len(all_train), "train_scenes": train_scenes,
                                         "supervised": supervised, "rounds": rounds,
                                         "warm_start": warm_start, "seed": seed, "detector": detector_config(det),
                                         "label_source": {"kind": label_source.kind,
                                                          **dataclasses.asdict(label_source)},
                                         "protocol": str(ctx.protocol)})

    results, prev, invalid = [], None, False
    bar = tqdm(range(rounds + 1), desc="selftrain", unit="round", disable=not progress, leave=False)
    for r in bar:
        rd = RoundDir(work, r)
        source = r0_source if r == 0 else _in_round(label_source, r)
        inputs = {"source": r0_config if r == 0 else source.config(prev["outputs"]["pred_train"]),
                  "frames": _hash_json([r0_frames, train_frames]), "data": data_hash, "detector": det_hash,
                  "seed": int(seed), "warm_start": bool(warm_start) and r > 0,
                  "init": prev["outputs"]["model"] if warm_start and r > 0 else None,
                  "protocol": _hash_json(str(ctx.protocol))}
        done = _read_done(rd.done)
        if not invalid and done is not None and done.get("inputs") == inputs and _outputs_intact(rd.path, done):
            prev = done
            results.append({"round": r, "skipped": True, "seconds": 0.0, "eval": json.loads(rd.eval_json.read_text())})
            continue
        invalid = True  # this round is recomputed, so every later one is too
        for later in RoundDir.all(work):
            if later.round >= r and later.done.exists():
                later.done.unlink()
        t0 = time.perf_counter()
        bar.set_postfix(round=r)
        with _step(r, "labels"):
            source.make(ctx, r, rd.labels)
        ckpt = _train_step(ctx, rd, warm_start and r > 0, prev, seed)
        _predict_step(ctx, rd, ckpt)
        result = _eval_step(ctx, rd)
        ckpt = Path(ckpt).resolve()
        done = {"version": DONE_VERSION, "round": r, "inputs": inputs,
                "labels": hash_label_dir(rd.labels, r0_frames if r == 0 else train_frames),
                "checkpoint": str(ckpt.relative_to(work.resolve())) if ckpt.is_relative_to(work.resolve()) else str(ckpt),
                "outputs": {"model": _hash_file_or_dir(ckpt), "pred_train": hash_label_dir(rd.pred_train, train_frames),
                            "pred_test": hash_label_dir(rd.pred_test, test_frames)},
                "seconds": round(time.perf_counter() - t0, 3)}
        write_json(rd.done, done)
        prev = done
        results.append({"round": r, "skipped": False, "seconds": done["seconds"], "eval": result})
        write_summary(work)
    bar.close()
    summary = write_summary(work)
    return {"work": work, "rounds": results, "summary": summary}


def _train_step(ctx: _Context, rd: RoundDir, warm: bool, prev: dict | None, seed: int) -> Path:
    """Train the round's model on its labels (R0 on the frames that have R0 labels)."""
    with _step(rd.round, "train"):
        kwargs = {"init_checkpoint": ctx.work / prev["checkpoint"]} if warm else {}
        if rd.model.exists():
            shutil.rmtree(rd.model)
        data = ctx.r0_data if rd.round == 0 else ctx.data
        ckpt = ctx.det.train(data, "train", rd.labels, rd.model, seed, **kwargs)
        if ckpt is None or not Path(ckpt).exists():
            raise WorkError(f"detector returned checkpoint {ckpt!r}, which does not exist")
    return Path(ckpt)


def _predict_step(ctx: _Context, rd: RoundDir, ckpt: Path) -> None:
    """Predict on the self-training frames (the next round's labels) and on test."""
    for split, frames in (("train", ctx.train_frames), ("test", ctx.test_frames)):
        with _step(rd.round, f"predict {split}"):
            ctx.det.predict(ctx.data, split, ckpt, rd.pred(split))
            _check_predictions(rd.pred(split), frames, ctx.det)


def _eval_step(ctx: _Context, rd: RoundDir) -> dict:
    with _step(rd.round, "eval"):
        from .evaluation import evaluate

        result = evaluate({f"R{rd.round}": rd.pred_test}, data=ctx.data, split="test", protocol=ctx.protocol)
        write_json(rd.eval_json, result)
    return result


def _in_round(label_source, r: int):
    """The label source round ``r`` uses (a source may schedule itself over rounds)."""
    return label_source.in_round(r) if hasattr(label_source, "in_round") else label_source


def handed_on_labels(work, r: int, out) -> Path:
    """The labels round ``r``'s train predictions hand on: ``round_{r+1}/labels`` when that
    round has run, else the same label source (``selftrain.json``) applied into ``out``."""
    work = Path(work)
    nxt = RoundDir(work, r + 1)
    if nxt.done.is_file() and nxt.labels.is_dir():
        return nxt.labels
    cfg = json.loads((work / "selftrain.json").read_text())
    source = _in_round(label_source_from_config(cfg["label_source"]), r + 1)
    ctx = _Context(work, work / "data", work / "data", [], [], [], None, None, None, "local", None, False)
    source.make(ctx, r + 1, Path(out), pred_dir=RoundDir(work, r).pred_train)
    return Path(out)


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
    for rd in RoundDir.all(work):
        if not rd.done.is_file() or not rd.eval_json.is_file():
            continue
        res = json.loads(rd.eval_json.read_text())
        out.append((rd.round, next(iter(res["methods"].values()))))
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
