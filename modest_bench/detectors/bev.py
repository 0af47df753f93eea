"""``bev``: the built-in single-class detector, small enough to train on a CPU in minutes.

Points -> BEV grid (height-slice counts, column count, top height) -> strided CNN with
one upsampling stage -> CenterPoint head (Gaussian heatmap with focal loss, sub-cell
offset, z, log size, sin/cos yaw) -> max-pool peaks -> rotated BEV NMS -> scores in
[0, 1]. Seeded and deterministic on CPU: same data, labels, options and seed give the
same checkpoint and the same predictions (for the same thread count).

torch is imported only here (``pip install 'modest-bench[detector]'``).
"""

from __future__ import annotations

import io
import json
import math
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..dataset import Dataset
from ..errors import ConfigError, ContractError, DataError, check_param
from ..converters import fov
from ..geometry import labels_to_lidar, lidar_to_labels
from ..io_utils import write_bytes, write_json
from ..kitti import read_labels
from .base import rotated_nms, write_prediction_dir
from . import bev_refine
from .bev_data import (HEADINGS, Grid, aug_matrix, augment, bev_features, decode, fov_mask, make_targets,
                       object_database, paste_objects, size_group)

CHECKPOINT_FORMAT = "modest-bench-bev"
CHECKPOINT_VERSION = 1
OWNER = "the bev detector"


def _import_torch():
    try:
        import torch
    except ImportError:
        raise ConfigError("the 'bev' detector needs PyTorch: pip install 'modest-bench[detector]'") from None
    return torch


