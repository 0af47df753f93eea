#!/usr/bin/env bash
# Install modest-bench with everything the demo and the tests use.
# The two SDKs go in with --no-deps: their declared dependencies pull opencv-python
# (which fights nuscenes-devkit's opencv-python-headless over cv2), black, flake8 and
# pytest; their real runtime needs are modest-bench's own dependencies.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -q -e ".[all]"
python -m pip install -q --no-deps -r requirements-sdk.txt
# OpenPCDet's database sampler imports SharedArray (built from source); the tests that run
# OpenPCDet stand it in where it did not build
python -m pip install -q "SharedArray>=3.2" || echo "install.sh: SharedArray did not build; the OpenPCDet tests stand it in" >&2
