"""``openpcdet``: train and run an OpenPCDet model (PointRCNN by default, as in the paper)
on our converted data and any label folder, with the MODEST authors' settings.

What it does, per call (``OPCD`` = ``openpcdet_root``, a checkout with ``tools/train.py``):

1. lays out the OpenPCDet view of DATA under the work folder
   (:mod:`modest_bench.converters.openpcdet_view`: ImageSets, links into
   ``DATA/training``, ``testing/``, a road plane for every frame) with ``label_2`` written
   from the given labels (type set to ``class_name``; the 2D box projected from the 3D box
   when it is all zero, because OpenPCDet derives a difficulty from its height; a frame
   without boxes gets KITTI's ``DontCare`` line, since upstream's info builder cannot read
   an empty label file);
2. builds the infos and the GT database with OpenPCDet's own ``create_kitti_infos``
   (called as a function with our folder as data and save path and
   ``class_names=[class_name]``; ``python -m ... create_kitti_infos CFG`` would write into
   ``OPCD/data/kitti``);
3. writes a model config: ``OPCD/tools/cfgs/kitti_models/<model>.yaml`` resolved with
   OpenPCDet's ``_BASE_CONFIG_`` rule, then what the authors' fork changes in it for
   Lyft / nuScenes (``AUTHORS``: single class, ``POINT_CLOUD_RANGE`` [0, -40, -3, 90.4,
   40, 1], epochs 60 / 80, 12,288 / 6,144 sampled points, 40 GT samples, no difficulty
   filter; PointRCNN keeps OpenPCDet's mean sizes as theirs does; anchor heads get their
   Dynamic anchor); road-plane GT sampling only when every frame has a plane;
4. runs ``train.py --cfg_file CFG [--batch_size B] --epochs E --workers W --extra_tag TAG
   --fix_random_seed --merge_all_iters_to_one_epoch`` in ``OPCD/tools`` (as the authors'
   scripts do) through ``python -c BOOT``: ``BOOT`` makes ``sample_points`` repeat a scan
   that holds fewer points than asked for, as the authors' fork does, then runs the tool
   unchanged; keeps ``OPCD/output/<cfg dirs>/<cfg stem>/TAG/ckpt/checkpoint_epoch_E.pth``
   (copied into the work folder);
5. predicts with ``test.py --cfg_file CFG --ckpt CKPT [--batch_size B] --workers W
   --extra_tag TAG`` (same boot) and reads ``.../TAG/eval/epoch_N/val/default/result.pkl``
   with the evaluator's restricted unpickler.

Stock OpenPCDet's KITTI evaluation (run at the end of ``train.py`` and ``test.py``) knows
only the KITTI class names and fails on ``Dynamic`` *after* the checkpoint / ``result.pkl``
are written; the adapter therefore judges a run by those files (the exit code and log are
kept in ``opcd_train.log`` / ``opcd_test.log``). ``class_name="Car"`` avoids that.
OpenPCDet seeds itself (``--fix_random_seed`` = 666); our ``seed`` is recorded only.
Training needs CUDA; the tests run everything before it on OpenPCDet's own code.

Real use::

    modest-bench selftrain --data DATA --seeds SEEDS --work WORK --detector openpcdet \\
        --openpcdet-root ~/OpenPCDet [-o epochs=60 -o batch_size=8]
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

#: what the authors' fork trains PointRCNN with (downstream/OpenPCDet/tools/cfgs/
#: {lyft,nuscenes_boston}_models/pointrcnn_dynamic_obj.yaml), by DATA's source; the rest
#: of their config is OpenPCDet's kitti_models/pointrcnn.yaml
AUTHORS = {
    "lyft": {"epochs": 60, "num_points": 12288, "min_points": ["Dynamic:5"]},
    # their nuScenes filter names classes their labels do not have: it filters nothing
    "nuscenes": {"epochs": 80, "num_points": 6144, "min_points": ["Car:5", "Pedestrian:5"]},
}
AUTHORS_SAMPLE_GROUP = 40
#: the authors' single anchor for anchor heads (lyft_models/{pointpillar,second}_dynamic_obj.yaml)
AUTHORS_ANCHOR = {"anchor_sizes": [[2.0, 1.0, 1.7]], "anchor_bottom_heights": [-1.6],
                  "matched_threshold": 0.5, "unmatched_threshold": 0.35}

# OpenPCDet's kitti_dataset.py imports ``Path`` only under ``if __name__ == '__main__'``
# and create_groundtruth_database uses it, so a caller of create_kitti_infos provides it
INFO_SCRIPT = """\
import sys
from pathlib import Path
import yaml
from easydict import EasyDict
import pcdet.datasets.kitti.kitti_dataset as kitti_dataset
kitti_dataset.Path = Path
cfg = EasyDict(yaml.safe_load(open(sys.argv[1])))
root = Path(sys.argv[2])
kitti_dataset.create_kitti_infos(dataset_cfg=cfg, class_names=[sys.argv[3]], data_path=root, save_path=root,
                                 workers=int(sys.argv[4]))
