"""Presets of the synthetic world and the per-format sensor rigs.

A preset is a frozen :class:`SynthConfig`; ``make_config(preset, fmt, **overrides)``
applies overrides by field name and rejects unknown names and bad values with one
:class:`~modest_bench.errors.ConfigError` line.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from ..errors import ConfigError
from .lidar import LidarSpec

FORMATS = ("lyft", "nuscenes")

# LIDAR_TOP mountings (sensor -> ego) of the real cars. Lyft: turned 180 deg about z,
# 1.83 m up (shared/realdata/lyft_v1.01_sample calibrated_sensor); nuScenes: turned
# -90 deg about z, 1.84 m up (shared/realdata/nuscenes_keyframe lidar2ego).
LIDAR_MOUNT = {
    "lyft": {"translation": [1.1970962545449502, 3.680498291456359e-05, 1.8279670539933053],
             "rotation": [0.006336712035703651, -0.011344169002788682, 7.18908018654885e-05, 0.9999155718069028]},
    "nuscenes": {"translation": [0.9437130093574524, 0.0, 1.8402299880981445],
                 "rotation": [0.7077955191216102, -0.006492242234382663, 0.010646214453855012, -0.7063073070696231]},
}

# (beams, (top, bottom) elevation deg, azimuth step deg) like the real sensors
LIDAR_DEFAULTS = {
    "lyft": (40, (15.0, -25.0), 0.2),
    # HDL-32E: +10.67 to -30.67 deg, 1.33 deg apart; 1084 firings a turn at 20 Hz
    "nuscenes": (32, (10.67, -30.67), 360.0 / 1084),
}

def _pandar40p():
    # Hesai Pandar40P (Lyft's LIDAR_TOP): dense 1/3 deg band around the horizon
    band = [round(5 / 3 - k / 3, 4) for k in range(24)]            # +1.67 ... -6.0
    return tuple([15.0, 11.0, 8.0, 5.0, 3.0, 2.0] + band + [-7.0 - k for k in range(8)] + [-19.0, -25.0])


def _hdl64e():
    # Velodyne HDL-64E S2 (KITTI): upper block +2 to -8.33 by 1/3 deg, lower -8.83 to -24.33 by 1/2 deg
    return tuple([round(2.0 - k / 3, 4) for k in range(32)] + [round(-8.83 - 0.5 * k, 4) for k in range(32)])


_VLP32C = (15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0, -0.333, -0.667,
           -1.0, -1.333, -1.667, -2.0, -2.333, -2.667, -3.0, -3.333, -3.667, -4.0, -4.667, -5.333, -6.148,
           -7.254, -8.843, -11.31, -15.639, -25.0)

# The real sensors' beam patterns: elevations (deg), azimuth step (deg), mounting height
# (m) and range. ``lyft`` and ``nuscenes`` are what each format renders by default;
# the others exist so bench/realism.py can render the world as each real source saw it.
SENSORS = {
    "pandar40p": {"elevations": _pandar40p(), "azimuth_res_deg": 0.2, "mount_height": 1.83, "max_range": 120.0},
    "hdl32e": {"elevations": tuple(round(10.67 - 41.34 * k / 31, 4) for k in range(32)),
               "azimuth_res_deg": 360.0 / 1084, "mount_height": 1.84, "max_range": 100.0},
    "hdl64e": {"elevations": _hdl64e(), "azimuth_res_deg": 0.1728, "mount_height": 1.73, "max_range": 120.0},
    # Argoverse 2: two VLP-32C stacked, the lower one upside down (64 lasers, +-25 deg)
    "vlp32c-x2": {"elevations": tuple(sorted(set(_VLP32C) | {round(-e + 0.1, 4) for e in _VLP32C}, reverse=True)),
                  "azimuth_res_deg": 0.2, "mount_height": 1.9, "max_range": 200.0},
}
SENSOR_OF_FORMAT = {"lyft": "pandar40p", "nuscenes": "hdl32e"}

# world placement of the two districts: (x, y) of each district's centre, and the
# split rule the converters apply by default (Lyft: y = 1700 m; nuScenes: x = 1500 m)
DISTRICTS = {"lyft": ((900.0, 1000.0), (900.0, 2400.0)), "nuscenes": ((1000.0, 1000.0), (2000.0, 1000.0))}
GROUND_Z = {"lyft": -18.0, "nuscenes": 0.0}
KEYFRAME_HZ = {"lyft": 5.0, "nuscenes": 2.0}


@dataclass(frozen=True)
class SynthConfig:
    """Everything that defines a synthetic dataset (with the seed and format).

    Attributes
    ----------
    preset : name of the preset it came from
    duration_s : length of each sequence (one drive), seconds
    traversals : drives of each route in its forward direction, per district (>= 3
        gives every place of a route >= 3 same-direction traversals)
    reverse_traversals : drives of each route in the opposite direction, per district
    routes : routes per district (stretches of the ring, spread around it)
    ego_speed : (min, max) ego speed, m/s
    beams, elevation_deg, azimuth_res_deg : LiDAR; None = the format's real sensor
    mount_height : LiDAR height above the ground, metres; None = the real car's
    mount_yaw_deg : LiDAR rotation about the ego z axis, degrees (replaces the real
        mounting rotation, tilt included); None = the real car's (Lyft 180, nuScenes -90)
    max_range, range_noise, dropout : LiDAR, metres / metres / probability
    sweep_hz : nuScenes sweep rate (keyframes at 2 Hz are part of it); real: 20
    loc_noise : localization noise (standard deviation per axis), metres
    vehicle_density, parked_fraction, pedestrian_density, standing_density,
    cyclist_density, clutter_density, cone_fraction, bulky_fraction : traffic and movable clutter (see
        traffic.draw_actors)
    annotate_range : annotate objects within this distance of the LiDAR, metres
    min_annotation_points : annotate only objects hit by at least this many points
    weak_return : LiDAR echo threshold (LidarSpec.weak_return): dark surfaces far away
        return nothing; 0 disables it
    real_beams : the format's real, uneven beam pattern (SENSORS) instead of evenly spaced
        beams between the same top and bottom elevations
    """

    preset: str = "custom"
    duration_s: float = 8.0
    traversals: int = 3
    reverse_traversals: int = 1
    routes: int = 1
    ego_speed: tuple = (9.0, 11.5)
    beams: int | None = None
    elevation_deg: tuple | None = None
    azimuth_res_deg: float | None = None
    mount_height: float | None = None
    mount_yaw_deg: float | None = None
    max_range: float = 120.0
    range_noise: float = 0.02
    dropout: float = 0.03
    sweep_hz: float = 10.0
    loc_noise: float = 0.03
    vehicle_density: float = 1.2
    parked_fraction: float = 0.45
    # people are a few percent of a Lyft log's objects (pedestrians 4 %, cyclists 3 %)
    pedestrian_density: float = 0.12
    standing_density: float = 0.1
    cyclist_density: float = 0.2
    clutter_density: float = 1.0
    cone_fraction: float = 0.25
    bulky_fraction: float = 0.17
    annotate_range: float = 100.0
    min_annotation_points: int = 1
    weak_return: float = 0.0
    real_beams: bool = True

    def lidar(self, fmt: str) -> LidarSpec:
        """The format's real beam pattern (SENSORS); ``beams`` or ``elevation_deg``
        overrides give evenly spaced beams instead."""
        beams, elev, az = LIDAR_DEFAULTS[fmt]
        pattern = None
        if self.beams is None and self.elevation_deg is None and self.real_beams:
            pattern = SENSORS[SENSOR_OF_FORMAT[fmt]]["elevations"]
            beams, elev = len(pattern), (max(pattern), min(pattern))
        return LidarSpec(beams=self.beams or beams, elevation_deg=tuple(self.elevation_deg or elev),
                         azimuth_res_deg=self.azimuth_res_deg or az, max_range=self.max_range,
                         fade_start=min(100.0, 0.85 * self.max_range), range_noise=self.range_noise,
                         dropout=self.dropout, elevations=pattern, weak_return=self.weak_return)

    def lidar_mount(self, fmt: str) -> dict:
        """LIDAR_TOP sensor -> ego: ``{"translation": [x, y, z], "rotation": [w, x, y, z]}``."""
        import math

        m = LIDAR_MOUNT[fmt]
        t = list(m["translation"])
        if self.mount_height is not None:
            t[2] = float(self.mount_height)
        q = list(m["rotation"])
        if self.mount_yaw_deg is not None:
            a = math.radians(self.mount_yaw_deg) / 2
            q = [math.cos(a), 0.0, 0.0, math.sin(a)]
        return {"translation": t, "rotation": q}

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    # tests: a few seconds; 3 forward + 1 reverse drive per district, a coarse azimuth
    "tiny": SynthConfig(preset="tiny", duration_s=8.0, traversals=3, reverse_traversals=1, routes=1,
                        azimuth_res_deg=0.6, sweep_hz=4.0),
    # the main job: 840 Lyft keyframes (3 + 3 drives of 14 s per district, so frames of
    # both directions have >= 2 other traversals) at the real sensor's 0.2 deg azimuth
    # step (at 0.4 deg far objects got half the points they get on real streets)
    "demo": SynthConfig(preset="demo", duration_s=14.0, traversals=3, reverse_traversals=3, routes=1,
                        sweep_hz=6.0),
    # quality benchmark: thousands of keyframes, real sensor resolution
    "bench": SynthConfig(preset="bench", duration_s=25.0, traversals=4, reverse_traversals=3, routes=2,
                         sweep_hz=10.0),
}


def make_config(preset: str = "tiny", **overrides) -> SynthConfig:
    """The preset's config with ``overrides`` (field names of SynthConfig) applied."""
    if preset not in PRESETS:
        raise ConfigError(f"The 'preset' parameter of generate must be one of {tuple(PRESETS)}. "
                          f"Got {preset!r} instead.")
    names = {f.name for f in fields(SynthConfig)} - {"preset"}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ConfigError(f"generate got unknown option(s) {unknown}; known: {sorted(names)}")
    overrides = {k: v for k, v in overrides.items() if v is not None}
    cfg = replace(PRESETS[preset], **overrides)
    _validate(cfg)
    return cfg


