"""The front camera: real calibrations of each dataset's CAM_FRONT and a simple image.

The image is a flat rendering (sky over road, horizon where the camera's calibration
puts it); it has the real size, so projections of boxes land where a converter expects.
It is the same for every frame, so it is encoded once.
"""

from __future__ import annotations

import io
from functools import lru_cache

import numpy as np

from .poses import quat_to_matrix

# CAM_FRONT (camera -> ego) and intrinsics like the real cars: Lyft from
# shared/realdata/lyft_v1.01_sample; nuScenes from the v1.0 CAM_FRONT calibration.
CAMERA = {
    "lyft": {"translation": [1.5039405282244198, -0.02676183592864872, 1.6584901808053665],
             "rotation": [0.5090416344726354, -0.49422295323980653, 0.4930125688749941, -0.5035463174283287],
             "camera_intrinsic": [[1109.05239567, 0.0, 957.849065461], [0.0, 1109.05239567, 539.672710373],
                                  [0.0, 0.0, 1.0]],
             "size": (1920, 1080)},
    "nuscenes": {"translation": [1.70079118954, 0.0159456324149, 1.51095763913],
                 "rotation": [0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755],
                 "camera_intrinsic": [[1266.417203046554, 0.0, 816.2670197447984],
                                      [0.0, 1266.417203046554, 491.50706579294757], [0.0, 0.0, 1.0]],
                 "size": (1600, 900)},
}


@lru_cache(maxsize=2)
def front_image_png(fmt: str) -> bytes:
    """PNG bytes of the front image for ``fmt`` (width x height of the real camera)."""
    from PIL import Image

    cam = CAMERA[fmt]
    w, h = cam["size"]
    k = np.asarray(cam["camera_intrinsic"])
    r = quat_to_matrix(cam["rotation"])  # camera -> ego
    # horizon row: where a far point straight ahead (ego +x) projects
    d = r.T @ np.array([1.0, 0.0, 0.0])
    horizon = int(np.clip(k[1, 1] * d[1] / d[2] + k[1, 2], 0, h))
    rows = np.arange(h)[:, None]
    sky = np.array([150, 180, 215], np.float64)
    road = np.array([85, 85, 90], np.float64)
    t = np.clip((rows - horizon) / max(h - horizon, 1), 0, 1)
    col = np.where(rows < horizon, sky * (0.85 + 0.15 * rows / max(horizon, 1)), road * (1.0 - 0.3 * t))
    img = np.broadcast_to(col[:, None, :], (h, w, 3)).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG", optimize=False)
    return buf.getvalue()


@lru_cache(maxsize=1)
def map_png() -> bytes:
    """A small placeholder semantic-prior raster (the SDKs need the file to exist)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.zeros((64, 64), np.uint8)).save(buf, format="PNG")
    return buf.getvalue()
