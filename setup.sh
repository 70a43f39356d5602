#!/usr/bin/env bash
# Sets up everything this project needs on a fresh Debian machine with Python 3.11:
# the system library Open3D's wheel links against (libusb-1.0), and a virtual
# environment in .venv with the project installed in editable mode.
#   ./setup.sh          runtime only
#   ./setup.sh --dev    with the test tools
set -euo pipefail
cd "$(dirname "$0")"

extras=""
[ "${1:-}" = "--dev" ] && extras="[dev]"

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "setup: installing libusb-1.0 (needed by Open3D)"
    if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
fi

if ! command -v gcc >/dev/null 2>&1; then
    echo "setup: installing gcc (it builds the compiled core, setup.py)"
    if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq gcc libc6-dev >/dev/null
fi

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv with $($PYTHON --version)"
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
echo "setup: installing the project${extras:+ with $extras}, building its compiled core (first time takes a few minutes)"
.venv/bin/python -m pip install -q -e ".${extras}"
.venv/bin/python -c "import open3d, gtsam, rosbags" >/dev/null
# An editable install leaves the project's own modules uncompiled, and where
# PYTHONDONTWRITEBYTECODE is set (CI images, containers) every run and helper process would
# compile them again: about 0.2 s of each start-up.
.venv/bin/python -m compileall -q lio features factors loop >/dev/null
echo "setup: compiling the 2D numba kernels once, on a short simulated bag (about a minute on 2 cores)"
.venv/bin/python -m lio.runtime.warmup || echo "setup: warm-up failed; the first run compiles its kernels instead"
echo "setup: done in ${SECONDS} s ($(du -sh .venv 2>/dev/null | cut -f1) in .venv). Run: .venv/bin/lio --help, or activate it: source .venv/bin/activate"
