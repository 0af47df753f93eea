"""``openpcdet``: train and run an OpenPCDet model (PointRCNN by default, as in the paper)
on our converted data and any label folder.

What it does, per call (``OPCD`` = ``openpcdet_root``, a checkout with ``tools/train.py``):

1. lays out a KITTI-style dataset under the work folder: ``ImageSets/{train,val,test}.txt``,
   ``training/{velodyne,calib,image_2[,planes]}`` as symlinks into ``DATA/training``, and
   ``training/label_2`` written from the given labels (type set to ``class_name``; the 2D
   box projected from the 3D box when it is all zero, because OpenPCDet derives a
   difficulty from its height; a frame without boxes gets KITTI's ``DontCare`` line, since
   OpenPCDet's info builder cannot read an empty label file);
2. builds the infos and the GT database with OpenPCDet's own ``create_kitti_infos``
   (``python -c "...create_kitti_infos(...)"``, with our folder as data and save path, and
   ``class_names=[class_name]``, instead of ``-m ... create_kitti_infos CFG``, which writes
   into ``OPCD/data/kitti``);
3. writes a model config: ``OPCD/tools/cfgs/kitti_models/<model>.yaml`` resolved with
   OpenPCDet's ``_BASE_CONFIG_`` rule, then single class, ``DATA_PATH``, the paper's
   ``POINT_CLOUD_RANGE`` [0, -40, -3, 90.4, 40, 1], ``NUM_EPOCHS`` (60), GT sampling for the
   class, and for anchor heads one anchor of l w h 2.0 1.0 1.7 m (PointRCNN: the same as
   its box coder's mean size);
4. runs ``python train.py --cfg_file CFG --batch_size B --epochs E --workers W
   --extra_tag TAG --fix_random_seed`` in ``OPCD/tools`` and keeps
   ``OPCD/output/<cfg dirs>/<cfg stem>/TAG/ckpt/checkpoint_epoch_E.pth`` (copied into the
   work folder);
5. predicts with ``python test.py --cfg_file CFG --ckpt CKPT --batch_size B --workers W
   --extra_tag TAG`` and reads ``.../TAG/eval/epoch_N/val/default/result.pkl`` with the
   evaluator's restricted unpickler.

Stock OpenPCDet's KITTI evaluation (run at the end of ``train.py`` and ``test.py``) knows
only the KITTI class names and fails on ``Dynamic`` *after* the checkpoint / ``result.pkl``
are written; the adapter therefore judges a run by those files (the exit code and log are
kept in ``opcd_train.log`` / ``opcd_test.log``). ``class_name="Car"`` avoids that.
OpenPCDet seeds itself (``--fix_random_seed`` = 666); our ``seed`` is recorded only.
It needs CUDA; the tests drive it with a fake executable that honours these commands.

Real use::

    modest-bench selftrain --data DATA --seeds SEEDS --work WORK --detector openpcdet \\
        --openpcdet-root ~/OpenPCDet -o model=pointrcnn -o epochs=60 -o batch_size=4
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..dataset import Dataset
from ..errors import ConfigError, ContractError, WorkError
from ..geometry import labels_to_lidar, project_boxes_2d
from ..io_utils import atomic_path, write_json, write_text
from ..kitti import read_labels
from .base import write_prediction_dir

PAPER_RANGE = (0.0, -40.0, -3.0, 90.4, 40.0, 1.0)
DONTCARE = "DontCare -1 -1 -10 0 0 1 1 -1 -1 -1 -1000 -1000 -1000 -10\n"

INFO_SCRIPT = """\
import sys
from pathlib import Path
import yaml
from easydict import EasyDict
from pcdet.datasets.kitti.kitti_dataset import create_kitti_infos
cfg = EasyDict(yaml.safe_load(open(sys.argv[1])))
root = Path(sys.argv[2])
create_kitti_infos(dataset_cfg=cfg, class_names=[sys.argv[3]], data_path=root, save_path=root,
                   workers=int(sys.argv[4]))
