"""The detector plug-in contract and its registry.

A detector is any object with

``train(data, split, labels_dir, workdir, seed) -> checkpoint``
    fit on the frames of ``split`` of the converted dataset ``data`` using the label files
    in ``labels_dir`` (one ``ID.txt`` per frame, KITTI camera frame); write what it needs
    under ``workdir``; return the checkpoint path.
``predict(data, split, checkpoint, out_dir)``
    write one ``ID.txt`` per frame of ``split`` (15 KITTI fields + score, type Dynamic,
    camera frame) into ``out_dir``, atomically (the folder appears complete or not at all).

and optionally ``config() -> dict`` (JSON-serialisable options, hashed by self-training so a
changed option invalidates a finished round) and a keyword ``init_checkpoint`` on
``train`` (fine-tuning, used by ``selftrain --warm-start``).

Detectors are found by name in the entry-point group ``modest_bench.detectors``; the
built-ins (``bev``, ``openpcdet``, ``command``) are declared there by modest-bench itself and
are also known without package metadata.
"""

from __future__ import annotations

import importlib
import inspect
from importlib.metadata import entry_points
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import ConfigError, ContractError
from ..io_utils import atomic_dir
from ..kitti import Labels, write_labels

ENTRY_POINT_GROUP = "modest_bench.detectors"

BUILTINS = {
    "bev": "modest_bench.detectors.bev:BEVDetector",
    "openpcdet": "modest_bench.detectors.openpcdet:OpenPCDetDetector",
    "command": "modest_bench.detectors.command:CommandDetector",
}


@runtime_checkable
class Detector(Protocol):
    """What self-training and the ``train``/``predict`` verbs call."""

    def train(self, data, split: str, labels_dir, workdir, seed: int):  # pragma: no cover
        ...

    def predict(self, data, split: str, checkpoint, out_dir):  # pragma: no cover
        ...


def _entry_points() -> dict:
    """name -> EntryPoint of the group (later distributions do not shadow built-ins)."""
    found = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep)
    return found


def available_detectors() -> list[str]:
    """Names usable with :func:`get_detector`, sorted."""
    return sorted(set(BUILTINS) | set(_entry_points()))


def detector_class(name: str):
    """The class (or factory) registered under ``name``."""
    if not isinstance(name, str) or not name:
        raise ConfigError(f"The 'detector' parameter must be a non-empty string. Got {name!r} instead.")
    eps = _entry_points()
    if name in BUILTINS:
        # The built-ins always resolve to this package's own classes, even when an
        # older metadata copy of modest-bench lies on sys.path.
        module, attr = BUILTINS[name].split(":")
        return getattr(importlib.import_module(module), attr)
    if name not in eps:
        raise ConfigError(f"unknown detector {name!r}; available: {', '.join(available_detectors())} "
                          f"(plug-ins register in the entry-point group '{ENTRY_POINT_GROUP}')")
    try:
        return eps[name].load()
    except Exception as e:  # a broken plug-in is the user's input, not our bug
        raise ConfigError(f"detector plug-in {name!r} ({eps[name].value}) failed to load: "
                          f"{type(e).__name__}: {e}") from e


def get_detector(name: str, **options):
    """Instantiate the detector registered under ``name`` with ``options``.

    Raises
    ------
    ConfigError
        Unknown name, a plug-in that does not load, an unknown or bad option, or an object
        without ``train``/``predict``.
    """
    cls = detector_class(name)
    try:
        det = cls(**options)
    except TypeError as e:
        raise ConfigError(f"detector {name!r}: bad options {sorted(options)}: {e}") from None
    if not (callable(getattr(det, "train", None)) and callable(getattr(det, "predict", None))):
        raise ConfigError(f"detector {name!r} has no train()/predict() methods")
    if getattr(det, "name", None) is None:
        try:
            det.name = name
        except AttributeError:
            pass
    return det


