#!/usr/bin/env bash
# Set up safeset on a fresh Debian/Ubuntu machine with Python 3.11: system libraries, then a virtual
# environment (.venv, or $SAFESET_VENV) with the package and its pipeline + test extras from pyproject.
# Usage: bash scripts/setup.sh [--fresh]     (--fresh deletes and rebuilds the environment)
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${SAFESET_VENV:-.venv}"
python="${PYTHON:-python3.11}"
command -v "$python" >/dev/null || python=python3

# open3d needs libusb and libgomp, MuJoCo's headless rendering (robosuite, MUJOCO_GL=egl) EGL with Mesa's
# drivers; the inspector's headless browser test needs chromium (best effort: without it that one test
# skips and says why).
sudo_cmd=""
[ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
libs="$(ldconfig -p 2>/dev/null || true)"
if ! grep -q libusb-1.0.so.0 <<<"$libs" || ! grep -q libgomp.so.1 <<<"$libs" || ! grep -q libEGL_mesa.so.0 <<<"$libs"; then
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq libusb-1.0-0 libgomp1 libegl1 libegl-mesa0 \
    libgl1-mesa-dri >/dev/null
fi
if ! command -v chromium >/dev/null; then
  { $sudo_cmd apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq chromium >/dev/null; } \
    || echo "safeset: warning: could not install chromium; tests/test_inspect.py's browser test will skip" >&2
fi

if [ "${1:-}" = "--fresh" ]; then
  rm -rf "$venv"
fi
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install -q --upgrade pip
"$venv/bin/python" -m pip install -q -e ".[dev]"
# robosuite without its pins (see the sim extra in pyproject.toml: its mink==0.0.5 would force numpy<2).
"$venv/bin/python" -m pip install -q --no-deps "robosuite==1.5.2"
echo "safeset: environment ready in $venv ($("$venv/bin/python" --version))"
