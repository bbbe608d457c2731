#!/usr/bin/env bash
# CI: pymeshlab, the MeshLab 2025.07 GUI and the shapespace MeshLab plugin in the given
# virtual environment.
#   bash .ci/meshlab.sh VENV      (.ci/run calls it with .ci-venv activated)
# Installs the Debian build dependencies (Qt 5 headers and moc, GLEW, Eigen) and what
# the GUI check needs (Xvfb, xdotool, ImageMagick), pymeshlab from PyPI, and builds
# both plugins (python -m shapespace_meshlab build, build-gui, build --precision float):
# double against pymeshlab's own libmeshlab-common, float against the single-precision
# MeshLab GUI, built first from ../shared/vendor into $SHAPESPACE_MESHLAB_GUI_DIR (.ci/run
# points it inside the checkout and removes it at each run). The MeshLab tests
# (tests/test_meshlab_*.py, the GUI ones included) then fail instead of skipping here.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:?usage: .ci/meshlab.sh VENV}
PY="$VENV/bin/python"

# mark this environment first: from here on a missing plugin is a test failure
mkdir -p "$VENV/share/shapespace_meshlab"
echo "set up by .ci/meshlab.sh" > "$VENV/share/shapespace_meshlab/CI_REQUIRED"
echo "set up by .ci/meshlab.sh" > "$VENV/share/shapespace_meshlab/CI_GUI_REQUIRED"

SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
PKGS="cmake g++ qtbase5-dev libqt5opengl5-dev libglew-dev libeigen3-dev xvfb xdotool imagemagick"
if ! dpkg -s $PKGS >/dev/null 2>&1; then
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q $PKGS
fi

# .ci/run installed the project already; a bare VENV gets it here
"$PY" -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('shapespace_meshlab') is None)" \
  || "$PY" -m pip install --quiet -e ".[test]"
"$PY" -m pip install --quiet "pymeshlab==2025.7.post1"
start=$(date +%s)
"$PY" -m shapespace_meshlab build --jobs 2
echo "MeshLab plugin (double, pymeshlab) built in $(( $(date +%s) - start )) s: $("$PY" -m shapespace_meshlab path)"
start=$(date +%s)
"$PY" -m shapespace_meshlab build-gui --jobs 2
echo "MeshLab 2025.07 GUI built in $(( $(date +%s) - start )) s: ${SHAPESPACE_MESHLAB_GUI_DIR:-~/.cache/shapespace-meshlab-gui}"
start=$(date +%s)
"$PY" -m shapespace_meshlab build --precision float --jobs 2
echo "MeshLab plugin (float, the GUI) built in $(( $(date +%s) - start )) s: $("$PY" -m shapespace_meshlab path --precision float)"
# smoke test: the plugin loads into pymeshlab and its filters are methods
"$PY" -c "import pymeshlab, shapespace_meshlab; assert hasattr(pymeshlab.MeshSet, 'fit_statistical_shape_model'); print('pymeshlab', shapespace_meshlab.plugin_path)"