DEVICES = ("auto", "cpu", "cuda")
#: which boxes are in view (:attr:`BEVDetector.fov_rule`)
FOV_RULES = fov.VIEW_RULES


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a CUDA device, else ``cpu``; ``cuda`` without one
    is a :class:`ConfigError`. Without torch installed, ``auto`` is ``cpu``."""
    if device == "cpu":
        return "cpu"
    try:
        import torch
    except ImportError:
        if device == "auto":
            return "cpu"
        raise ConfigError("the 'bev' detector needs PyTorch: pip install 'modest-bench[detector]'") from None
    has_cuda = bool(torch.cuda.is_available())
    if device == "cuda" and not has_cuda:
        raise ConfigError("The 'device' parameter of the bev detector is 'cuda' but torch sees no CUDA device "
                          "(use -o device=cpu or device=auto)")
    return "cuda" if has_cuda else "cpu"


@contextmanager
def _torch_state(torch, threads: int, device: str = "cpu"):
    """Fixed thread count and deterministic kernels for the duration; restored after.

    On CUDA some kernels have no deterministic variant (and cuBLAS needs an environment
    variable set before start-up): there they warn instead of failing, and runs may differ
    in the last bits. On CPU runs are bit-identical.
    """
    old_threads = torch.get_num_threads()
    old_det = torch.are_deterministic_algorithms_enabled()
    old_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True, warn_only=device != "cpu")
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        torch.use_deterministic_algorithms(old_det, warn_only=old_warn)


def _pair(name, value):
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"The '{name}' parameter of {OWNER} must be a pair of numbers. "
                          f"Got {value!r} instead.") from None
    return (lo, hi)


class BEVDetector:
    """The built-in detector. All options are keyword arguments (``-o key=value`` on the CLI).

    Parameters
    ----------
    epochs : int
        Passes over the training frames.
    batch_size : int
    lr : float
        Peak learning rate of the one-cycle schedule (AdamW).
    weight_decay : float
    cell : float
        BEV cell size, metres.
    stride : int
        Input cells per head cell (the head predicts at ``cell * stride``).
    x_range, y_range, z_range : pair of float
        Grid extent in the LiDAR frame, metres.
    z_slices : int
        Height slices of the point-count channels.
    widths : triple of int
        Channel widths of the CNN stages.
    threads : int
        torch CPU threads (fixed, for determinism).
    augment : bool
        Random flip about x, global rotation (``rot_range`` rad) and scaling (``scale_range``).
    score_threshold, nms_iou, max_objects :
        Decoding: minimum peak score, rotated BEV NMS IoU, peaks kept per frame.
    fov_filter : bool
        Keep only boxes in the front camera's view (where labels exist, ``fov_rule``), and
        ignore the loss outside that view.
    fov_rule : str
        Which boxes are in view: ``label_2`` (default), the rule the data's ``label_2`` kept
        its boxes by (``label_2_rule`` in ``meta.json``; ``centre`` when it names none), so
        the detector answers for every object the benchmark holds; or one of
        :data:`~modest_bench.converters.fov.RULES`. With ``centre`` (the seeds' and
        pseudo-labels' rule) the objects at the image's edge whose centre lies outside it,
        15 % of the demo world's test objects at 0-30 m, can never be found.
    gt_sampling : int
        OpenPCDet's ``gt_sampling`` (the authors' PointRCNN config: ``Dynamic:40``): each
        training scene is filled up to this many objects with labelled objects of other
        frames and their points, where they were seen, those that overlap none
        (:func:`~.bev_data.paste_objects`); 0 (default): off. On the demo world it did not pay
        (three rounds from the same seeds, AP_BEV @ 0.25 0-80 m: 40: R0 38.4, R1 42.5; 15:
        R0 40.3, R1 45.0; off: R0 41.6, R1 45.0).
    min_radius : int
        Smallest heatmap Gaussian radius, head cells.
    small_area : float
        Boxes with a smaller footprint (m^2; people, bicycles) get their own heatmap
        (:func:`~.bev_data.make_targets`); 0: one heatmap for every box.
    reg_radius : int
        Head cells around each box's centre cell that also learn its box (0: the centre
        cell only; :func:`~.bev_data.make_targets`).
    heading : str
        ``axis`` (default): the head learns each box's yaw modulo pi, the direction of its
        length, which is all its footprint and every AP depend on; ``signed``: the yaw with
        its front, which seeds do not know (:func:`~.bev_data.make_targets`). A checkpoint
        decodes as it was trained (older ones: ``signed``).
    refine, refine_frames : bool, int
        The second stage (:mod:`.bev_refine`): each box's bottom and top refitted from the
        points in and around it, by a ridge regression fitted after training on the
        network's proposals on up to ``refine_frames`` training frames.
    refine_on_ground : bool
        The second stage puts each box's bottom on the ground under it (the fitted top
        stays); False: the fitted bottom (:func:`~.bev_refine.refine`).
    refine_extents : bool
        The second stage also refits each box's length and width from its proposal's and
        its inner returns' extent along its axes, one ridge fit per footprint group
        (:func:`~.bev_refine.fit_extents`), fitted like its ends. The network's sizes run
        larger than its labels' near the car (0.04-0.3 m, every round), and in self-training
        those errors compound; the fit calibrates them against the labels every round.
    extent_floor : bool
        With ``refine_extents``: no box ends shorter or narrower than its inner returns'
        extent along that axis (:func:`~.bev_refine.refine_extents`). The fit hands its
        labels' shortness on, so without the floor the boxes shorten round after round.
    contain : bool
        The second stage moves each box, by the least distance along its axes, to hold its
        inner returns (:func:`~.bev_refine.contain`). Without it the near boxes' centres
        drift away from the sensor round after round (bench preset, 0-30 m, across the
        width: -0.01 m at R0, +0.20 m at R10), the side they show outside them. Off by
        default: it lifts every single model (supervised, bench preset, AP_BEV @ 0.25 75.6
        -> 76.5), but over the demo world's ten rounds its IoU 0.5 falls below R0 (R10 19.1
        / 14.5 against R0 21.0 / 17.2; off: 20.7 / 16.6 against 19.9 / 16.7).
    recentre : bool
        The second stage moves each small box (footprint under ``small_area``) onto its
        returns (:func:`~.bev_refine.recentre`), then NMS among them again: a 1 m head cell places a
        0.6 m pedestrian's centre too coarsely for IoU 0.25. Off by default (see the README
        for what it measured).
    small_peak_kernel : int
        The window (cells, odd) over which a cell of the small heatmap must be the maximum to
        be a candidate; 1 makes every cell above ``score_threshold`` one, left to NMS. Two
        people a metre apart are one 3x3 peak on the 1 m head cells; vehicles keep 3.
    device : str
        ``auto`` (CUDA when torch sees one, else CPU), ``cpu`` or ``cuda``. CPU runs are
        bit-reproducible; CUDA runs are seeded but may differ in the last bits.
    progress : bool
        Show tqdm bars.
    """

    name = "bev"
    #: predictions below this score do not become pseudo-labels in self-training, and for
    #: footprints under 1.5 m^2 (the second heatmap, normalised by its own peaks, so its scores
    #: run lower) below the second. Measured on the demo world from one R0 (AP_BEV / AP_3D
    #: @ 0.25 and @ 0.5 at R3; labels: pseudo-label precision / recall at BEV IoU 0.25 in R1):
    #: 0.3 for both: 38.0 / 33.5 and 11.6 / 8.4, labels 59.8 / 40.3, and more of the labels'
    #: far false positives every round (50-80 m precision 48 -> 36 % by R3); 0.4 for both:
    #: 40.0 / 35.9 and 15.5 / 12.8, labels 74.2 / 29.7, but cyclists' max recall 54 -> 39 %
    #: (small labels 284 -> 22).
    pseudo_label_min_score = 0.4
    pseudo_label_min_score_small = 0.3
    #: the floors pick R1's labels; from R2 on each depth band and footprint group keeps at
    #: least R1's count (:class:`~modest_bench.rounds.PseudoLabels`). A detector trained on a
    #: round's labels learns the objects they miss as background and scores them lower, so
    #: fixed floors hand on fewer labels every round, the far ones first (demo, R1 -> R10:
    #: 1,086 -> 609, recall at 50-80 m 12.2 -> 1.0 %). Keeping the seeds' count instead
    #: (quota_round 0) keeps their precision too (58-60 % against R1's 70 %).
    pseudo_label_quota_round = 1
    #: small footprints lower than this (m) are no pseudo-labels
    #: (:func:`~modest_bench.reference.pseudo_labels.filter_pseudo_labels`): the PP score keeps
    #: the clutter of the day, which this detector's small heatmap otherwise learns round by
    #: round. Demo world, from one R0, R3 (AP_BEV / AP_3D @ 0.25 and @ 0.5; labels' precision /
    #: recall at BEV IoU 0.25): without it 41.4 / 37.6 and 18.5 / 14.7, labels 69.8 / 31.6;
    #: 1.2: 44.1 / 41.0 and 20.1 / 15.5, labels 76.8 / 31.7 (small false labels at 0-30 m in
    #: R2: 63 -> 17, small true ones 20 -> 24).
    pseudo_label_min_height_small = 1.2
    #: far car-wide pseudo-labels shorter than the near ones' median length get that length,
    #: their nearer end kept (:func:`~modest_bench.reference.pseudo_labels.apply_length_prior`):
    #: a far car shows the LiDAR its near face, its seed is fitted short and this detector
    #: learns and hands on short far boxes, which miss IoU 0.5. Off: it gains up to R4 at IoU
    #: 0.25 and up to R9 at 0.5, and loses by R10. Demo world, from one R0 (AP_BEV / AP_3D
    #: 0-80 m @ 0.25 and @ 0.5): R3 without it 45.4 / 41.8 and 21.1 / 16.9, with it 47.1 /
    #: 42.0 and 27.5 / 23.4; R10 without 49.1 / 45.7 and 20.7 / 16.6, with 44.2 / 40.7 and
    #: 21.1 / 16.3 (0-30 m @ 0.5 52.1 at R2 -> 30.6: the near boxes' centres drift; cyclists'
    #: max recall 40.1).
    pseudo_label_length_prior = False

    def __init__(self, epochs: int = 8, batch_size: int = 4, lr: float = 3e-3, weight_decay: float = 1e-4,
                 cell: float = 0.5, stride: int = 2, x_range=(0.0, 84.0), y_range=(-48.0, 48.0),
                 z_range=(-3.0, 1.0), z_slices: int = 4, widths=(16, 24, 48), threads: int = 2,
                 augment: bool = True, rot_range: float = math.pi / 12, scale_range=(0.95, 1.05),
                 score_threshold: float = 0.05, nms_iou: float = 0.1, max_objects: int = 100,
                 fov_filter: bool = True, fov_rule: str = "label_2", gt_sampling: int = 0, min_radius: int = 1, reg_radius: int = 1, small_area: float = 1.5,
                 heading: str = "axis",
                 refine: bool = True, refine_frames: int = 120, refine_on_ground: bool = True,
                 refine_extents: bool = True, extent_floor: bool = True, contain: bool = False,
                 recentre: bool = False, small_peak_kernel: int = 3,
                 device: str = "auto", progress: bool = True):
        check_param("epochs", epochs, isinstance(epochs, int) and epochs >= 1, "an int >= 1", OWNER)
        check_param("batch_size", batch_size, isinstance(batch_size, int) and batch_size >= 1, "an int >= 1", OWNER)
        check_param("lr", lr, isinstance(lr, (int, float)) and lr > 0, "a float in (0, inf)", OWNER)
        check_param("weight_decay", weight_decay, isinstance(weight_decay, (int, float)) and weight_decay >= 0,
                    "a float in [0, inf)", OWNER)
        check_param("threads", threads, isinstance(threads, int) and threads >= 1, "an int >= 1", OWNER)
        check_param("score_threshold", score_threshold,
                    isinstance(score_threshold, (int, float)) and 0 <= score_threshold < 1, "a float in [0, 1)", OWNER)
        check_param("nms_iou", nms_iou, isinstance(nms_iou, (int, float)) and 0 < nms_iou <= 1, "a float in (0, 1]", OWNER)
        check_param("max_objects", max_objects, isinstance(max_objects, int) and max_objects >= 1, "an int >= 1", OWNER)
        check_param("min_radius", min_radius, isinstance(min_radius, int) and min_radius >= 0, "an int >= 0", OWNER)
        check_param("reg_radius", reg_radius, isinstance(reg_radius, int) and 0 <= reg_radius <= 3, "an int in [0, 3]",
                    OWNER)
        check_param("device", device, device in DEVICES, "one of 'auto', 'cpu', 'cuda'", OWNER)
        check_param("rot_range", rot_range, isinstance(rot_range, (int, float)) and 0 <= rot_range <= math.pi,
                    "a float in [0, pi]", OWNER)
        try:
            widths = tuple(int(w) for w in widths)
        except (TypeError, ValueError):
            widths = ()
        check_param("widths", widths, len(widths) == 3 and min(widths) >= 1, "three ints >= 1", OWNER)
        scale_range = _pair("scale_range", scale_range)
        check_param("scale_range", scale_range, 0 < scale_range[0] <= scale_range[1], "a pair 0 < lo <= hi", OWNER)
        self.grid = Grid(x_range=_pair("x_range", x_range), y_range=_pair("y_range", y_range),
                         z_range=_pair("z_range", z_range), cell=float(cell), stride=int(stride),
                         z_slices=int(z_slices))
        self.epochs, self.batch_size, self.lr, self.weight_decay = epochs, batch_size, float(lr), float(weight_decay)
        self.widths, self.threads = widths, threads
        self.augment, self.rot_range, self.scale_range = bool(augment), float(rot_range), scale_range
        self.score_threshold, self.nms_iou, self.max_objects = float(score_threshold), float(nms_iou), max_objects
        self.fov_filter, self.min_radius, self.progress = bool(fov_filter), min_radius, bool(progress)
        check_param("fov_rule", fov_rule, fov_rule in FOV_RULES, " or ".join(FOV_RULES), OWNER)
        self.fov_rule = fov_rule
        check_param("gt_sampling", gt_sampling, isinstance(gt_sampling, int) and not isinstance(gt_sampling, bool)
                    and gt_sampling >= 0, "an int >= 0", OWNER)
        self.gt_sampling = gt_sampling
        check_param("small_area", small_area, isinstance(small_area, (int, float)) and 0 <= small_area <= 20,
                    "a float in [0, 20] (m^2; 0: one heatmap)", OWNER)
        self.reg_radius, self.small_area = reg_radius, float(small_area)
        check_param("heading", heading, heading in HEADINGS, " or ".join(HEADINGS), OWNER)
        self.heading = heading
        self.device = device
        check_param("refine_frames", refine_frames, isinstance(refine_frames, int) and refine_frames >= 1,
                    "an int >= 1", OWNER)
        self.refine, self.refine_frames = bool(refine), refine_frames
        self.refine_on_ground, self.refine_extents = bool(refine_on_ground), bool(refine_extents)
        self.extent_floor, self.contain = bool(extent_floor), bool(contain)
        self.recentre = bool(recentre)
        check_param("small_peak_kernel", small_peak_kernel,
                    isinstance(small_peak_kernel, int) and not isinstance(small_peak_kernel, bool)
                    and small_peak_kernel in (1, 3, 5, 7), "one of 1, 3, 5, 7", OWNER)
        self.small_peak_kernel = small_peak_kernel

    @property
    def heads(self) -> int:
        """Heatmaps of the network: 2 with :attr:`small_area`, else 1."""
        return 2 if self.small_area > 0 else 1

    def config(self) -> dict:
        """Every option that changes a checkpoint or a prediction (not ``progress``). The
        device is the resolved one: ``auto`` on a CPU-only machine hashes as ``cpu``."""
        return {"device": resolve_device(self.device), "epochs": self.epochs, "batch_size": self.batch_size, "lr": self.lr,
                "weight_decay": self.weight_decay, "grid": self.grid.to_dict(), "widths": list(self.widths),
                "threads": self.threads, "augment": self.augment, "rot_range": self.rot_range,
                "scale_range": list(self.scale_range), "score_threshold": self.score_threshold,
                "nms_iou": self.nms_iou, "max_objects": self.max_objects, "fov_filter": self.fov_filter,
                "fov_rule": self.fov_rule,
                "min_radius": self.min_radius, "reg_radius": self.reg_radius, "small_area": self.small_area,
                "heading": self.heading,
                "refine": self.refine, "refine_frames": self.refine_frames,
                "refine_on_ground": self.refine_on_ground, "refine_extents": self.refine_extents,
                "extent_floor": self.extent_floor,
                # only when on, so the checkpoints and workspaces from before them (made
                # without them) stay valid
                **({"contain": True} if self.refine and self.contain else {}),
                **({"recentre": True} if self.refine and self.recentre else {}),
                **({"gt_sampling": self.gt_sampling} if self.gt_sampling else {}),
                **({"small_peak_kernel": self.small_peak_kernel}
                   if self.heads == 2 and self.small_peak_kernel != 3 else {})}

    # ------------------------------------------------------------------ data
    def _load_frame(self, ds: Dataset, fid: str, labels_dir: Path | None):
        pts = ds.points(fid)
        if len(pts) and not np.all(np.isfinite(pts[:, :3])):
            raise DataError(f"frame {fid}: LiDAR points have non-finite coordinates")
        g = self.grid
        # a margin so rotated/scaled scans still fill the grid's corners
        m = 0.15 * max(g.x_range[1] - g.x_range[0], g.y_range[1] - g.y_range[0])
        keep = ((pts[:, 0] >= g.x_range[0] - m) & (pts[:, 0] < g.x_range[1] + m)
                & (pts[:, 1] >= g.y_range[0] - m) & (pts[:, 1] < g.y_range[1] + m))
        calib = ds.calib(fid)
        try:
            image_size = ds.image_size(fid)
        except ContractError:
            image_size = None
        boxes = None
        if labels_dir is not None:
            labels = read_labels(labels_dir / f"{fid}.txt")
            labels = labels.subset(labels.type != "DontCare")
            boxes = labels_to_lidar(labels, calib)
        return {"id": fid, "points": np.ascontiguousarray(pts[keep, :3]), "boxes": boxes,
                "calib": calib, "image_size": image_size, "fov_rule": self._data_fov_rule(ds)}

    def _data_fov_rule(self, ds: Dataset) -> str:
        return fov.data_rule(self.fov_rule, ds)

    def _sample(self, fr: dict, rng: np.random.Generator | None, database=None):
        g = self.grid
        pts, boxes, mat, scale = fr["points"], fr["boxes"], None, 1.0
        if rng is not None and database is not None and self.gt_sampling:
            if "tree" not in fr:
                from scipy.spatial import cKDTree

                fr["tree"] = cKDTree(pts[:, :2])
            pts, boxes = paste_objects(pts, boxes, *database, self.gt_sampling, rng, fr["tree"])
        if rng is not None:
            flip = bool(rng.random() < 0.5)
            angle = float(rng.uniform(-self.rot_range, self.rot_range))
            scale = float(rng.uniform(*self.scale_range))
            pts, boxes = augment(pts, boxes, flip, angle, scale)
            mat = aug_matrix(flip, angle, scale)
        feats = bev_features(pts, g)
        heat, reg, mask = make_targets(boxes, g, self.min_radius, self.reg_radius, self.small_area, self.heading)
        if self.fov_filter:
            weight = fov_mask(g, fr["calib"], fr["image_size"], mat, scale)
            # a labelled centre always counts, even at the margin of the view
            weight = np.maximum(weight, (mask >= 1.0).astype(weight.dtype))
        else:
            weight = np.ones_like(mask)
        return feats, heat, reg, mask, weight

    # ------------------------------------------------------------------ train
    def train(self, data, split: str, labels_dir, workdir, seed: int = 0, init_checkpoint=None) -> Path:
        """Fit on ``split`` of ``data`` with the labels in ``labels_dir``.

        Returns the checkpoint ``workdir/bev.pt`` (written atomically) and writes
        ``workdir/train_log.json`` (mean loss per epoch).
        """
        torch = _import_torch()
        from .bev_model import BEVNet, focal_loss, reg_loss

        ds = Dataset(data)
        labels_dir = Path(labels_dir)
        if not labels_dir.is_dir():
            raise ContractError("label folder is missing", labels_dir)
        frames = ds.split(split)
        if not frames:
            raise DataError(f"split '{split}' of {ds.root} has no frames to train on")
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        samples = [self._load_frame(ds, fid, labels_dir)
                   for fid in tqdm(frames, desc="bev: load", unit="frame", leave=False, disable=not self.progress)]
        n_boxes = sum(len(s["boxes"]) for s in samples)
        database = object_database(samples) if self.gt_sampling and self.augment else None
        rng = np.random.default_rng(seed)
        steps_per_epoch = math.ceil(len(samples) / self.batch_size)
        log = []
        device = resolve_device(self.device)
        with _torch_state(torch, self.threads, device):
            torch.manual_seed(seed)
            model = BEVNet(self.grid.channels, self.widths, self.grid.stride, self.heads)
            if init_checkpoint is not None:
                ck = _load_checkpoint(torch, init_checkpoint)
                if (ck["grid"] != self.grid.to_dict() or ck["widths"] != list(self.widths)
                        or ck.get("heads", 1) != self.heads):
                    raise ConfigError(f"warm start from {init_checkpoint}: its grid/widths/heatmaps differ from this "
                                      "detector's options")
                model.load_state_dict(ck["state_dict"])
            model.to(device)
            opt = torch.optim.AdamW(model.parameters(), lr=self.lr, weight_decay=self.weight_decay)
            sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=self.lr, total_steps=self.epochs * steps_per_epoch,
                                                        pct_start=0.3, div_factor=10.0, final_div_factor=100.0)
            model.train()
            bar = tqdm(total=self.epochs * len(samples), desc="bev: train", unit="frame", leave=False,
                       disable=not self.progress)
            for epoch in range(self.epochs):
                order = rng.permutation(len(samples))
                total, count = 0.0, 0
                for k in range(0, len(order), self.batch_size):
                    batch = [self._sample(samples[i], rng if self.augment else None, database)
                             for i in order[k:k + self.batch_size]]
                    feats, heat, reg, mask, weight = (torch.from_numpy(np.stack(a)).to(device) for a in zip(*batch))
                    heat_logits, reg_pred = model(feats)
                    loss = focal_loss(heat_logits, heat, weight.unsqueeze(1)) + reg_loss(reg_pred, reg, mask)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
                    opt.step()
                    sched.step()
                    total += float(loss.detach()) * len(batch)
                    count += len(batch)
                    bar.update(len(batch))
                    bar.set_postfix(epoch=epoch + 1, loss=f"{total / count:.3f}")
                log.append(total / max(count, 1))
            bar.close()
            state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
            if not all(math.isfinite(v) for v in log):
                from ..errors import WorkError
                raise WorkError(f"bev training diverged (loss {log}); lower --lr")
            refine_coef, refine_bev, n_fit = (self._fit_refine(torch, model, samples, device) if self.refine
                                              else (None, None, 0))
        ckpt = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "grid": self.grid.to_dict(),
                "widths": list(self.widths), "heads": self.heads, "heading": self.heading, "state_dict": state,
                "refine": refine_coef, "refine_bev": refine_bev,
                "train": {"seed": int(seed), "frames": len(samples), "boxes": int(n_boxes), "refine_fit": int(n_fit),
                          "split": split, "config": json.dumps(self.config(), sort_keys=True)}}
        path = workdir / "bev.pt"
        # through memory: torch.save names its zip archive after the file it writes, so
        # saving to a temporary would put its random name into the checkpoint's bytes
        buf = io.BytesIO()
        torch.save(ckpt, buf)
        write_bytes(path, buf.getvalue())
        write_json(workdir / "train_log.json", {"seed": int(seed), "frames": len(samples), "boxes": int(n_boxes),
                                                 "epoch_loss": log, "refine_fit": int(n_fit),
                                                 "refine": refine_coef, "refine_bev": refine_bev})
        return path

    def _infer(self, torch, model, frames, device, grid, heading=None):
        """Yield ``(frame, lidar boxes, scores)`` of the first stage (decode, view, NMS)."""
        from .bev_model import peaks

        det = _with_grid(self, grid, heading or self.heading)
        model.eval()
        with torch.no_grad():
            for k in range(0, len(frames), self.batch_size):
                batch = frames[k:k + self.batch_size]
                feats = torch.from_numpy(np.stack([bev_features(fr["points"], grid) for fr in batch]))
                heat_logits, reg = model(feats.to(device))
                heat = torch.sigmoid(heat_logits)
                pk = peaks(heat, (3, self.small_peak_kernel)[:heat.shape[1]])
                heat, reg, pk = heat.cpu().numpy(), reg.cpu().numpy(), pk.cpu().numpy()
                for b, fr in enumerate(batch):
                    yield (fr, *det._frame_boxes(fr, heat[b], reg[b], pk[b]))

    def _fit_refine(self, torch, model, samples, device):
        """The second stage's ridge fit: the trained network's proposals on (up to
        :attr:`refine_frames` evenly spaced) training frames, matched to their labels."""
        step = max(1, math.ceil(len(samples) / self.refine_frames))
        feats, targets, ext, ext_targets, groups = [], [], [], [], []
        for fr, boxes, _ in self._infer(torch, model, samples[::step], device, self.grid):
            if not len(boxes) or not len(fr["boxes"]):
                continue
            pf = bev_refine.PointFrame(fr["points"])
            ground, f, e = bev_refine.box_features(pf, boxes)
            m = bev_refine.match(boxes, fr["boxes"])
            ok = (m >= 0) & np.isfinite(ground)
            lab = fr["boxes"][m[ok]]
            feats.append(f[ok])
            targets.append(np.column_stack([lab[:, 2] - lab[:, 5] / 2, lab[:, 2] + lab[:, 5] / 2]) - ground[ok, None])
            if self.refine_extents:
                # a proposal says how long and wide its box is along its own axes when its
                # heading is its label's or a quarter turn from it (within 30 degrees; the
                # label's sides are then taken along the proposal's axes). Between the two it
                # says where the box is, not its size: a weak network's proposals 40-60
                # degrees off taught the tests' cars widths of 3 m.
                turn = np.abs(np.sin(lab[:, 6] - boxes[ok, 6]))
                same = (turn < 0.5) | (turn > math.sqrt(0.75))
                ext.append(e[ok][same])
                ext_targets.append(np.where((turn > math.sqrt(0.5))[same, None], lab[same][:, [4, 3]],
                                            lab[same][:, [3, 4]]))
                groups.append(size_group(boxes[ok][same], self.small_area))
        if not feats:
            return None, None, 0
        x, y = np.concatenate(feats), np.concatenate(targets)
        coef_bev = None
        if ext:
            e, t, g = np.concatenate(ext), np.concatenate(ext_targets), np.concatenate(groups)
            coef_bev = bev_refine.fit_extents(e, t, g)
        return bev_refine.fit(x, y), coef_bev, len(x)

    # ------------------------------------------------------------------ predict
    def predict(self, data, split: str, checkpoint, out_dir) -> Path:
        """Write ``out_dir/ID.txt`` for every frame of ``split`` (atomically, all or nothing)."""
        torch = _import_torch()
        from .bev_model import BEVNet

        ck = _load_checkpoint(torch, checkpoint)
        grid = Grid.from_dict(ck["grid"])
        ds = Dataset(data)
        frames = ds.split(split)
        preds = {}
        device = resolve_device(self.device)
        with _torch_state(torch, self.threads, device):
            model = BEVNet(grid.channels, tuple(ck["widths"]), grid.stride, int(ck.get("heads", 1)))
            try:
                model.load_state_dict(ck["state_dict"])
            except RuntimeError as e:
                raise ContractError(f"checkpoint does not fit the bev network: {e}", checkpoint) from None
            model.to(device)
            coef = ck.get("refine") if self.refine else None
            coef_bev = ck.get("refine_bev") if self.refine and self.refine_extents else None
            loaded = (self._load_frame(ds, fid, None) for fid in frames)
            bar = tqdm(total=len(frames), desc="bev: predict", unit="frame", leave=False, disable=not self.progress)
            for k in range(0, len(frames), self.batch_size):
                batch = [next(loaded) for _ in frames[k:k + self.batch_size]]
                for fr, boxes, scores in self._infer(torch, model, batch, device, grid, ck.get("heading", "signed")):
                    if coef is not None and len(boxes):
                        pf = bev_refine.PointFrame(fr["points"])
                        # the refit of the ends keeps each footprint, so the extents stand
                        ground, f, ext = bev_refine.box_features(pf, boxes)
                        boxes = bev_refine.refine(boxes, ground, f, coef, self.refine_on_ground)
                        if coef_bev is not None:
                            boxes = bev_refine.refine_extents(boxes, ground, ext, coef_bev,
                                                              size_group(boxes, self.small_area),
                                                              self.extent_floor)
                        if self.contain:
                            boxes = bev_refine.contain(pf, boxes, ground)
                        if self.recentre:
                            small = size_group(boxes, self.small_area) == 1
                            boxes = bev_refine.recentre(pf, boxes, ground, small)
                            # two proposals may have found the same person (a vehicle is not
                            # theirs to suppress)
                            keep, idx = ~small, np.flatnonzero(small)
                            keep[idx[rotated_nms(boxes[idx][:, [0, 1, 3, 4, 6]], scores[idx], self.nms_iou)]] = True
                            boxes, scores = boxes[keep], scores[keep]
                    preds[fr["id"]] = self._frame_labels(fr, boxes, scores)
                bar.update(len(batch))
            bar.close()
        return write_prediction_dir(out_dir, preds, frames)

    def _frame_boxes(self, fr, heat, reg, pk):
        """First-stage boxes of one frame: peaks decoded, kept in the camera's view, NMS."""
        boxes, scores = decode(heat, reg, pk, self.grid, self.score_threshold, self.max_objects, self.heading)
        if self.fov_filter and fr["image_size"] is not None and len(boxes):
            keep = fov.label_2_mask(boxes, fr["calib"], fr["image_size"], fr["fov_rule"])
            boxes, scores = boxes[keep], scores[keep]
        if len(boxes):
            keep = rotated_nms(boxes[:, [0, 1, 3, 4, 6]], scores, self.nms_iou)
            boxes, scores = boxes[keep], scores[keep]
        return boxes, scores

    def _frame_labels(self, fr, boxes, scores):
        labels = lidar_to_labels(boxes, fr["calib"], score=np.clip(scores, 0.0, 1.0), image_size=fr["image_size"])
        # the observation angle with scalar libm (see bev_data.decode: bit-reproducible files)
        labels.alpha = np.array([ry - math.atan2(x, z) for ry, x, z in
                                 zip(labels.ry, labels.loc[:, 0], labels.loc[:, 2])], np.float64)
        return labels


def _with_grid(det: BEVDetector, grid: Grid, heading: str) -> BEVDetector:
    """A shallow copy of ``det`` using the checkpoint's grid and heading (decoding must match
    training)."""
    out = object.__new__(BEVDetector)
    out.__dict__.update(det.__dict__)
    out.grid, out.heading = grid, heading
    return out


def _load_checkpoint(torch, path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ContractError("checkpoint is missing", path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # not a torch file, truncated, or holding code
        raise ContractError(f"not a bev checkpoint ({type(e).__name__})", path) from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise ContractError(f"not a bev checkpoint (format {ck.get('format') if isinstance(ck, dict) else None!r})",
                            path)
    if ck.get("version") != CHECKPOINT_VERSION:
        raise ContractError(f"bev checkpoint version {ck.get('version')!r}, expected {CHECKPOINT_VERSION}", path)
    return ck
