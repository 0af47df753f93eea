"""The evaluation protocol: what is scored and how, as one frozen, serialisable value.

Presets
-------
``modest-lyft``, ``modest-nuscenes``
    The MODEST paper's protocol (PROTOCOL.md): one class "Dynamic" pooling Car,
    Truck, Pedestrian and Cyclist; camera-z ranges 0-30, 30-50, 50-80 and 0-80 m,
    hard (GT and detections outside a range are dropped); IoU 0.25 and 0.5; KITTI AP
    with 40 and 11 recall points; no difficulty filter. The two presets differ only in
    name (the paper scores both datasets the same way).
``kitti``
    The same protocol on raw KITTI ``label_2`` files, whose mobile classes are not
    grouped: Car, Van, Truck, Tram, Pedestrian, Person_sitting and Cyclist are pooled.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from ..errors import ConfigError

RANGE_AXES = ("camera_z",)
RANGE_MODES = ("hard", "soft")
INTERPS = ("r40", "r11")


@dataclass(frozen=True)
class Protocol:
    """How detections are scored against ground truth.

    Attributes
    ----------
    name : str
        Preset name this protocol came from (informative only).
    ranges : tuple of (float, float)
        Depth bins ``(lo, hi)`` in metres; a box is in a bin when ``lo < |z| <= hi``.
    range_axis : {"camera_z"}
        The coordinate the ranges apply to (KITTI camera z, forward depth).
    range_mode : {"hard", "soft"}
        ``hard``: GT and detections outside the bin are dropped (the published
        numbers). ``soft``: they are kept but ignored (KITTI "don't care" rules).
    iou : tuple of float
        IoU thresholds in (0, 1); a detection matches when IoU > threshold (strict).
    classes : tuple of str
        GT types pooled into the single class "Dynamic"; other GT lines are skipped.
    interp : tuple of {"r40", "r11"}
        Interpolations of the KITTI precision envelope that are reported.
    """

    name: str = "modest-lyft"
    ranges: tuple = ((0.0, 30.0), (30.0, 50.0), (50.0, 80.0), (0.0, 80.0))
    range_axis: str = "camera_z"
    range_mode: str = "hard"
    iou: tuple = (0.25, 0.5)
    classes: tuple = ("Car", "Truck", "Pedestrian", "Cyclist")
    interp: tuple = ("r40", "r11")

    def __post_init__(self):
        # normalise containers (from_dict gives lists) and validate once, here
        try:
            ranges = tuple((float(lo), float(hi)) for lo, hi in self.ranges)
        except (TypeError, ValueError):
            raise ConfigError(f"The 'ranges' parameter of Protocol must be a list of [lo, hi] "
                              f"pairs. Got {self.ranges!r} instead.") from None
        for lo, hi in ranges:
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
                raise ConfigError(f"The 'ranges' parameter of Protocol must hold pairs with "
                                  f"0 <= lo < hi. Got {[lo, hi]!r} instead.")
        if not ranges:
            raise ConfigError("The 'ranges' parameter of Protocol must not be empty. Got [] instead.")
        try:
            iou = tuple(float(t) for t in self.iou)
        except (TypeError, ValueError):
            raise ConfigError(f"The 'iou' parameter of Protocol must be a list of floats. "
                              f"Got {self.iou!r} instead.") from None
        if not iou or not all(0.0 < t < 1.0 for t in iou) or len(set(iou)) != len(iou):
            raise ConfigError(f"The 'iou' parameter of Protocol must be distinct floats in (0, 1). "
                              f"Got {list(iou)!r} instead.")
        if isinstance(self.classes, str) or not self.classes or not all(
                isinstance(c, str) and c for c in self.classes):
            raise ConfigError(f"The 'classes' parameter of Protocol must be a non-empty list of "
                              f"names. Got {self.classes!r} instead.")
        interp = tuple(self.interp) if not isinstance(self.interp, str) else (self.interp,)
        if not interp or any(i not in INTERPS for i in interp):
            raise ConfigError(f"The 'interp' parameter of Protocol must be a subset of {list(INTERPS)}. "
                              f"Got {self.interp!r} instead.")
        if self.range_axis not in RANGE_AXES:
            raise ConfigError(f"The 'range_axis' parameter of Protocol must be one of "
                              f"{list(RANGE_AXES)}. Got {self.range_axis!r} instead.")
        if self.range_mode not in RANGE_MODES:
            raise ConfigError(f"The 'range_mode' parameter of Protocol must be one of "
                              f"{list(RANGE_MODES)}. Got {self.range_mode!r} instead.")
        object.__setattr__(self, "ranges", ranges)
        object.__setattr__(self, "iou", iou)
        object.__setattr__(self, "classes", tuple(self.classes))
        object.__setattr__(self, "interp", interp)

    # ---------------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        d = asdict(self)
        d["ranges"] = [[_num(lo), _num(hi)] for lo, hi in self.ranges]
        d["iou"] = [float(t) for t in self.iou]
        d["classes"] = list(self.classes)
        d["interp"] = list(self.interp)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Protocol":
        if not isinstance(d, dict):
            raise ConfigError(f"A protocol must be a mapping. Got {type(d).__name__} instead.")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"Unknown protocol key(s) {unknown}; expected some of {sorted(known)}.")
        return cls(**d)

    def replace(self, **changes) -> "Protocol":
        unknown = sorted(set(changes) - {f.name for f in fields(self)})
        if unknown:
            raise ConfigError(f"Unknown protocol key(s) {unknown}.")
        return replace(self, **changes)

    # ---------------------------------------------------------------- helpers
    @property
    def range_labels(self) -> list[str]:
        """``"0-30"`` style names of the ranges, the keys of every per-range result."""
        return [range_label(lo, hi) for lo, hi in self.ranges]

    @property
    def iou_labels(self) -> list[str]:
        return [iou_label(t) for t in self.iou]


def _num(x: float):
    return int(x) if float(x).is_integer() else float(x)


def range_label(lo: float, hi: float) -> str:
    return f"{_num(lo)}-{_num(hi)}"


def iou_label(t: float) -> str:
    return repr(float(t))


PRESETS = {
    "modest-lyft": Protocol(name="modest-lyft"),
    "modest-nuscenes": Protocol(name="modest-nuscenes"),
    "kitti": Protocol(name="kitti", classes=("Car", "Van", "Truck", "Tram", "Pedestrian",
                                            "Person_sitting", "Cyclist")),
}


def get_protocol(preset: str | Protocol | dict | None = None, **overrides) -> Protocol:
    """A preset by name (default ``modest-lyft``), a dict (``from_dict``) or a Protocol,
    with keyword overrides applied (``range_mode="soft"``, ``iou=(0.5,)``...)."""
    if preset is None:
        proto = PRESETS["modest-lyft"]
    elif isinstance(preset, Protocol):
        proto = preset
    elif isinstance(preset, dict):
        proto = Protocol.from_dict(preset)
    elif preset in PRESETS:
        proto = PRESETS[preset]
    else:
        raise ConfigError(f"The 'protocol' parameter must be one of {sorted(PRESETS)}. "
                          f"Got {preset!r} instead.")
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return proto.replace(**overrides) if overrides else proto
