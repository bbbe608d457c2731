#!/usr/bin/env bash
# The bpy environment of the Blender tests: bash .ci/blender.sh VENV
#
# .ci/run creates VENV (empty, pip upgraded), runs this, then exports
# SHAPESPACE_BLENDER_PYTHON=VENV/bin/python for tests/test_blender_addon.py.
# Installs Blender 4.5 LTS as a Python module (bpy from PyPI, which pins numpy
# 1.26), scipy < 1.14 (the version the extension zips bundle) and the core with
# its test extras; the system libraries bpy links come from apt when missing.
set -euo pipefail
VENV=${1:?usage: bash .ci/blender.sh VENV}
cd "$(dirname "$0")/.."
PY="$VENV/bin/python"

"$PY" -m pip install --quiet "numpy>=1.26,<2" "scipy>=1.11,<1.14" bpy==4.5.4
# lets blender_addon/build.py build the core's wheel without an isolated build environment
"$PY" -m pip install --quiet "setuptools>=77" wheel
"$PY" -m pip install --quiet -e ".[test]"

check() { timeout 120 "$PY" -c "import bpy, numpy; assert numpy.__version__.startswith('1.'), numpy.__version__; print('bpy', bpy.app.version_string, '/ numpy', numpy.__version__)"; }
if ! check 2>/tmp/shapespace-bpy-import.log; then
  # libGL, X11 and friends: present on desktops, missing on a bare Debian/Ubuntu
  cat /tmp/shapespace-bpy-import.log >&2
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
    libgl1 libx11-6 libxi6 libxrender1 libxfixes3 libxext6 libxkbcommon0 libsm6 libice6
  check
fi
