"""nuScenes (v1.0) layout and names.

::

    RAW/v1.0-trainval/*.json                                    the 13 tables
    RAW/samples/LIDAR_TOP/<log>__LIDAR_TOP__<ts>.pcd.bin        keyframes (2 Hz), float32 (N, 5):
                                                               x y z intensity ring, sensor frame
    RAW/sweeps/LIDAR_TOP/<log>__LIDAR_TOP__<ts>.pcd.bin         intermediate sweeps (is_key_frame false)
    RAW/samples/CAM_FRONT/<log>__CAM_FRONT__<ts>.png            1600 x 900
    RAW/maps/<map token>.png                                    placeholder semantic-prior raster

Load with ``NuScenes(version="v1.0-trainval", dataroot=str(RAW))``. Every log is in
``boston-seaport``. The sweep rate is ``SynthConfig.sweep_hz`` (real: 20 Hz; the presets
use less, for speed). Every annotation gets visibility token "4" (v80-100).
"""

from __future__ import annotations

import time

from .tables import FormatSpec

VERSION = "v1.0-trainval"

CATEGORIES = (
    ("human.pedestrian.adult", "Adult subcategory."), ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.wheelchair", "Wheelchairs."), ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.personal_mobility", "Personal mobility devices."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.construction_worker", "Construction worker."), ("animal", "All animals."),
    ("vehicle.car", "Vehicle designed primarily for personal use."), ("vehicle.motorcycle", "Motorcycles."),
    ("vehicle.bicycle", "Bicycles, with or without rider."), ("vehicle.bus.bendy", "Bendy bus."),
    ("vehicle.bus.rigid", "Rigid bus."), ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
    ("vehicle.construction", "Construction vehicles."), ("vehicle.emergency.ambulance", "Ambulances."),
    ("vehicle.emergency.police", "Police vehicles."), ("vehicle.trailer", "Trailers."),
    ("movable_object.barrier", "Temporary road barriers."), ("movable_object.trafficcone", "Traffic cones."),
    ("movable_object.pushable_pullable", "Pushable or pullable objects."),
    ("movable_object.debris", "Debris."), ("static_object.bicycle_rack", "Bicycle racks."))

# vans and pick-ups are cars in nuScenes
CATEGORY_OF = {"car": "vehicle.car", "other_vehicle": "vehicle.car", "truck": "vehicle.truck",
               "bus": "vehicle.bus.rigid", "emergency_vehicle": "vehicle.emergency.police",
               "pedestrian": "human.pedestrian.adult", "bicycle": "vehicle.bicycle",
               "motorcycle": "vehicle.motorcycle",
               # movable clutter nuScenes labels (Lyft does not); wheelie bins it does not
               "traffic_cone": "movable_object.trafficcone", "barrier": "movable_object.barrier"}

ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")


def _attribute(category, moving, parked):
    if category in ("traffic_cone", "barrier"):
        return None
    if category == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if category in ("bicycle", "motorcycle"):
        return "cycle.with_rider"
    if moving:
        return "vehicle.moving"
    return "vehicle.parked" if parked else "vehicle.stopped"


def _log_name(seq, ts_us):
    return "n008-" + time.strftime("%Y-%m-%d-%H-%M-%S", time.gmtime(ts_us / 1e6)) + "-0400"


SPEC = FormatSpec(
    name="nuscenes",
    tables_dir=VERSION,
    categories=CATEGORIES,
    category_of=CATEGORY_OF,
    attributes=ATTRIBUTES,
    attribute_of=_attribute,
    visibility_token="4",
    lidar_fileformat="pcd",
    camera_fileformat="png",
    lidar_file=lambda log, ts, key: f"{'samples' if key else 'sweeps'}/LIDAR_TOP/{log}__LIDAR_TOP__{ts}.pcd.bin",
    camera_file=lambda log, ts: f"samples/CAM_FRONT/{log}__CAM_FRONT__{ts}.png",
    map_file=lambda token: f"maps/{token}.png",
    log_record=lambda seq, name: {"logfile": name, "vehicle": "n008",
                                  "date_captured": name[5:15], "location": "boston-seaport"},
    log_name=_log_name,
    scene_name=lambda seq, t0, t1: f"scene-{seq.index + 1:04d}",
)
