"""The real OpenPCDet from ``../shared/thirdparty``, with its compiled ops stood in for.

``unpack(kind, base)`` extracts a snapshot (``upstream``: open-mmlab 8caccce; ``fork``:
the MODEST authors' ``downstream/OpenPCDet``) and writes, beside each module that
imports a compiled extension (``from . import roiaware_pool3d_cuda`` ...), a Python
module of that name: NumPy versions of the CPU ops the data pipeline calls
(``points_in_boxes_cpu`` with the C++ 1 cm margin, ``boxes_iou_bev_cpu``), and for every
other op a function that raises :class:`CompiledOpCalled` (the CUDA kernels: whatever
reaches one has run all of OpenPCDet's Python before it). ``shims()`` holds stand-ins
for the imports OpenPCDet makes that cannot load here (``torchvision``
against torch's CPU build, ``av2``, and the fork's eager ``spconv`` voxel generator); the tests put it on ``PYTHONPATH``. Nothing else of
OpenPCDet is touched.
"""

from __future__ import annotations

import re
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# ../shared beside the repository (a CI clone); one level up for a git worktree under wt/
THIRDPARTY = next((p / "shared" / "thirdparty" for p in (ROOT.parent, ROOT.parent.parent)
                   if (p / "shared" / "thirdparty").is_dir()), ROOT.parent / "shared" / "thirdparty")
SNAPSHOTS = {"upstream": ("openpcdet-8caccce.tar.gz", "."),
             "fork": ("modest-1c088fd.tar.gz", "downstream/OpenPCDet")}


class CompiledOpCalled(RuntimeError):
    """A stood-in compiled (CUDA) op was called."""


_COMMON = '''
class CompiledOpCalled(RuntimeError):
    pass


def __getattr__(name):
    if name.startswith("__"):
        raise AttributeError(name)

    def op(*args, **kwargs):
        raise CompiledOpCalled(f"compiled op {__name__}.{name} called (stand-in: needs the built extension)")
    return op
'''

ROIAWARE = '''"""Stand-in for roiaware_pool3d_cuda (src/roiaware_pool3d.cpp), NumPy."""
import numpy as np
import torch

MARGIN = np.float32(1e-2)  # check_pt_in_box3d_cpu's margin in x and y (not z)


def points_in_boxes_cpu(boxes_tensor, pts_tensor, pts_indices_tensor):
    boxes = boxes_tensor.numpy().astype(np.float32)
    pts = pts_tensor.numpy().astype(np.float32)
    flags = np.zeros((len(boxes), len(pts)), np.int32)
    for i, (cx, cy, cz, dx, dy, dz, rz) in enumerate(boxes):
        sx, sy = pts[:, 0] - cx, pts[:, 1] - cy
        c, s = np.cos(-rz), np.sin(-rz)
        lx, ly = sx * c - sy * s, sx * s + sy * c
        inside = (np.abs(pts[:, 2] - cz) <= dz / 2) & (np.abs(lx) < dx / 2 + MARGIN) & (np.abs(ly) < dy / 2 + MARGIN)
        flags[i] = inside
    pts_indices_tensor.copy_(torch.from_numpy(flags))
    return 1
''' + _COMMON

IOU3D = '''"""Stand-in for iou3d_nms_cuda's CPU ops (src/iou3d_cpu.cpp), with shapely."""
import numpy as np
import shapely
import torch


def _polygons(b):
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    hx, hy = b[:, 3:4] / 2 * np.array([1, -1, -1, 1]), b[:, 4:5] / 2 * np.array([1, 1, -1, -1])
    x = b[:, 0:1] + hx * c[:, None] - hy * s[:, None]
    y = b[:, 1:2] + hx * s[:, None] + hy * c[:, None]
    return shapely.polygons(np.stack([x, y], axis=-1))


def boxes_iou_bev_cpu(boxes_a_tensor, boxes_b_tensor, ans_iou_tensor):
    a = boxes_a_tensor.numpy().astype(np.float64)
    b = boxes_b_tensor.numpy().astype(np.float64)
    pa, pb = _polygons(a), _polygons(b)
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    union = (a[:, 3] * a[:, 4])[:, None] + (b[:, 3] * b[:, 4])[None, :] - inter
    ans_iou_tensor.copy_(torch.from_numpy((inter / np.maximum(union, 1e-8)).astype(np.float32)))
    return 1
''' + _COMMON

IMPLEMENTED = {"roiaware_pool3d_cuda": ROIAWARE, "iou3d_nms_cuda": IOU3D}
GENERIC = '"""Stand-in for a compiled OpenPCDet extension (CUDA only)."""\n' + _COMMON

SHIMS = {
    # pcdet/datasets/processor/data_processor.py imports torchvision for image normalisation
    "torchvision/__init__.py": "from . import transforms  # noqa: F401\n",
    "torchvision/transforms.py": GENERIC,
    # pcdet/datasets/argo2 imports av2 at import time
    "av2/__init__.py": "",
    "av2/utils/__init__.py": "",
    "av2/utils/io.py": GENERIC,
    # the fork builds spconv's (compiled) voxel generator when a dataset is constructed
    "spconv/__init__.py": "",
    "spconv/utils.py": GENERIC + """

class VoxelGenerator:
    def __init__(self, **kwargs):
        self.kwargs = kwargs

    def generate(self, points):
        raise CompiledOpCalled("compiled op spconv VoxelGenerator.generate called (stand-in)")


VoxelGeneratorV2 = VoxelGenerator
""",
}


#: what OpenPCDet's Python needs installed (pyproject's openpcdet-test extra, and torch)
NEEDS = ("torch", "yaml", "easydict", "skimage", "kornia", "pandas")


def available() -> bool:
    return all((THIRDPARTY / name).is_file() for name, _ in SNAPSHOTS.values())


def missing_packages() -> list:
    import importlib.util

    return [m for m in NEEDS if importlib.util.find_spec(m) is None]


def shims(base: Path) -> Path:
    import importlib.util

    out = Path(base) / "shims"
    extra = {}
    if importlib.util.find_spec("SharedArray") is None:  # built from source; install.sh may have failed
        extra["SharedArray.py"] = GENERIC
    for rel, text in {**SHIMS, **extra}.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_text(text)
    return out


def compiled_modules(root: Path) -> list:
    """(folder, name) of every compiled extension a module of ``root/pcdet/ops`` imports."""
    found = set()
    for py in (root / "pcdet" / "ops").rglob("*.py"):
        for name in re.findall(r"^\s*from \. import (\w+_(?:cuda|ext))\b", py.read_text(), re.M):
            found.add((py.parent, name))
    return sorted(found)


def unpack(kind: str, base: Path) -> Path:
    """Extract the snapshot ``kind`` under ``base`` and stand in for its compiled ops.
    Returns the OpenPCDet root (``pcdet/``, ``tools/``)."""
    tarball, inner = SNAPSHOTS[kind]
    dest = Path(base) / kind
    with tarfile.open(THIRDPARTY / tarball) as tar:
        tar.extractall(dest, filter="data")
    root = (dest / inner).resolve()
    (root / "pcdet" / "version.py").write_text('__version__ = "0.0.0"\n')  # setup.py writes it
    mods = compiled_modules(root)
    assert mods, f"no compiled extension imports found under {root}"
    for folder, name in mods:
        (folder / f"{name}.py").write_text(IMPLEMENTED.get(name, GENERIC))
    return root
