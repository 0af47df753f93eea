"""Protocol: presets, JSON round trip, rejection of unknown keys and bad values."""

from __future__ import annotations

import json

import pytest

from modest_bench.errors import ConfigError
from modest_bench.evaluation.protocol import PRESETS, Protocol, get_protocol


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name):
    p = PRESETS[name]
    again = Protocol.from_dict(json.loads(json.dumps(p.to_dict())))
    assert again == p
    assert again.name == name


def test_paper_protocol():
    p = get_protocol("modest-lyft")
    assert p.to_dict() == {
        "name": "modest-lyft", "ranges": [[0, 30], [30, 50], [50, 80], [0, 80]],
        "range_axis": "camera_z", "range_mode": "hard", "iou": [0.25, 0.5],
        "classes": ["Car", "Truck", "Pedestrian", "Cyclist"], "interp": ["r40", "r11"]}
    assert p.range_labels == ["0-30", "30-50", "50-80", "0-80"]
    assert p.iou_labels == ["0.25", "0.5"]
    assert get_protocol() == p
    assert "Van" in get_protocol("kitti").classes


def test_overrides_and_frozen():
    p = get_protocol("modest-nuscenes", range_mode="soft", iou=[0.7])
    assert p.range_mode == "soft" and p.iou == (0.7,) and p.name == "modest-nuscenes"
    with pytest.raises(Exception):
        p.iou = (0.1,)  # frozen
    assert get_protocol(p.to_dict()) == p


@pytest.mark.parametrize("bad", [
    {"ranges": [[0, 30]], "extra": 1},
    {"iou_threshold": [0.5]},
])
def test_unknown_keys_rejected(bad):
    with pytest.raises(ConfigError, match="Unknown protocol key"):
        Protocol.from_dict(bad)


@pytest.mark.parametrize("key, value", [
    ("ranges", [[30, 0]]), ("ranges", []), ("ranges", [[0, float("inf")]]), ("ranges", "0-30"),
    ("iou", [0.0]), ("iou", [1.5]), ("iou", [0.5, 0.5]), ("iou", []),
    ("range_mode", "medium"), ("range_axis", "lidar_x"), ("interp", ["r20"]), ("classes", []),
    ("classes", "Car"),
])
def test_bad_values_rejected(key, value):
    with pytest.raises(ConfigError, match=f"'{key}' parameter of Protocol"):
        Protocol.from_dict({key: value})


def test_unknown_preset():
    with pytest.raises(ConfigError, match="'protocol' parameter"):
        get_protocol("waymo")
