"""Reading what is evaluated: ground truth, frame lists and predictions (KITTI label
folders or an OpenPCDet ``result.pkl``), validated against the prediction-file
contract of DESIGN.md. Every rejection names the file and the line (or pickle entry).
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..dataset import Dataset
from ..errors import ConfigError, ContractError
from ..io_utils import read_text
from ..kitti import FRAME_ID_RE, Labels, parse_label_lines, read_labels

#: prediction lines of this type are KITTI "don't care" regions, not detections
SKIPPED_PRED_TYPES = ("DontCare",)

#: boxes one frame may hold: a 1e6-line frame took 1.26 GB to parse and match; no detector
#: needs this many (KITTI frames hold < 100 objects), so a longer file is refused unread
MAX_BOXES_PER_FRAME = 100_000
#: bytes of a prediction file read at most (MAX_BOXES_PER_FRAME lines of 400 characters)
MAX_PRED_FILE_BYTES = 400 * MAX_BOXES_PER_FRAME


# ----------------------------------------------------------------------------- frames
def read_frame_list(path) -> list[str]:
    """Frame ids, one a line (blank lines skipped). Rejects bad and duplicate ids."""
    path = Path(path)
    if not path.is_file():
        raise ContractError("frame list is missing", path)
    ids, seen = [], {}
    for lineno, raw in enumerate(read_text(path, "frame list").splitlines(), 1):
        fid = raw.strip()
        if not fid:
            continue
        if not FRAME_ID_RE.match(fid):
            raise ContractError(f"bad frame id {fid!r} (must match [0-9A-Za-z_-]+)", path, lineno)
        if fid in seen:
            raise ContractError(f"duplicate frame {fid} (first on line {seen[fid]})", path, lineno)
        seen[fid] = lineno
        ids.append(fid)
    return ids


def manifest_frames(pred) -> tuple[list[str], str | None] | None:
    """The frames a label set's ``manifest.json`` lists (seeds, pseudo-labels) and its
    split, or None when ``pred`` is no folder with a manifest. ``frames`` may be a list
    of ids or a mapping id -> count; a frame the producer skipped is not listed."""
    import json

    path = Path(pred) / "manifest.json"
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ContractError(f"not valid JSON ({e})", path) from None
    frames = manifest.get("frames") if isinstance(manifest, dict) else None
    if not isinstance(frames, (list, dict)):
        return None
    ids = sorted(str(f) for f in frames)
    for fid in ids:
        if not FRAME_ID_RE.match(fid):
            raise ContractError(f"bad frame id {fid!r} in 'frames'", path)
    split = manifest.get("split")
    return ids, split if isinstance(split, str) else None


def _txt_ids(folder: Path) -> list[str]:
    """Ids of the ``ID.txt`` files of a folder, sorted; a bad id is an error."""
    ids = []
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or p.suffix != ".txt" or not p.is_file():
            continue
        if not FRAME_ID_RE.match(p.stem):
            raise ContractError(f"bad frame id {p.stem!r} (file names must be ID.txt with ID "
                                f"matching [0-9A-Za-z_-]+)", p)
        ids.append(p.stem)
    return ids


def gt_source(*, data=None, split="test", gt_dir=None, frames=None, gt_labels="label_2",
              need_labels=True):
    """Resolve where GT comes from. Returns (label folder Path, frame ids list).
    With ``need_labels=False`` (validate) a dataset without GT labels is fine."""
    if (data is None) == (gt_dir is None):
        raise ConfigError("Give exactly one of 'data' (a converted dataset) and 'gt_dir' "
                          "(a folder of KITTI label files).")
    if gt_labels not in ("label_2", "label_full"):
        raise ConfigError(f"The 'gt_labels' parameter must be one of ['label_2', 'label_full']. "
                          f"Got {gt_labels!r} instead.")
    if data is not None:
        ds = Dataset(data)
        folder = ds.root / "training" / gt_labels
        ids = ds.split(split) if frames is None else _frame_arg(frames)
        seen = set()
        for fid in ids:
            if fid in seen:
                raise ContractError(f"duplicate frame {fid} in split '{split}'",
                                    ds.root / "ImageSets" / f"{split}.txt")
            seen.add(fid)
    else:
        folder = Path(gt_dir)
        if not folder.is_dir():
            raise ContractError("GT folder is missing", folder)
        ids = _txt_ids(folder) if frames is None else _frame_arg(frames)
    if need_labels and not folder.is_dir():
        raise ContractError("GT label folder is missing", folder)
    return folder, ids


def _frame_arg(frames) -> list[str]:
    if isinstance(frames, (str, Path)):
        return read_frame_list(frames)
    ids = [str(f) for f in frames]
    for fid in ids:
        if not FRAME_ID_RE.match(fid):
            raise ContractError(f"bad frame id {fid!r} (must match [0-9A-Za-z_-]+)")
    if len(set(ids)) != len(ids):
        raise ConfigError("The 'frames' parameter has duplicate frame ids.")
    return ids


def load_ground_truth(folder, frames, classes) -> dict[str, Labels]:
    """GT of the pooled classes for each frame; a missing file is an error."""
    folder = Path(folder)
    keep = set(classes)
    return {fid: read_labels(folder / f"{fid}.txt", types=keep) for fid in _progress(frames, "reading GT")}


def _progress(frames, desc):
    # disable=None: a bar on a terminal only, never in logs or captured output
    return tqdm(frames, desc=desc, unit="frame", disable=None, leave=False, dynamic_ncols=True)


# ----------------------------------------------------------------------------- predictions
def _check_scores(labels: Labels, path, linenos, strict: bool):
    if strict and labels.score is not None:
        bad = np.flatnonzero((labels.score < 0) | (labels.score > 1))
        if len(bad):
            i = int(bad[0])
            raise ContractError(f"score {labels.score[i]!r} is outside [0, 1] (--strict)",
                                path, linenos[i] if linenos is not None else None)


def read_prediction_file(path, strict: bool = False) -> Labels:
    """One ``ID.txt`` of predictions; ``DontCare`` lines are skipped; every kept line
    needs positive sizes and finite numbers (and a score in [0, 1] when strict)."""
    path = Path(path)
    if not path.is_file():
        raise ContractError("prediction file is missing", path)
    size = os.path.getsize(path)
    if size > MAX_PRED_FILE_BYTES:
        raise ContractError(f"{size} bytes; a prediction file may hold at most {MAX_BOXES_PER_FRAME} "
                            f"boxes ({MAX_PRED_FILE_BYTES} bytes)", path)
    lines = read_text(path, "prediction file", max_lines=MAX_BOXES_PER_FRAME).splitlines()
    # DontCare regions (KITTI writes them with sizes -1) become blank lines before the
    # size check, so every other line keeps its number in the messages
    lines = ["" if ln.split(None, 1)[:1] and ln.split(None, 1)[0] in SKIPPED_PRED_TYPES else ln
             for ln in lines]
    labels = parse_label_lines(lines, path)
    linenos = [i for i, ln in enumerate(lines, 1) if ln.strip()]
    _check_scores(labels, path, linenos, strict)
    return labels


def _load_folder(folder: Path, frames, strict: bool) -> dict[str, Labels]:
    present = _txt_ids(folder)
    wanted = set(frames)
    unknown = [f for f in present if f not in wanted]
    if unknown:
        raise ContractError(f"unknown frame {unknown[0]} (not in the evaluated split"
                            + (f"; {len(unknown) - 1} more" if len(unknown) > 1 else "") + ")",
                            folder / f"{unknown[0]}.txt")
    have = set(present)
    missing = [f for f in frames if f not in have]
    if missing:
        raise ContractError(f"missing frame {missing[0]}"
                            + (f" ({len(missing) - 1} more missing)" if len(missing) > 1 else ""),
                            folder / f"{missing[0]}.txt")
    out = {fid: read_prediction_file(folder / f"{fid}.txt", strict)
           for fid in _progress(frames, f"reading {folder.name}")}
    check_score_consistency(out, lambda fid: folder / f"{fid}.txt")
    return out


def check_score_consistency(preds: dict, where):
    with_s = [f for f, lab in preds.items() if len(lab) and lab.score is not None]
    without = [f for f, lab in preds.items() if len(lab) and lab.score is None]
    if with_s and without:
        raise ContractError(f"this file has no score column while frame {with_s[0]} has one; "
                            "either every prediction has a score or none has", where(without[0]))


# --- result.pkl
_NUMPY_GLOBALS = {
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"),  # protocol-2 pickles of numpy arrays carry their bytes this way
    ("builtins", "bytes"), ("__builtin__", "bytes"),  # ... and empty ones this way
}


class RestrictedUnpickler(pickle.Unpickler):
    """Admits numpy arrays, dtypes and scalars plus the pickle built-ins (dict, list,
    tuple, str, bytes, numbers, bool, None); refuses every other global by name."""

    def find_class(self, module, name):
        if (module, name) in _NUMPY_GLOBALS:
            return super().find_class(module, name)
        if module.startswith(("numpy.dtypes", "numpy._core.dtypes")) and name.endswith("DType"):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only numpy arrays, "
                                     "dicts, lists, tuples, strings and numbers are allowed")


def restricted_load(path):
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return RestrictedUnpickler(f).load()
    except pickle.UnpicklingError as e:
        raise ContractError(str(e), path) from None
    except MemoryError:
        raise ContractError("not a readable pickle (it asks for more memory than there is)", path) from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, LookupError,
            OverflowError, UnicodeError) as e:
        raise ContractError(f"not a readable pickle ({type(e).__name__}: {e})", path) from None


def _entry_array(entry, key, n, width, path, k, fid):
    if key not in entry:
        raise ContractError(f"entry {k} (frame {fid}): key {key!r} is missing", path)
    try:
        a = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ContractError(f"entry {k} (frame {fid}): {key!r} is not numeric", path) from None
    want = (n,) if width is None else (n, width)
    if n == 0 and a.size == 0:
        return np.zeros(want)
    if a.shape != want:
        raise ContractError(f"entry {k} (frame {fid}): {key!r} has shape {a.shape}, expected {want}",
                            path)
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero((~np.isfinite(a.reshape(n, -1))).any(1))[0])
        raise ContractError(f"entry {k} (frame {fid}), box {bad}: non-finite number in {key!r}", path)
    return a


def load_result_pkl(path, frames, strict: bool = False) -> dict[str, Labels]:
    """OpenPCDet ``result.pkl``: a list of per-frame dicts with ``frame_id``, ``name``,
    ``score``, ``location`` (N, 3), ``dimensions`` (N, 3) **l h w** (OpenPCDet annos),
    ``rotation_y`` (N,); optional ``bbox``, ``alpha``, ``truncated``, ``occluded``."""
    path = Path(path)
    obj = restricted_load(path)
    if not isinstance(obj, (list, tuple)):
        raise ContractError(f"expected a list of per-frame dicts, got {type(obj).__name__}", path)
    wanted = set(frames)
    out: dict[str, Labels] = {}
    first_seen: dict[str, int] = {}
    for k, entry in enumerate(obj):
        if not isinstance(entry, dict):
            raise ContractError(f"entry {k}: expected a dict, got {type(entry).__name__}", path)
        fid = entry.get("frame_id")
        if isinstance(fid, np.ndarray) and fid.shape == ():
            fid = fid.item()
        if not isinstance(fid, str) or not FRAME_ID_RE.match(fid):
            raise ContractError(f"entry {k}: bad frame id {fid!r} (must be a string matching "
                                "[0-9A-Za-z_-]+)", path)
        if fid in first_seen:
            raise ContractError(f"entry {k}: duplicate frame {fid} (first in entry {first_seen[fid]})",
                                path)
        first_seen[fid] = k
        if fid not in wanted:
            raise ContractError(f"entry {k}: unknown frame {fid} (not in the evaluated split)", path)
        if "name" not in entry:
            raise ContractError(f"entry {k} (frame {fid}): key 'name' is missing", path)
        names = np.asarray(entry["name"]).reshape(-1)
        n = len(names)
        if n > MAX_BOXES_PER_FRAME:
            raise ContractError(f"entry {k} (frame {fid}): {n} boxes; a frame may hold at most "
                                f"{MAX_BOXES_PER_FRAME}", path)
        loc = _entry_array(entry, "location", n, 3, path, k, fid)
        dims_lhw = _entry_array(entry, "dimensions", n, 3, path, k, fid)
        ry = _entry_array(entry, "rotation_y", n, None, path, k, fid)
        score = _entry_array(entry, "score", n, None, path, k, fid)
        keep = np.array([str(t) not in SKIPPED_PRED_TYPES for t in names], bool)
        if n and ((dims_lhw <= 0).any(1) & keep).any():
            bad = int(np.flatnonzero((dims_lhw <= 0).any(1) & keep)[0])
            raise ContractError(f"entry {k} (frame {fid}), box {bad}: non-positive size "
                                f"l h w = {dims_lhw[bad].tolist()}", path)
        if strict and n and (((score < 0) | (score > 1)) & keep).any():
            bad = int(np.flatnonzero(((score < 0) | (score > 1)) & keep)[0])
            raise ContractError(f"entry {k} (frame {fid}), box {bad}: score {score[bad]!r} is "
                                "outside [0, 1] (--strict)", path)
        bbox = entry.get("bbox")
        bbox = np.asarray(bbox, np.float64).reshape(n, 4) if bbox is not None and np.size(bbox) == 4 * n else None
        lab = Labels.from_boxes(loc, dims_lhw[:, [1, 2, 0]], ry, type=[str(t) for t in names],
                                score=score, bbox=bbox)
        out[fid] = lab if keep.all() else lab.subset(keep)
    missing = [f for f in frames if f not in out]
    if missing:
        raise ContractError(f"missing frame {missing[0]}"
                            + (f" ({len(missing) - 1} more missing)" if len(missing) > 1 else ""), path)
    return {fid: out[fid] for fid in frames}


def load_predictions(path, frames, strict: bool = False) -> dict[str, Labels]:
    """Predictions for exactly ``frames``, from a KITTI label folder or a ``result.pkl``.

    Parameters
    ----------
    path : path-like
        A folder with one ``ID.txt`` per frame (15 fields, or 16 with a score), or an
        OpenPCDet ``result.pkl``.
    frames : list of str
        The evaluated frame ids; a missing or an extra frame is an error.
    strict : bool
        Also reject scores outside [0, 1].

    Returns
    -------
    dict frame id -> Labels, in ``frames`` order. All kept lines are detections of
    the single class "Dynamic" whatever their type (``DontCare`` lines are skipped).
    """
    path = Path(path)
    if path.is_dir():
        return _load_folder(path, list(frames), strict)
    if path.is_file():
        return load_result_pkl(path, list(frames), strict)
    raise ContractError("predictions not found (expected a folder of ID.txt or a result.pkl)", path)


def summarize_predictions(preds: dict[str, Labels]) -> dict:
    """Counts for ``validate``: frames, boxes, whether scores are present, score range."""
    n = sum(len(v) for v in preds.values())
    scored = [v.score for v in preds.values() if len(v) and v.score is not None]
    out = {"frames": len(preds), "boxes": int(n), "has_score": bool(scored),
           "empty_frames": sum(1 for v in preds.values() if not len(v))}
    if scored:
        s = np.concatenate(scored)
        out["score_min"] = float(s.min())
        out["score_max"] = float(s.max())
    return out