def detector_config(det) -> dict:
    """JSON-serialisable description of a detector (name + options), for manifests."""
    cfg = det.config() if callable(getattr(det, "config", None)) else {}
    return {"name": getattr(det, "name", type(det).__name__),
            "class": f"{type(det).__module__}:{type(det).__qualname__}", "options": cfg}


def supports_init_checkpoint(det) -> bool:
    """True when ``det.train`` accepts ``init_checkpoint=`` (warm start)."""
    try:
        params = inspect.signature(det.train).parameters
    except (TypeError, ValueError):
        return False
    return "init_checkpoint" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def write_prediction_dir(out_dir, predictions: dict, frames) -> Path:
    """Write ``{frame id: Labels with scores}`` as a prediction folder, all or nothing.

    Every frame of ``frames`` gets a file (empty when it has no detection). An existing
    ``out_dir`` is replaced only once the new folder is complete.
    """
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite=True) as tmp:
        for fid in frames:
            labels = predictions.get(fid)
            if labels is None:
                labels = Labels.empty(with_score=True)
            if labels.score is None:
                raise ContractError(f"frame {fid}: predictions need scores", out_dir)
            write_labels(tmp / f"{fid}.txt", labels)
    return out_dir


def rotated_nms(boxes5: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """Greedy rotated BEV NMS. ``boxes5`` (N, 5) ``cx cy length width angle``; returns the
    kept indices in descending score order (stable for ties).

    Uses :func:`modest_bench.iou.nms_bev` (the evaluator's IoU) when available.
    """
    boxes5 = np.asarray(boxes5, np.float64).reshape(-1, 5)
    scores = np.asarray(scores, np.float64).reshape(-1)
    if not len(boxes5):
        return np.zeros(0, np.int64)
    try:
        from ..iou import nms_bev
    except ImportError:
        nms_bev = None
    if nms_bev is not None:
        return np.asarray(nms_bev(boxes5, scores, threshold), np.int64)
    return _nms_shapely(boxes5, scores, threshold)


def _nms_shapely(boxes5, scores, threshold):
    from shapely.geometry import Polygon

    order = np.argsort(-scores, kind="mergesort")
    polys = []
    for cx, cy, length, width, a in boxes5:
        c, s = np.cos(a), np.sin(a)
        dx = np.array([1, -1, -1, 1]) * length / 2
        dy = np.array([1, 1, -1, -1]) * width / 2
        polys.append(Polygon(np.column_stack([cx + dx * c - dy * s, cy + dx * s + dy * c])))
    keep = []
    for i in order:
        ok = True
        for j in keep:
            inter = polys[i].intersection(polys[j]).area
            union = polys[i].area + polys[j].area - inter
            if union > 0 and inter / union > threshold:
                ok = False
                break
        if ok:
            keep.append(i)
    return np.asarray(keep, np.int64)


def validate_prediction_dir(path, frames, *, where: str = "") -> int:
    """Check a detector's output folder against the prediction contract for ``frames``
    (every frame present, no extra file, well-formed lines with scores). Returns the
    number of boxes. Raises :class:`~modest_bench.errors.ContractError` naming file/line."""
    path = Path(path)
    frames = list(frames)
    try:
        from ..evaluation import load_predictions
    except ImportError:  # the evaluator is optional for this check; fall back to the reader
        load_predictions = None
    if load_predictions is not None:
        preds = load_predictions(path, frames, strict=True)
    else:
        from ..kitti import read_labels

        if not path.is_dir():
            raise ContractError("prediction folder is missing", path)
        extra = sorted({p.stem for p in path.glob("*.txt")} - set(frames))
        if extra:
            raise ContractError(f"{where}unknown frame {extra[0]} (not in the split)", path / f"{extra[0]}.txt")
        preds = {f: read_labels(path / f"{f}.txt") for f in frames}
    for fid, lab in preds.items():
        if len(lab) and lab.score is None:
            raise ContractError(f"{where}predictions need a 16th field (score)", path / f"{fid}.txt")
    return sum(len(v) for v in preds.values())
