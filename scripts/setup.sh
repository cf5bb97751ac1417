#!/usr/bin/env bash
# Prepare a fresh machine.  Usage: scripts/setup.sh core|full
#   core: the system library open3d needs, a venv and ipmap with its core dependencies (what
#         `make demo` and every command but train / predict / build --backend ray need)
#   full: core, plus the test tools, Ray (IPMAP_RAY=0 leaves it out) and the CPU build of torch
#         (IPMAP_TRAIN=0 leaves it out): what `make test` and CI need
# pip's own output goes to $VENV/setup.log (its tail is printed when a step fails).
set -euo pipefail
cd "$(dirname "$0")/.."
LEVEL=${1:-core}
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
case "$LEVEL" in core|full) ;; *) echo "usage: $0 core|full" >&2; exit 2 ;; esac

# Not grep -q: it would stop reading early, ldconfig would die of SIGPIPE, and pipefail would
# then report the library missing when it is there.
if ! ldconfig -p 2>/dev/null | grep 'libusb-1.0.so.0' >/dev/null; then
    echo "setup: installing libusb-1.0-0 (the system library open3d needs)"
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: creating the virtual environment $VENV"
    "$PYTHON" -m venv "$VENV"
fi
LOG="$VENV/setup.log"
: >"$LOG"

# Runs pip quietly, timing it; on failure shows what pip said.
pip_step() {
    local what=$1
    shift
    local t0=$SECONDS
    echo "setup: $what"
    if ! "$VENV/bin/python" -m pip install --no-input --progress-bar off "$@" >>"$LOG" 2>&1; then
        echo "setup: failed: $what; the end of $LOG:" >&2
        tail -n 25 "$LOG" >&2
        return 1
    fi
    echo "setup:   done in $((SECONDS - t0)) s"
}

EXTRAS=""
if [ "$LEVEL" = full ]; then
    EXTRAS="dev"
    # Ray for `ipmap build --backend ray` and its tests.
    [ "${IPMAP_RAY:-1}" = "1" ] && EXTRAS="dev,ray"
fi
if [ -n "$EXTRAS" ]; then
    pip_step "installing ipmap with [$EXTRAS] (editable)" -e ".[$EXTRAS]"
else
    pip_step "installing ipmap and its core dependencies (editable; numpy, scipy, open3d, \
OpenCV, h5py, rosbags, ...)" -e .
fi
if [ "$LEVEL" = full ] && [ "${IPMAP_TRAIN:-1}" = "1" ] && [ -f ipmap/train/__init__.py ]; then
    # The CPU build of torch; a bare 'torch' requirement would pull a multi-GB CUDA build.
    pip_step "installing torch 2.13.0 (CPU) for ipmap train" "torch==2.13.0" \
        || echo "setup: torch not installed (trainer tests will skip)"
fi
"$VENV/bin/python" -c "import open3d, cv2, h5py, rosbags"
# The C kernels are optional (built when a C compiler is there); say which ones run.
"$VENV/bin/python" -c "
from ipmap.formats import _ckernels as text, png16
from ipmap.fusion import _ckernels as fusion
from ipmap.maps import _ckernels as maps
built = {'fusion': fusion.load(), 'map': maps.load(), 'text-map': text.load()}
c = [k for k, ok in built.items() if ok]
missing = [k for k, ok in built.items() if not ok]
print('setup: compiled kernels: C for ' + (', '.join(c) or 'none') + (
    '; numba for ' + ', '.join(missing) + ' (the C libraries did not build: no C compiler? '
    'Each command starts 0.3-0.5 s slower, with the same results)' if missing else ''))
print('setup: 16-bit PNG depth: ' + ('ipmap\'s reader (libdeflate + C)' if png16.load() else
    'OpenCV (the C reader did not build; decoding is about 2.5x slower, same pixels)'))"
touch "$VENV/.ipmap-core"
[ "$LEVEL" = full ] && touch "$VENV/.ipmap-full"
echo "setup: $LEVEL set-up ready in $VENV (run commands as $VENV/bin/ipmap, or first: \
source $VENV/bin/activate)"
