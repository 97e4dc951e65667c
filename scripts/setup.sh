#!/usr/bin/env bash
# One-step set-up on a fresh machine of this kind, then run a job:
#   bash scripts/setup.sh demo    # install, then run the main job (`dhlearn demo`)
#   bash scripts/setup.sh test    # install, then run the test suite
# Installs Debian packages the tests need (once), a virtual environment in .venv with the
# CPU build of torch first (so no CUDA build is pulled), and dhlearn in editable mode.
set -euo pipefail
cd "$(dirname "$0")/.."
job="${1:-demo}"; shift || true

# check_urdf for the URDF tests; ROS 1 (Debian 12's packages, built for Python 3.11) for the
# optional ROS bridge and its test. The venv must stay on Python 3.11 to match Debian's rospy.
# gcc builds dhlearn's small-batch C core (setup.py; without it dhlearn installs on the torch path).
# The C firmware (firmware/, docs/firmware.md): the Cortex-M cross compiler and its C library,
# QEMU for the emulated board, gdb-multiarch to debug it.
APT_PACKAGES=(
    gcc liburdfdom-tools
    gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm gdb-multiarch
    ros-core python3-rospy python3-roslaunch ros-robot-state-publisher python3-tf2-ros
    python3-sensor-msgs python3-trajectory-msgs python3-geometry-msgs python3-std-msgs
    python3-std-srvs python3-diagnostic-msgs
)
missing=()
for p in "${APT_PACKAGES[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv"
    "$PY" -m venv .venv
fi
# the CPU build of torch first: a bare `torch` requirement would pull a multi-GB CUDA build
.venv/bin/python -c "import torch" 2>/dev/null || .venv/bin/pip install -q torch==2.13.0
.venv/bin/pip install -q -e ".[dev]"

case "$job" in
    demo) exec .venv/bin/dhlearn demo "$@" ;;
    # one worker per core, a test file per worker (files share their module fixtures: firmware
    # builds, QEMU, exports); DHLEARN_TEST_WORKERS=0 runs in this process
    test) exec .venv/bin/python -m pytest -q -n "${DHLEARN_TEST_WORKERS:-auto}" --dist loadfile "$@" ;;
    none) echo "setup: done (.venv ready)" ;;
    *) echo "usage: bash scripts/setup.sh demo|test|none [args]" >&2; exit 2 ;;
esac