"""


def _yaml():
    try:
        import yaml
    except ImportError:
        raise ConfigError("the 'openpcdet' detector needs PyYAML (pip install pyyaml), as OpenPCDet does") from None
    return yaml


def merge_config(config: dict, new: dict, tools: Path) -> dict:
    """OpenPCDet's ``merge_new_config``: a ``_BASE_CONFIG_`` key (a path relative to
    ``tools``) loads that file into this level first; nested dicts merge, other values
    (lists included) replace."""
    yaml = _yaml()
    if "_BASE_CONFIG_" in new:
        base = tools / new["_BASE_CONFIG_"]
        if not base.is_file():
            raise ConfigError(f"OpenPCDet config {base} (a _BASE_CONFIG_) does not exist")
        config.update(yaml.safe_load(base.read_text()) or {})
    for key, val in new.items():
        if key == "_BASE_CONFIG_":
            continue
        if not isinstance(val, dict):
            config[key] = val
            continue
        if not isinstance(config.get(key), dict):
            config[key] = {}
        merge_config(config[key], val, tools)
    return config


def _tag(path: Path) -> str:
    return "mb_" + hashlib.sha1(str(Path(path).resolve()).encode()).hexdigest()[:12]


def output_dir(root: Path, cfg_file: Path, extra_tag: str) -> Path:
    """Where OpenPCDet's tools put a run: ``ROOT/output/<cfg_file dirs minus the first>/<stem>/<tag>``
    (``EXP_GROUP_PATH = '/'.join(cfg_file.split('/')[1:-1])``)."""
    parts = str(cfg_file).split("/")
    return root / "output" / "/".join(parts[1:-1]) / Path(cfg_file).stem / extra_tag


def result_pkl_path(root: Path, cfg_file: Path, extra_tag: str, ckpt: Path, test_split: str = "val",
                    eval_tag: str = "default") -> Path:
    """``test.py``'s ``result.pkl``: the epoch id is the last number anywhere in the --ckpt string."""
    nums = re.findall(r"\d+", str(ckpt))
    epoch = nums[-1] if nums else "no_number"
    return output_dir(root, cfg_file, extra_tag) / "eval" / f"epoch_{epoch}" / test_split / eval_tag / "result.pkl"


