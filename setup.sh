#!/usr/bin/env bash
# Set up omnimap on a fresh Debian machine with Python 3.11 (idempotent; run it as often as you like):
#   1. the system library both Open3D builds need (libusb-1.0),
#   2. a virtual environment in .venv,
#   3. torch (default: the 2.13.0 CPU wheel this project is tested with),
#   4. omnimap itself (editable) with the CPU build of Open3D and the test tools.
# GPU machines: OMNIMAP_OPEN3D=cuda bash setup.sh, with a CUDA torch (README, "Installing").
set -euo pipefail
cd "$(dirname "$0")"

torch_spec=${OMNIMAP_TORCH:-torch==2.13.0}
open3d_extra=${OMNIMAP_OPEN3D:-cpu}   # cpu -> open3d-cpu, cuda -> open3d (never both)
python=${PYTHON:-python3}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  sudo=""
  if [ "$(id -u)" -ne 0 ]; then sudo="sudo"; fi
  echo "setup.sh: installing libusb-1.0-0 (needed to import open3d)"
  $sudo apt-get update -qq
  $sudo apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  "$python" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# shellcheck disable=SC2086  # torch_spec may carry pip options (an index URL)
.venv/bin/python -m pip install --quiet $torch_spec
.venv/bin/python -m pip install --quiet -e ".[${open3d_extra},test]"
echo "setup.sh: ready (.venv/bin/omnimap)"
