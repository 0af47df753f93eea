"""Detectors behind the plug-in contract (:mod:`.base`): the built-in ``bev`` (PyTorch,
CPU), the ``openpcdet`` adapter, ``command`` templates, and third-party plug-ins of the
entry-point group ``modest_bench.detectors``. Importing this package never imports torch."""

from .base import Detector, available_detectors, detector_config, get_detector, validate_prediction_dir

__all__ = ["Detector", "available_detectors", "detector_config", "get_detector", "validate_prediction_dir"]
