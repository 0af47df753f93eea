"""The embedded synthetic world: repeated traversals of a small city, cast with Embree
and written as genuine Lyft Level 5 or nuScenes raw datasets (``modest-bench synth``).

Modules: ``world`` (districts: ring roads, ground, static background), ``traffic``
(mobile objects of each traversal), ``meshes`` (primitives, object meshes), ``lidar``
(spinning multi-beam sensor), ``camera`` (front camera calibration and image),
``scenario`` (drives, scans, per-frame work), ``tables`` / ``lyft`` / ``nuscenes``
(writers), ``presets`` (tiny / demo / bench).
"""

from .pipeline import generate
from .presets import PRESETS, SynthConfig, make_config

__all__ = ["generate", "PRESETS", "SynthConfig", "make_config"]
