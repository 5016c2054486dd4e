#!/usr/bin/env bash
# Idempotent set-up: Debian libraries (open3d, headless chromium), .venv, CPU torch, cdrgp editable.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

need_debs=()
# open3d's libraries; chromium + chromium-driver for the HMI browser test.
for lib in libusb-1.0-0 libgl1 libegl1 libgomp1 libudev1 chromium chromium-driver; do
  dpkg -s "$lib" >/dev/null 2>&1 || need_debs+=("$lib")
done
if [ ${#need_debs[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${need_debs[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_debs[@]}"
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
stamp=.venv/.cdrgp-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ scripts/setup.sh -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # Pinned CPU build first: an open range would pull a multi-GB CUDA build.
  .venv/bin/python -m pip install -q torch==2.13.0
  .venv/bin/python -m pip install -q -e '.[dev,spconv,ray,viz]'
  touch "$stamp"
fi
echo "setup: ok ($(.venv/bin/python --version))"
