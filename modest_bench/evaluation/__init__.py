"""The benchmark: KITTI AP (R40/R11, BEV/3D) by camera-z range, max recall per class and
label quality, computed as OpenPCDet's KITTI evaluation does in the MODEST variant.

Layout: :mod:`.protocol` (what is scored), :mod:`.matching` (pure matching/AP
functions over IoU matrices), :mod:`.scoring` (IoU matrices once per frame, all
metrics), :mod:`.loading` (GT, predictions, contract checks), :mod:`.api`
(``evaluate``), :mod:`.tables` and :mod:`.plots` (presentation).
"""

from .api import evaluate
from .loading import load_ground_truth, load_predictions, load_result_pkl, read_frame_list
from .protocol import PRESETS, Protocol, get_protocol
from .tables import latex_table, markdown_table

__all__ = ["evaluate", "Protocol", "PRESETS", "get_protocol", "load_predictions", "load_result_pkl",
           "load_ground_truth", "read_frame_list", "markdown_table", "latex_table"]
