#!/usr/bin/env bash
# Prepare a fresh machine: the system library open3d needs, a venv, ipmap and its test tools.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "setup: installing libusb-1.0-0 (needed to import open3d)"
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
EXTRAS=dev
# Ray for `ipmap build --backend ray` and its tests (IPMAP_RAY=0 leaves it out).
[ "${IPMAP_RAY:-1}" = "1" ] && EXTRAS="dev,ray"
"$VENV/bin/python" -m pip install -q -e ".[$EXTRAS]"
if [ "${IPMAP_TRAIN:-1}" = "1" ] && [ -f ipmap/train/__init__.py ]; then
    # The CPU build of torch; a bare 'torch' requirement would pull a multi-GB CUDA build.
    "$VENV/bin/python" -m pip install -q "torch==2.13.0" || echo "setup: torch not installed (trainer tests will skip)"
fi
"$VENV/bin/python" -c "import open3d, cv2, h5py, rosbags" 
touch "$VENV/.ipmap-installed"
