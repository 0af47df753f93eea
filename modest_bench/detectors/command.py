"""``command``: any detector driven by two shell templates.

``train_cmd`` must create the checkpoint at ``{checkpoint}`` (default
``{workdir}/checkpoint``); ``predict_cmd`` must write one ``ID.txt`` per frame of
``{split}`` into ``{out}``. Placeholders (each substituted shell-quoted):

=============== ==================================================================
``{data}``      the converted dataset folder
``{split}``     the split name (train / test / val)
``{frames}``    a file listing the split's frame ids, one a line (``DATA/ImageSets/S.txt``)
``{labels}``    the training label folder (train only)
``{workdir}``   the training work folder (train only)
``{checkpoint}`` the checkpoint path
``{out}``       the folder to write predictions into (predict only; a fresh temporary
                folder, renamed onto the real one after validation)
``{seed}``      the random seed (train only)
=============== ==================================================================

Example::

    modest-bench train --detector command \
        -o train_cmd='python my_det.py fit {data} {labels} {checkpoint} --seed {seed}' \
        -o predict_cmd='python my_det.py run {data} {split} {checkpoint} {out}' ...
"""

from __future__ import annotations

import os
import shlex
import shutil
import string
import subprocess
from pathlib import Path

from ..dataset import Dataset
from ..errors import ConfigError, ContractError, WorkError
from ..io_utils import check_replaceable, mark_owned, tmp_dir
from .base import validate_prediction_dir

TRAIN_FIELDS = {"data", "split", "frames", "labels", "workdir", "checkpoint", "seed"}
PREDICT_FIELDS = {"data", "split", "frames", "checkpoint", "out"}


def _fields(template: str, allowed: set, option: str) -> None:
    if not isinstance(template, str) or not template.strip():
        raise ConfigError(f"The '{option}' parameter of the command detector must be a non-empty shell "
                          f"template. Got {template!r} instead.")
    try:
        names = {f for _, f, _, _ in string.Formatter().parse(template) if f is not None}
    except ValueError as e:
        raise ConfigError(f"The '{option}' parameter of the command detector is not a valid template: {e}") from None
    bad = sorted(n for n in names if n not in allowed)
    if bad:
        raise ConfigError(f"The '{option}' parameter of the command detector uses unknown placeholder "
                          f"{{{bad[0]}}}; allowed: {', '.join('{' + a + '}' for a in sorted(allowed))}")


def _run(cmd: str, log: Path, what: str, timeout: float | None) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        f.write(f"$ {cmd}\n")
        f.flush()
        try:
            rc = subprocess.run(cmd, shell=True, stdout=f, stderr=subprocess.STDOUT, timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            raise WorkError(f"{what} command timed out after {timeout} s (log: {log})") from None
    if rc != 0:
        tail = log.read_text().strip().splitlines()[-1:] or [""]
        raise WorkError(f"{what} command exited with code {rc}: {tail[0][:200]} (log: {log})")


class CommandDetector:
    """Parameters
    ----------
    train_cmd, predict_cmd : str
        Shell templates (see the module docstring).
    checkpoint : str
        Checkpoint file name inside ``workdir`` (default ``checkpoint``).
    timeout : float or None
        Seconds each command may run.
    """

    name = "command"

    def __init__(self, train_cmd: str = None, predict_cmd: str = None, checkpoint: str = "checkpoint",
                 timeout: float | None = None):
        _fields(train_cmd, TRAIN_FIELDS, "train_cmd")
        _fields(predict_cmd, PREDICT_FIELDS, "predict_cmd")
        if not isinstance(checkpoint, str) or not checkpoint or "/" in checkpoint or checkpoint in (".", ".."):
            raise ConfigError(f"The 'checkpoint' parameter of the command detector must be a file name. "
                              f"Got {checkpoint!r} instead.")
        if timeout is not None and not (isinstance(timeout, (int, float)) and timeout > 0):
            raise ConfigError(f"The 'timeout' parameter of the command detector must be a number > 0. "
                              f"Got {timeout!r} instead.")
        self.train_cmd, self.predict_cmd = train_cmd, predict_cmd
        self.checkpoint, self.timeout = checkpoint, timeout

    def config(self) -> dict:
        return {"train_cmd": self.train_cmd, "predict_cmd": self.predict_cmd, "checkpoint": self.checkpoint}

    def train(self, data, split: str, labels_dir, workdir, seed: int = 0) -> Path:
        ds = Dataset(data)
        ds.split(split)
        labels_dir = Path(labels_dir)
        if not labels_dir.is_dir():
            raise ContractError("label folder is missing", labels_dir)
        workdir = Path(workdir).resolve()
        workdir.mkdir(parents=True, exist_ok=True)
        ckpt = workdir / self.checkpoint
        values = {"data": ds.root.resolve(), "split": split, "frames": (ds.root / "ImageSets" / f"{split}.txt").resolve(),
                  "labels": labels_dir.resolve(), "workdir": workdir, "checkpoint": ckpt, "seed": int(seed)}
        cmd = self.train_cmd.format(**{k: shlex.quote(str(v)) for k, v in values.items()})
        if ckpt.exists():
            ckpt.unlink() if ckpt.is_file() else shutil.rmtree(ckpt)
        _run(cmd, workdir / "train.log", "train", self.timeout)
        if not ckpt.exists():
            raise WorkError(f"train command exited 0 but wrote no checkpoint at {ckpt} (log: {workdir / 'train.log'})")
        return ckpt

    def predict(self, data, split: str, checkpoint, out_dir) -> Path:
        ds = Dataset(data)
        frames = ds.split(split)
        checkpoint = Path(checkpoint)
        if not checkpoint.exists():
            raise ContractError("checkpoint is missing", checkpoint)
        out_dir = Path(out_dir)
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        check_replaceable(out_dir, "output", what="prediction folder")
        tmp = tmp_dir(out_dir)  # a killed run's temporary folder goes on the next run
        log = out_dir.parent / f"{out_dir.name}.predict.log"
        try:
            values = {"data": ds.root.resolve(), "split": split,
                      "frames": (ds.root / "ImageSets" / f"{split}.txt").resolve(),
                      "checkpoint": checkpoint.resolve(), "out": tmp.resolve()}
            cmd = self.predict_cmd.format(**{k: shlex.quote(str(v)) for k, v in values.items()})
            _run(cmd, log, "predict", self.timeout)
            try:
                validate_prediction_dir(tmp, frames)
            except ContractError as e:
                # name the file as the user will look for it, not the temporary folder
                raise WorkError(f"predict command wrote malformed predictions: "
                                f"{str(e).replace(str(tmp), str(out_dir))}") from None
            mark_owned(tmp, "output")
            if check_replaceable(out_dir, "output", what="prediction folder"):
                shutil.rmtree(out_dir)
            os.replace(tmp, out_dir)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return out_dir