class OpenPCDetDetector:
    """Parameters
    ----------
    openpcdet_root : str
        An OpenPCDet checkout (``tools/train.py``); default ``$OPENPCDET_ROOT``.
    model : str
        Config stem under ``tools/cfgs/kitti_models`` (``pointrcnn``, ``pointpillar``, ``second``),
        or a path to a ``.yaml``.
    python : str
        Interpreter that has ``pcdet`` installed (default: this one).
    epochs, batch_size, workers : int
    point_cloud_range : 6 floats
    anchor_size : 3 floats, l w h metres
    class_name : str
    train_args, test_args : str
        Extra arguments for ``train.py`` / ``test.py`` (split like a shell would).
    timeout : float or None
        Seconds each OpenPCDet command may run.
    """

    name = "openpcdet"

    def __init__(self, openpcdet_root: str | None = None, model: str = "pointrcnn", python: str | None = None,
                 epochs: int = 60, batch_size: int = 4, workers: int = 4, point_cloud_range=PAPER_RANGE,
                 anchor_size=(2.0, 1.0, 1.7), class_name: str = "Dynamic", train_args: str = "",
                 test_args: str = "", timeout: float | None = None):
        root = openpcdet_root or os.environ.get("OPENPCDET_ROOT")
        if not root:
            raise ConfigError("the openpcdet detector needs --openpcdet-root (or -o openpcdet_root=PATH, "
                              "or $OPENPCDET_ROOT): an OpenPCDet checkout")
        self.root = Path(root).expanduser().resolve()
        if not (self.root / "tools" / "train.py").is_file() or not (self.root / "tools" / "test.py").is_file():
            raise ConfigError(f"The 'openpcdet_root' parameter of the openpcdet detector must be an OpenPCDet "
                              f"checkout with tools/train.py and tools/test.py. Got {str(self.root)!r} instead.")
        self.tools = self.root / "tools"
        m = Path(model)
        self.model_cfg = m if m.suffix == ".yaml" else self.tools / "cfgs" / "kitti_models" / f"{model}.yaml"
        if not self.model_cfg.is_file():
            raise ConfigError(f"The 'model' parameter of the openpcdet detector must name a config. "
                              f"{self.model_cfg} does not exist.")
        for name, v in (("epochs", epochs), ("batch_size", batch_size), ("workers", workers)):
            if not (isinstance(v, int) and v >= (0 if name == "workers" else 1)):
                raise ConfigError(f"The '{name}' parameter of the openpcdet detector must be a positive int. "
                                  f"Got {v!r} instead.")
        try:
            pcr = [float(v) for v in point_cloud_range]
            anchor = [float(v) for v in anchor_size]
        except (TypeError, ValueError):
            pcr, anchor = [], []
        if len(pcr) != 6 or not (pcr[3] > pcr[0] and pcr[4] > pcr[1] and pcr[5] > pcr[2]):
            raise ConfigError(f"The 'point_cloud_range' parameter of the openpcdet detector must be 6 numbers "
                              f"x0 y0 z0 x1 y1 z1. Got {point_cloud_range!r} instead.")
        if len(anchor) != 3 or min(anchor) <= 0:
            raise ConfigError(f"The 'anchor_size' parameter of the openpcdet detector must be 3 positive numbers "
                              f"l w h. Got {anchor_size!r} instead.")
        if not isinstance(class_name, str) or not re.fullmatch(r"[A-Za-z_]+", class_name):
            raise ConfigError(f"The 'class_name' parameter of the openpcdet detector must be a word. "
                              f"Got {class_name!r} instead.")
        self.python = python or sys.executable
        self.epochs, self.batch_size, self.workers = epochs, batch_size, workers
        self.pcr, self.anchor, self.class_name = pcr, anchor, class_name
        self.train_args, self.test_args, self.timeout = str(train_args), str(test_args), timeout

    def config(self) -> dict:
        return {"openpcdet_root": str(self.root), "model": str(self.model_cfg), "epochs": self.epochs,
                "batch_size": self.batch_size, "point_cloud_range": self.pcr, "anchor_size": self.anchor,
                "class_name": self.class_name, "train_args": self.train_args, "test_args": self.test_args}

    # ------------------------------------------------------------------ layout
    def layout(self, ds: Dataset, dest: Path, train_frames, val_frames, labels_dir: Path | None) -> Path:
        """Write the KITTI-style folder ``dest`` (see the module docstring). Labels for
        ``train_frames`` come from ``labels_dir``; with ``labels_dir=None`` every frame gets
        only a DontCare line (prediction: no label of ours reaches OpenPCDet)."""
        if dest.exists():
            shutil.rmtree(dest)
        (dest / "training").mkdir(parents=True)
        for kind in ("velodyne", "calib", "image_2", "planes"):
            src = ds.root / "training" / kind
            if src.is_dir():
                os.symlink(src.resolve(), dest / "training" / kind, target_is_directory=True)
            elif kind != "planes":
                raise ContractError(f"{kind}/ is missing (OpenPCDet's KITTI loader reads it)", src)
        write_text(dest / "ImageSets" / "train.txt", "".join(f + "\n" for f in train_frames))
        write_text(dest / "ImageSets" / "val.txt", "".join(f + "\n" for f in val_frames))
        write_text(dest / "ImageSets" / "test.txt", "")  # create_kitti_infos reads it; no testing/ split
        lab_dir = dest / "training" / "label_2"
        lab_dir.mkdir()
        labelled = set(train_frames) if labels_dir is not None else set()
        for f in dict.fromkeys(list(train_frames) + list(val_frames)):
            text = DONTCARE
            if f in labelled:
                text = self._label_text(ds, f, labels_dir) or DONTCARE
            (lab_dir / f"{f}.txt").write_text(text)
        return dest

    def _label_text(self, ds: Dataset, fid: str, labels_dir: Path) -> str:
        lab = read_labels(labels_dir / f"{fid}.txt")
        lab = lab.subset(lab.type != "DontCare").with_type(self.class_name)
        lab.score = None
        if len(lab):
            zero = ~np.any(lab.bbox != 0, axis=1)
            if zero.any():
                try:
                    size = ds.image_size(fid)
                except ContractError:
                    size = None
                if size is not None:
                    calib = ds.calib(fid)
                    lab.bbox[zero] = project_boxes_2d(labels_to_lidar(lab.subset(zero), calib), calib, size)
        return "".join(line + "\n" for line in lab.to_lines())

    # ------------------------------------------------------------------ config
    def write_config(self, path: Path, data_path: Path, use_planes: bool) -> Path:
        yaml = _yaml()
        cfg = merge_config({}, yaml.safe_load(self.model_cfg.read_text()) or {}, self.tools)
        cls = self.class_name
        cfg["CLASS_NAMES"] = [cls]
        dc = cfg.setdefault("DATA_CONFIG", {})
        dc["DATA_PATH"] = str(data_path.resolve())
        dc["POINT_CLOUD_RANGE"] = list(self.pcr)
        for aug in dc.get("DATA_AUGMENTOR", {}).get("AUG_CONFIG_LIST", []) or []:
            if aug.get("NAME") == "gt_sampling":
                aug["USE_ROAD_PLANE"] = bool(use_planes) and bool(aug.get("USE_ROAD_PLANE", False))
                prep = aug.setdefault("PREPARE", {})
                prep["filter_by_min_points"] = [f"{cls}:5"]
                # our labels carry no KITTI difficulty; keep every box
                prep.pop("filter_by_difficulty", None)
                groups = aug.get("SAMPLE_GROUPS") or [f"{cls}:15"]
                aug["SAMPLE_GROUPS"] = [f"{cls}:{str(groups[0]).split(':')[-1]}"]
        cfg.setdefault("OPTIMIZATION", {})["NUM_EPOCHS"] = self.epochs
        model = cfg.get("MODEL", {})
        head = model.get("DENSE_HEAD") or {}
        if head.get("ANCHOR_GENERATOR_CONFIG"):
            first = copy.deepcopy(head["ANCHOR_GENERATOR_CONFIG"][0])
            first.update({"class_name": cls, "anchor_sizes": [list(self.anchor)]})
            head["ANCHOR_GENERATOR_CONFIG"] = [first]
        for part in ("POINT_HEAD", "DENSE_HEAD"):
            coder = ((model.get(part) or {}).get("TARGET_CONFIG") or {}).get("BOX_CODER_CONFIG") or {}
            if "mean_size" in coder:
                coder["mean_size"] = [list(self.anchor)]
        with atomic_path(path, suffix=".yaml") as tmp:
            tmp.write_text("# written by modest-bench (detectors/openpcdet.py)\n" + yaml.safe_dump(cfg, sort_keys=False))
        return path

    # ------------------------------------------------------------------ running
    def _run(self, args, log: Path, what: str) -> int:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(self.root) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        with open(log, "a") as f:
            f.write(f"$ (cd {self.tools}) {' '.join(map(str, args))}\n")
            f.flush()
            try:
                rc = subprocess.run([str(a) for a in args], cwd=self.tools, env=env, stdout=f,
                                    stderr=subprocess.STDOUT, timeout=self.timeout).returncode
            except subprocess.TimeoutExpired:
                raise WorkError(f"OpenPCDet {what} timed out after {self.timeout} s (log: {log})") from None
            except OSError as e:
                raise ConfigError(f"cannot run {args[0]!r} for OpenPCDet {what}: {e}") from None
            f.write(f"[exit code {rc}]\n")
        return rc

    def _infos(self, dest: Path, log: Path) -> None:
        dataset_cfg = self.tools / "cfgs" / "dataset_configs" / "kitti_dataset.yaml"
        rc = self._run([self.python, "-c", INFO_SCRIPT, dataset_cfg, dest, self.class_name, max(1, self.workers)],
                       log, "create_kitti_infos")
        missing = [n for n in ("kitti_infos_train.pkl", "kitti_infos_val.pkl") if not (dest / n).is_file()]
        if rc != 0 or missing:
            raise WorkError(f"OpenPCDet create_kitti_infos failed (exit code {rc}"
                            + (f", missing {missing[0]}" if missing else "") + f"; log: {log})")

    def train(self, data, split: str, labels_dir, workdir, seed: int = 0) -> Path:
        """Returns ``workdir/checkpoint_epoch_E.pth`` (beside it: ``openpcdet.json``, the config)."""
        ds = Dataset(data)
        frames = ds.split(split)
        labels_dir = Path(labels_dir)
        if not labels_dir.is_dir():
            raise ContractError("label folder is missing", labels_dir)
        workdir = Path(workdir).resolve()
        workdir.mkdir(parents=True, exist_ok=True)
        dest = workdir / "opcd_data"
        # OpenPCDet evaluates the last epoch at the end of train.py; one frame keeps that short
        self.layout(ds, dest, frames, frames[:1], labels_dir)
        log = workdir / "opcd_train.log"
        log.write_text("")
        self._infos(dest, log)
        cfg = self.write_config(workdir / "opcd_cfg" / f"{self.model_cfg.stem}_modest.yaml", dest,
                                use_planes=(ds.root / "training" / "planes").is_dir())
        tag = _tag(workdir)
        out = output_dir(self.root, cfg, tag)
        want = out / "ckpt" / f"checkpoint_epoch_{self.epochs}.pth"
        if want.exists():
            want.unlink()
        started = time.time()
        rc = self._run([self.python, "train.py", "--cfg_file", cfg, "--batch_size", self.batch_size, "--epochs",
                        self.epochs, "--workers", self.workers, "--extra_tag", tag, "--fix_random_seed",
                        *self.train_args.split()], log, "train.py")
        if not want.is_file() or want.stat().st_mtime < started - 1:
            raise WorkError(f"OpenPCDet train.py (exit code {rc}) wrote no {want} (log: {log})")
        ckpt = workdir / want.name
        with atomic_path(ckpt, suffix=".pth") as tmp:
            shutil.copyfile(want, tmp)
        write_json(workdir / "openpcdet.json", {"cfg_file": str(cfg), "extra_tag": tag, "openpcdet_output": str(out),
                                                "train_exit_code": rc, "seed_recorded": int(seed),
                                                "config": self.config()})
        return ckpt

    def predict(self, data, split: str, checkpoint, out_dir) -> Path:
        ds = Dataset(data)
        frames = ds.split(split)
        ckpt = Path(checkpoint).resolve()
        meta_path = ckpt.parent / "openpcdet.json"
        if not ckpt.is_file():
            raise ContractError("checkpoint is missing", ckpt)
        if not meta_path.is_file():
            raise ContractError("not an openpcdet checkpoint (no openpcdet.json beside it)", ckpt)
        meta = json.loads(meta_path.read_text())
        out_dir = Path(out_dir)
        work = out_dir.parent / f".{out_dir.name}.openpcdet"
        work.mkdir(parents=True, exist_ok=True)
        work = work.resolve()
        dest = self.layout(ds, work / "opcd_data", frames[:1], frames, None)
        log = work / "opcd_test.log"
        log.write_text("")
        self._infos(dest, log)
        yaml = _yaml()
        cfg = yaml.safe_load(Path(meta["cfg_file"]).read_text())
        cfg["DATA_CONFIG"]["DATA_PATH"] = str(dest)
        cfg_file = work / "opcd_cfg" / Path(meta["cfg_file"]).name
        with atomic_path(cfg_file, suffix=".yaml") as tmp:
            tmp.write_text(yaml.safe_dump(cfg, sort_keys=False))
        tag = _tag(work)
        test_split = (cfg["DATA_CONFIG"].get("DATA_SPLIT") or {}).get("test", "val")
        result = result_pkl_path(self.root, cfg_file, tag, ckpt, test_split)
        if result.exists():
            result.unlink()
        started = time.time()
        rc = self._run([self.python, "test.py", "--cfg_file", cfg_file, "--ckpt", ckpt, "--batch_size",
                        self.batch_size, "--workers", self.workers, "--extra_tag", tag, *self.test_args.split()],
                       log, "test.py")
        if not result.is_file() or result.stat().st_mtime < started - 1:
            raise WorkError(f"OpenPCDet test.py (exit code {rc}) wrote no {result} (log: {log})")
        from ..evaluation import load_result_pkl

        preds = load_result_pkl(result, frames)
        for fid, lab in preds.items():
            preds[fid] = lab.with_type("Dynamic")
            if preds[fid].score is None:
                raise ContractError(f"frame {fid}: result.pkl has no scores", result)
        write_prediction_dir(out_dir, preds, frames)
        shutil.rmtree(work, ignore_errors=True)
        return out_dir
