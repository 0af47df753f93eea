"""Lyft Level 5 (v1.01) layout and names.

::

    RAW/v1.01-train/*.json               the 13 tables (LyftDataset json_path)
    RAW/lidar/host-a101_lidar0_<ts>.bin  LIDAR_TOP, float32 (N, 5): x y z intensity 1, sensor frame
    RAW/images/host-a101_cam3_<ts>.png   CAM_FRONT, 1920 x 1080
    RAW/maps/map_raster_palo_alto.png    placeholder semantic-prior raster

Load with ``LyftDataset(data_path=RAW, json_path=RAW / "v1.01-train")``. Keyframes at
5 Hz (Lyft's LiDAR keyframe rate); the annotation ``visibility_token`` is empty, as in
the real tables.
"""

from __future__ import annotations

import time

from .tables import FormatSpec

TABLES_DIR = "v1.01-train"

CATEGORIES = tuple((n, "") for n in ("car", "pedestrian", "animal", "other_vehicle", "bus", "motorcycle",
                                      "truck", "emergency_vehicle", "bicycle"))
ATTRIBUTES = ("object_action_driving_straight_forward", "object_action_parked", "object_action_walking",
              "object_action_standing", "is_stationary", "object_action_stopped", "object_action_left_turn",
              "object_action_right_turn", "object_action_lane_change_left", "object_action_lane_change_right",
              "object_action_running", "object_action_gliding_on_wheels", "object_action_reversing",
              "object_action_u_turn", "object_action_sitting", "object_action_loss_of_control",
              "object_action_abnormal_or_traffic_violation", "object_action_other_motion")


def _attribute(category, moving, parked):
    if category == "pedestrian":
        return "object_action_walking" if moving else "object_action_standing"
    if moving:
        return "object_action_driving_straight_forward"
    return "object_action_parked" if parked else "is_stationary"


def _date(ts_us):
    return time.strftime("%Y-%m-%d", time.gmtime(ts_us / 1e6))


SPEC = FormatSpec(
    name="lyft",
    tables_dir=TABLES_DIR,
    categories=CATEGORIES,
    # clutter (bins, cones, barriers) is not in Lyft's taxonomy, so it stays unannotated
    category_of={c: c for c, _ in CATEGORIES if c != "animal"},
    attributes=ATTRIBUTES,
    attribute_of=_attribute,
    visibility_token="",
    lidar_fileformat="bin",
    camera_fileformat="png",
    lidar_file=lambda log, ts, key: f"lidar/host-a101_lidar0_{ts}.bin",
    camera_file=lambda log, ts: f"images/host-a101_cam3_{ts}.png",
    map_file=lambda token: "maps/map_raster_palo_alto.png",
    log_record=lambda seq, name: {"logfile": name, "vehicle": "a101", "date_captured": _date(seq.scans[0].timestamp),
                                  "location": "Palo Alto"},
    log_name=lambda seq, ts: f"host-a101-lidar0-{ts}",
    scene_name=lambda seq, t0, t1: f"host-a101-lidar0-{t0}-{t1}",
)
