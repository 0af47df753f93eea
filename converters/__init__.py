"""Raw Lyft / nuScenes logs to geographically disjoint KITTI-format sets with traversal indexes.

Modules: ``lyft`` and ``nuscenes`` (SDK adapters and the entry points
:func:`~modest_bench.converters.lyft.convert_lyft`,
:func:`~modest_bench.converters.nuscenes.convert_nuscenes`), ``common`` (split, ids,
calibration, resume, tables), ``kitti_writer`` (the per-frame worker), ``split`` (the
geographic split, ``cutoff="auto"``), ``traversals`` (the traversal index and its
brute-force twin). The SDKs are imported only when a conversion runs.
"""

from .lyft import convert_lyft
from .nuscenes import convert_nuscenes

__all__ = ["convert_lyft", "convert_nuscenes"]
