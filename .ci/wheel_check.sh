#!/usr/bin/env bash
# The wheel on its own: bash .ci/wheel_check.sh WHEEL [SHARED]
#
# Installs WHEEL (with its [meshlab] extra: pymeshlab) into a fresh virtual environment in a
# temporary folder outside the checkout, and from that folder, as a user who never saw the
# repository: shapespace demo; shapespace models build --from SHARED/data/ict-facekit/FaceXModel
# into an empty store (SHAPESPACE_HOME); shapespace fit ict-global of a real scan with --head;
# python -m shapespace_meshlab build (the C++ sources ship in the wheel, the MeshLab headers come
# from SHARED/vendor) and the plugin loaded into pymeshlab. Fails if the wheel is 5 MB or more,
# or if any of it imports shapespace from anywhere but that environment.
# SHARED defaults to ../shared beside the checkout. Needs cmake, g++ and the Qt 5 headers
# (.ci/meshlab.sh installs them). Prints the seconds of each step.
set -euo pipefail
WHEEL=$(realpath "${1:?usage: bash .ci/wheel_check.sh WHEEL [SHARED]}")
ROOT=$(cd "$(dirname "$0")/.." && pwd)
SHARED=$(realpath "${2:-$ROOT/../shared}")
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
MAX_BYTES=$((5 * 1024 * 1024))

fail() { echo "wheel_check: FAIL: $*" >&2; exit 1; }
T0=$(date +%s)
step() { echo "wheel_check: [$(( $(date +%s) - T0 )) s] $*"; }

size=$(stat -c %s "$WHEEL")
[ "$size" -lt "$MAX_BYTES" ] || fail "$(basename "$WHEEL") is $size bytes, not under 5 MB"
step "$(basename "$WHEEL"): $size bytes (under $MAX_BYTES)"

WORK=$(mktemp -d /tmp/shapespace-wheel-check.XXXXXX)
case "$WORK/" in "$ROOT"/*) fail "the temporary folder $WORK is inside the checkout";; esac
trap 'rm -rf "$WORK"' EXIT
"$PY" -m venv "$WORK/venv"
V="$WORK/venv/bin"
"$V/python" -m pip install --quiet --upgrade pip || echo "pip upgrade skipped"
"$V/python" -m pip install --quiet "$WHEEL[meshlab]"
step "installed into $WORK/venv"

cd "$WORK"
unset PYTHONPATH SHAPESPACE_PYTHON SHAPESPACE_MESHLAB_PLUGIN_DIR SHAPESPACE_MESHLAB_SOURCE VIRTUAL_ENV
export PATH="$V:$PATH" SHAPESPACE_HOME="$WORK/store" PYTHONNOUSERSITE=1
# the core and the MeshLab package come from the wheel, not from the checkout (no editable finder here)
python - "$WORK/venv" <<'PYEOF'
import importlib.util, sys
from pathlib import Path
venv = Path(sys.argv[1]).resolve()
for name in ("shapespace", "shapespace_meshlab"):
    origin = Path(importlib.util.find_spec(name).origin).resolve()
    assert venv in origin.parents, f"{name} imported from {origin}, not from {venv}"
    print(f"wheel_check: {name} from {origin.parent}")
PYEOF

shapespace demo --out demo
ls demo/fit_*.ply >/dev/null || fail "shapespace demo wrote no fit: $(ls demo)"
step "shapespace demo"

shapespace models build --from "$SHARED/data/ict-facekit/FaceXModel"
shapespace models list
step "shapespace models build --from FaceXModel (store $SHAPESPACE_HOME)"

SCAN=$SHARED/data/scans/meshmonk/DemoFace_10K.obj
shapespace fit ict-global "$SCAN" -o fit.ply --head head.glb --report fit.json
python - <<'PYEOF'
import json
import os
r = json.load(open("fit.json"))
print("wheel_check: fit", {k: v for k, v in r.items() if isinstance(v, (int, float, str))})
assert os.path.getsize("fit.ply") > 0 and os.path.getsize("head.glb") > 0, "no fit.ply or head.glb"
PYEOF
step "shapespace fit ict-global DemoFace_10K.obj --head head.glb"

python -m shapespace_meshlab build --meshlab-source "$SHARED/vendor/meshlab-2025.07" --jobs 2
python -c "import pymeshlab, shapespace_meshlab; assert hasattr(pymeshlab.MeshSet, 'fit_statistical_shape_model'); print('wheel_check: plugin', shapespace_meshlab.plugin_path)"
step "python -m shapespace_meshlab build, loaded into pymeshlab"
step "passed"