def _validate(cfg: SynthConfig) -> None:
    def check(name, ok, expected):
        if not ok:
            raise ConfigError(f"The '{name}' parameter of generate must be {expected}. "
                              f"Got {getattr(cfg, name)!r} instead.")

    def is_num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    check("duration_s", is_num(cfg.duration_s) and 1.0 <= cfg.duration_s <= 600, "a float in [1, 600]")
    for name in ("traversals", "routes"):
        check(name, isinstance(getattr(cfg, name), int) and getattr(cfg, name) >= 1, "an int >= 1")
    check("reverse_traversals", isinstance(cfg.reverse_traversals, int) and cfg.reverse_traversals >= 0,
          "an int >= 0")
    check("beams", cfg.beams is None or (isinstance(cfg.beams, int) and not isinstance(cfg.beams, bool)
                                        and 1 <= cfg.beams <= 256), "an int in [1, 256]")
    check("azimuth_res_deg", cfg.azimuth_res_deg is None or (is_num(cfg.azimuth_res_deg)
                                                            and 0.05 <= cfg.azimuth_res_deg <= 10),
          "a float in [0.05, 10]")
    check("mount_height", cfg.mount_height is None or (is_num(cfg.mount_height) and 0.3 <= cfg.mount_height <= 5),
          "a float in [0.3, 5] m")
    check("mount_yaw_deg", cfg.mount_yaw_deg is None or (is_num(cfg.mount_yaw_deg)
                                                        and -360 <= cfg.mount_yaw_deg <= 360), "degrees in [-360, 360]")
    check("max_range", is_num(cfg.max_range) and 10 <= cfg.max_range <= 500, "a float in [10, 500]")
    check("range_noise", is_num(cfg.range_noise) and 0 <= cfg.range_noise <= 1, "a float in [0, 1]")
    check("dropout", is_num(cfg.dropout) and 0 <= cfg.dropout < 1, "a float in [0, 1)")
    check("sweep_hz", is_num(cfg.sweep_hz) and cfg.sweep_hz >= 2 and float(cfg.sweep_hz / 2).is_integer(),
          "a multiple of the 2 Hz keyframe rate (2, 4, ..., 20)")
    check("weak_return", is_num(cfg.weak_return) and 0 <= cfg.weak_return <= 1, "a float in [0, 1]")
    check("loc_noise", is_num(cfg.loc_noise) and 0 <= cfg.loc_noise <= 1, "a float in [0, 1]")
    check("ego_speed", len(cfg.ego_speed) == 2 and 1 <= cfg.ego_speed[0] <= cfg.ego_speed[1] <= 30,
          "(min, max) m/s with 1 <= min <= max <= 30")
    check("annotate_range", is_num(cfg.annotate_range) and cfg.annotate_range > 0, "a float > 0")
    check("min_annotation_points", isinstance(cfg.min_annotation_points, int) and cfg.min_annotation_points >= 0,
          "an int >= 0")
    for name in ("vehicle_density", "parked_fraction", "pedestrian_density", "standing_density",
                 "cyclist_density", "clutter_density", "cone_fraction", "bulky_fraction"):
        check(name, is_num(getattr(cfg, name)) and getattr(cfg, name) >= 0, "a float >= 0")
