"""The self-training workspace layout, ``WORK/round_XX/``, and where a round's labels
come from (its *label source*).

One owner of the layout: :mod:`modest_bench.selftrain` writes rounds through
:class:`RoundDir`, and :mod:`modest_bench.report` and the summary read them through it.

A label source is one step with its own configuration (:meth:`config`, which feeds
the round's resume hash and ``selftrain.json``) that writes a round's training labels:

* :class:`FolderLabels` -- R0's labels, a copy of a folder (the seeds, or the ground
  truth for the supervised upper bound);
* :class:`PseudoLabels` -- a later round's labels, the previous round's train
  predictions filtered (PP filter on: MODEST; off: the ablation).

A new strategy (reward-based, 2D-fused, ...) is a new class with the same three
members (``kind``, ``config()``, ``make()``), and optionally ``in_round(r)``: the source
that round ``r`` uses (a schedule over rounds), whose ``config()`` is that round's.
"""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import dataclass
from pathlib import Path

from .converters.fov import VIEW_RULES
from .errors import ConfigError, ContractError
from .io_utils import atomic_dir


class RoundDir:
    """``WORK/round_XX/``: labels/, model/, pred_train/, pred_test/, eval.json, DONE."""

    PARTS = ("labels", "pred_train", "pred_test", "eval.json")

    def __init__(self, work, r: int):
        self.work = Path(work)
        self.round = int(r)
        self.path = self.work / f"round_{self.round:02d}"

    labels = property(lambda self: self.path / "labels")
    model = property(lambda self: self.path / "model")
    pred_train = property(lambda self: self.path / "pred_train")
    pred_test = property(lambda self: self.path / "pred_test")
    eval_json = property(lambda self: self.path / "eval.json")
    done = property(lambda self: self.path / "DONE")

    def pred(self, split: str) -> Path:
        return self.path / f"pred_{split}"

    @classmethod
    def all(cls, work) -> list["RoundDir"]:
        """The rounds present in ``work``, in order."""
        out = []
        for d in sorted(Path(work).glob("round_*")):
            tail = d.name.split("_", 1)[1]
            if d.is_dir() and tail.isdigit():
                out.append(cls(work, int(tail)))
        return out

    def __repr__(self) -> str:
        return f"RoundDir({str(self.path)!r})"


# ----------------------------------------------------------------------------- label sources
def copy_labels(src: Path, dst: Path, frames) -> None:
    """``dst`` (atomically) = the label files of ``frames`` in ``src``."""
    if not src.is_dir():
        raise ContractError("label folder is missing", src)
    with atomic_dir(dst, overwrite=True) as tmp:
        for f in frames:
            p = src / f"{f}.txt"
            if not p.is_file():
                raise ContractError(f"frame {f}: label file is missing", p)
            shutil.copyfile(p, tmp / f"{f}.txt")


@dataclass(frozen=True)
class FolderLabels:
    """R0's labels: the files of a folder (``kind`` ``seeds`` or ``supervised``)."""

    path: Path
    kind: str = "seeds"
    needs_pp = False

    def config(self, frames) -> dict:
        from .selftrain import hash_label_dir

        return {"kind": self.kind, "labels": hash_label_dir(self.path, frames)}

    def make(self, ctx, r: int, out: Path) -> None:
        copy_labels(Path(self.path), out, ctx.r0_frames)