"""

# Upstream's sample_points draws the missing points without replacement from the scan,
# so it fails when a scan holds fewer than half of NUM_POINTS (sparse scans in the
# camera view); the authors' fork repeats the whole scan until enough. Prepended to
# train.py / test.py, before any dataset is built (dataloader workers fork after it).
SPARSE_SAMPLING = """\
import functools
import numpy as np
from pcdet.datasets.processor.data_processor import DataProcessor
_own_sample_points = DataProcessor.sample_points
def _sample_points(self, data_dict=None, config=None):
    if data_dict is None:
        return functools.partial(_sample_points, self, config=config)
    n, points = config.NUM_POINTS[self.mode], data_dict['points']
    if n == -1 or n <= len(points) or len(points) == 0:
        return _own_sample_points(self, data_dict=data_dict, config=config)
    choice = np.arange(len(points))
    while len(choice) < n:
        extra = np.random.choice(len(points), min(len(points), n - len(choice)), replace=False)
        choice = np.concatenate((choice, extra))
    np.random.shuffle(choice)
    data_dict['points'] = points[choice]
    return data_dict
DataProcessor.sample_points = _sample_points
"""
RUN_TOOL = """\
import runpy, sys
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name='__main__')
"""
BOOT = SPARSE_SAMPLING + RUN_TOOL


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
    epochs : int or None
        None: the authors' (60 Lyft, 80 nuScenes).
    batch_size : int or None
        ``train.py --batch_size`` (all GPUs together); None: the config's ``BATCH_SIZE_PER_GPU`` (2).
    num_points : int or None
        PointRCNN's ``sample_points``; None: the authors' (12,288 Lyft, 6,144 nuScenes).
    sample_group : int
        GT-sampling objects per scene (the authors': 40).
    workers : int
    point_cloud_range : 6 floats
    anchor_size : 3 floats, l w h metres (anchor heads only; the authors' 2.0 1.0 1.7)
    class_name : str
    train_args, test_args : str
        Extra arguments for ``train.py`` / ``test.py`` (split like a shell would).
    timeout : float or None
        Seconds each OpenPCDet command may run.
    """

    name = "openpcdet"

    def __init__(self, openpcdet_root: str | None = None, model: str = "pointrcnn", python: str | None = None,
                 epochs: int | None = None, batch_size: int | None = None, num_points: int | None = None,
                 sample_group: int = AUTHORS_SAMPLE_GROUP, workers: int = 4, point_cloud_range=PAPER_RANGE,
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
        for name, v, low, optional in (("epochs", epochs, 1, True), ("batch_size", batch_size, 1, True),
                                       ("num_points", num_points, 1, True), ("sample_group", sample_group, 0, False),
                                       ("workers", workers, 0, False)):
            if (v is None and optional) or (isinstance(v, int) and not isinstance(v, bool) and v >= low):
                continue
            raise ConfigError(f"The '{name}' parameter of the openpcdet detector must be an int >= {low}"
                              + (" or None" if optional else "") + f". Got {v!r} instead.")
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
        self.epochs, self.batch_size, self.num_points, self.workers = epochs, batch_size, num_points, workers
        self.sample_group = sample_group
        self.pcr, self.anchor, self.class_name = pcr, anchor, class_name
        self.train_args, self.test_args, self.timeout = str(train_args), str(test_args), timeout

    def config(self) -> dict:
        return {"openpcdet_root": str(self.root), "model": str(self.model_cfg), "epochs": self.epochs,
                "batch_size": self.batch_size, "num_points": self.num_points, "sample_group": self.sample_group,
                "point_cloud_range": self.pcr, "anchor_size": self.anchor, "class_name": self.class_name,
                "train_args": self.train_args, "test_args": self.test_args}

    def authors(self, ds: Dataset) -> dict:
        """The authors' settings for DATA's source (Lyft's for any other source)."""
        return AUTHORS.get(str(ds.meta.get("source", "lyft")), AUTHORS["lyft"])

    def resolved_epochs(self, ds: Dataset) -> int:
        return self.epochs if self.epochs is not None else self.authors(ds)["epochs"]

    # ------------------------------------------------------------------ layout
    def layout(self, ds: Dataset, dest: Path, train_frames, val_frames, labels_dir: Path | None) -> Path:
        """Write the KITTI-style folder ``dest``: the OpenPCDet view of DATA
        (:func:`modest_bench.converters.openpcdet_view.write_view`) with ``label_2`` from
        ``labels_dir`` for ``train_frames``; with ``labels_dir=None`` every frame gets only
        a DontCare line (prediction: no label of ours reaches OpenPCDet)."""
        from ..converters.openpcdet_view import write_view

        for kind in ("velodyne", "calib", "image_2"):
            if not (ds.root / "training" / kind).is_dir():
                raise ContractError(f"{kind}/ is missing (OpenPCDet's KITTI loader reads it)", ds.root / "training" / kind)
        if dest.exists():
            shutil.rmtree(dest)
        labelled = set(train_frames) if labels_dir is not None else set()
        write_view(ds.root, {"train": list(train_frames), "val": list(val_frames), "test": []}, dest,
                   label_text=lambda f: self._label_text(ds, f, labels_dir) if f in labelled else "")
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
    def write_config(self, path: Path, data_path: Path, use_planes: bool, ds: Dataset | None = None) -> Path:
        """The model config: OpenPCDet's ``kitti_models/<model>.yaml`` (``_BASE_CONFIG_``
        resolved) with what the authors changed for Dynamic objects on Lyft / nuScenes."""
        yaml = _yaml()
        authors = self.authors(ds) if ds is not None else AUTHORS["lyft"]
        cfg = merge_config({}, yaml.safe_load(self.model_cfg.read_text()) or {}, self.tools)
        cls = self.class_name
        cfg["CLASS_NAMES"] = [cls]
        dc = cfg.setdefault("DATA_CONFIG", {})
        dc.pop("CONSTANT_REFLEX", None)  # the fork's KITTI-only intensity override; not in their Lyft config
        dc["DATA_PATH"] = str(data_path.resolve())
        dc["POINT_CLOUD_RANGE"] = list(self.pcr)
        for aug in dc.get("DATA_AUGMENTOR", {}).get("AUG_CONFIG_LIST", []) or []:
            if aug.get("NAME") == "gt_sampling":
                aug["USE_ROAD_PLANE"] = bool(use_planes) and bool(aug.get("USE_ROAD_PLANE", False))
                aug["PREPARE"] = {"filter_by_min_points": [m.replace("Dynamic", cls) for m in authors["min_points"]],
                                  "filter_by_difficulty": []}  # our labels carry no KITTI difficulty
                aug["SAMPLE_GROUPS"] = [f"{cls}:{self.sample_group}"]
        for proc in dc.get("DATA_PROCESSOR", []) or []:
            if proc.get("NAME") == "sample_points":
                n = self.num_points if self.num_points is not None else authors["num_points"]
                proc["NUM_POINTS"] = {"train": n, "test": n}
        cfg.setdefault("OPTIMIZATION", {})["NUM_EPOCHS"] = self.epochs if self.epochs is not None else authors["epochs"]
        model = cfg.get("MODEL", {})
        head = model.get("DENSE_HEAD") or {}
        if head.get("ANCHOR_GENERATOR_CONFIG"):
            first = copy.deepcopy(head["ANCHOR_GENERATOR_CONFIG"][0])
            first.update(copy.deepcopy(AUTHORS_ANCHOR))
            first.update({"class_name": cls, "anchor_sizes": [list(self.anchor)]})
            head["ANCHOR_GENERATOR_CONFIG"] = [first]
        with atomic_path(path, suffix=".yaml") as tmp:
            tmp.write_text("# written by modest-bench (detectors/openpcdet.py)\n" + yaml.safe_dump(cfg, sort_keys=False))
        return path

    # ------------------------------------------------------------------ running
    def _run(self, args, log: Path, what: str) -> int:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(self.root) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        with open(log, "a") as f:
            shown = ["<modest-bench boot: sparse-scan sampling, then run>" if a == BOOT else str(a) for a in args]
            f.write(f"$ (cd {self.tools}) {' '.join(shown)}\n")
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
        missing = [n for n in ("kitti_infos_train.pkl", "kitti_infos_val.pkl", "kitti_dbinfos_train.pkl")
                   if not (dest / n).is_file()]
        if rc != 0 or missing:
            raise WorkError(f"OpenPCDet create_kitti_infos failed (exit code {rc}"
                            + (f", missing {missing[0]}" if missing else "") + f"; log: {log})")

    def _batch_args(self) -> list:
        return ["--batch_size", self.batch_size] if self.batch_size is not None else []

    def prepare_training(self, data, split: str, labels_dir, workdir) -> dict:
        """Everything before ``train.py``: layout, infos + GT database, config. Returns
        ``{"dataset", "data", "cfg", "tag", "epochs", "argv"}`` (``argv``: train.py's arguments)."""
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
        from ..converters.openpcdet_view import planes_complete

        cfg = self.write_config(workdir / "opcd_cfg" / f"{self.model_cfg.stem}_modest.yaml", dest,
                                use_planes=planes_complete(dest), ds=ds)
        tag, epochs = _tag(workdir), self.resolved_epochs(ds)
        argv = ["train.py", "--cfg_file", cfg, *self._batch_args(), "--epochs", epochs, "--workers", self.workers,
                "--extra_tag", tag, "--fix_random_seed", "--merge_all_iters_to_one_epoch", *self.train_args.split()]
        return {"dataset": ds, "data": dest, "cfg": cfg, "tag": tag, "epochs": epochs, "argv": argv, "log": log}

    def train(self, data, split: str, labels_dir, workdir, seed: int = 0) -> Path:
        """Returns ``workdir/checkpoint_epoch_E.pth`` (beside it: ``openpcdet.json``, the config)."""
        workdir = Path(workdir).resolve()
        prep = self.prepare_training(data, split, labels_dir, workdir)
        out = output_dir(self.root, prep["cfg"], prep["tag"])
        want = out / "ckpt" / f"checkpoint_epoch_{prep['epochs']}.pth"
        if want.exists():
            want.unlink()
        started = time.time()
        rc = self._run([self.python, "-c", BOOT, *prep["argv"]], prep["log"], "train.py")
        if not want.is_file() or want.stat().st_mtime < started - 1:
            raise WorkError(f"OpenPCDet train.py (exit code {rc}) wrote no {want} (log: {prep['log']})")
        ckpt = workdir / want.name
        with atomic_path(ckpt, suffix=".pth") as tmp:
            shutil.copyfile(want, tmp)
        write_json(workdir / "openpcdet.json", {"cfg_file": str(prep["cfg"]), "extra_tag": prep["tag"],
                                                "openpcdet_output": str(out), "train_exit_code": rc,
                                                "seed_recorded": int(seed), "config": self.config()})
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
        rc = self._run([self.python, "-c", BOOT, "test.py", "--cfg_file", cfg_file, "--ckpt", ckpt,
                        *self._batch_args(), "--workers", self.workers, "--extra_tag", tag, *self.test_args.split()],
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