@dataclass(frozen=True)
class PseudoLabels:
    """A later round's labels: round r-1's train predictions, filtered
    (:func:`~modest_bench.reference.pseudo_labels.filter_pseudo_labels`)."""

    pp_filter: bool = True
    percentile: float = 20.0
    gamma: float = 0.7
    nms_iou: float = 0.1
    min_score: float = 0.0
    fov: bool = True
    #: which boxes the FOV filter keeps (:func:`~modest_bench.reference.pseudo_labels.filter_pseudo_labels`)
    fov_rule: str = "centre"
    min_score_small: float | None = None
    #: from the round after it, every quota cell (depth band x footprint group) keeps at
    #: least as many labels as this round's labels had there, per frame (0: the seeds);
    #: None: the floors alone decide
    quota_round: int | None = None
    quota_min_score: float = 0.1
    #: boxes with a footprint under SMALL_AREA lower than this (m) are no labels (None: no
    #: height prior, as in the paper)
    min_height_small: float | None = None
    #: far car-wide labels shorter than the near ones' median length get it (False: as in
    #: the paper)
    length_prior: bool = False
    #: with the length prior, the last round whose labels get it (None: every round); the
    #: rounds after it make, and hash, their labels as without it
    length_prior_rounds: int | None = None
    kind = "pseudo-labels"

    def __post_init__(self):
        if not isinstance(self.length_prior, bool):
            raise ConfigError(f"pseudo-label length_prior must be True or False. Got {self.length_prior!r} instead.")
        k = self.length_prior_rounds
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
            raise ConfigError(f"pseudo-label length_prior_rounds must be None or an int >= 1. Got {k!r} instead.")
        if k is not None and not self.length_prior:
            raise ConfigError("pseudo-label length_prior_rounds needs length_prior=True")
        if self.fov_rule not in VIEW_RULES:
            raise ConfigError(f"pseudo-label fov_rule must be one of {', '.join(VIEW_RULES)}. "
                              f"Got {self.fov_rule!r} instead.")
        q = self.quota_round
        if q is not None and (isinstance(q, bool) or not isinstance(q, int) or q < 0):
            raise ConfigError(f"pseudo-label quota_round must be None or an int >= 0. Got {q!r} instead.")

    @property
    def needs_pp(self) -> bool:
        return self.pp_filter

    @classmethod
    def from_options(cls, pp_filter: bool = True, **options) -> "PseudoLabels":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise ConfigError(f"unknown pseudo-label option(s) {', '.join(map(repr, unknown))}; "
                              f"known: {', '.join(sorted(names - {'pp_filter'}))}")
        return cls(pp_filter=bool(pp_filter), **options)

    def in_round(self, r: int) -> "PseudoLabels":
        """The source as round ``r`` applies it, ``length_prior_rounds`` resolved: a round
        whose labels are made as without the prior is hashed as without it."""
        if self.length_prior_rounds is None:
            return self
        return dataclasses.replace(self, length_prior=r <= self.length_prior_rounds, length_prior_rounds=None)

    def config(self, prev_pred_train_hash: str | None = None) -> dict:
        fields = dataclasses.asdict(self)
        if fields["length_prior_rounds"] is None:
            del fields["length_prior_rounds"]
        if fields["min_height_small"] is None:  # absent, so workspaces from before it stay valid
            del fields["min_height_small"]
        if not fields["length_prior"]:
            del fields["length_prior"]
        if fields["fov_rule"] == "centre":
            del fields["fov_rule"]
        return {"kind": self.kind, **fields, "pred_train": prev_pred_train_hash}

    def make(self, ctx, r: int, out: Path, pred_dir: Path | None = None) -> None:
        from .dataset import Dataset
        from .reference.pseudo_labels import filter_pseudo_labels, label_quota

        if self.length_prior_rounds is not None:
            return self.in_round(r).make(ctx, r, out, pred_dir)
        pred = pred_dir if pred_dir is not None else RoundDir(ctx.work, r - 1).pred_train
        quota = None
        if self.quota_round is not None and r > self.quota_round:
            src = RoundDir(ctx.work, self.quota_round).labels
            n_src = len(list(src.glob("*.txt")))
            if not n_src:
                raise ContractError(f"the labels of R{self.quota_round} (the quota) are missing", src)
            # R0 may have labelled fewer frames than the rounds self-train on (train_scenes)
            quota = label_quota(src, scale=len(Dataset(ctx.data).split("train")) / n_src)
        filter_pseudo_labels(ctx.data, pred, out, split="train", use_pp=self.pp_filter,
                             percentile=self.percentile, gamma=self.gamma, nms_iou=self.nms_iou,
                             min_score=self.min_score, fov=self.fov, workers=ctx.workers, executor=ctx.executor,
                             ray_address=ctx.ray_address, overwrite=True, progress=ctx.progress,
                             min_score_small=self.min_score_small, quota=quota,
                             quota_min_score=self.quota_min_score, min_height_small=self.min_height_small,
                             length_prior=self.length_prior, fov_rule=self.fov_rule)


def label_source_from_config(cfg: dict):
    """The later-round source recorded in ``selftrain.json`` (``label_source``)."""
    cfg = {k: v for k, v in dict(cfg).items() if k not in ("kind", "pred_train")}
    return PseudoLabels.from_options(**cfg)
