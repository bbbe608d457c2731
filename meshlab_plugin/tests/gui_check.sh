#!/usr/bin/env bash
# The shapespace plugin in the real MeshLab 2025.07 GUI (single precision, as released),
# used as a user would, under a virtual X server:
#
#   bash meshlab_plugin/tests/gui_check.sh OUT_DIR
#
# 1. builds (or reuses) the MeshLab GUI from ../shared/vendor/meshlab-2025.07 in a cache
#    folder outside the repository ($SHAPESPACE_MESHLAB_GUI_DIR, default
#    ~/.cache/shapespace-meshlab-gui) and the float plugin against it;
# 2. installs the plugin as a user does, into a fresh user's extra plugins folder
#    ($HOME/.local/share/VCG/MeshLab_64bit_fp/MeshLabExtraPlugins/2025.07, HOME a temporary
#    folder), with `python -m shapespace_meshlab install-gui` (which first checks that it loads);
# 3. starts MeshLab under Xvfb with a scan from ../shared/data, answers the usage-statistics
#    question with No, opens Filters > Remeshing, Simplification and Reconstruction, finds
#    "Fit Statistical Shape Model", opens its dialog, chooses the model with the dialog's file
#    chooser, presses Apply, and saves the project (File > Save Project As, the fit layer as PLY);
# 4. writes OUT_DIR/filters_menu.png, dialog.png, fitted.png, result.json (fit_layer_vertices
#    read from the saved fit layer, MeshLab's log lines of the filter, ...) and meshlab.log.
#
# Exit status 0 only when all of it held. Every step waits on a window title or a log line
# (GUI_CHECK_TIMEOUT seconds each, default 180), not on fixed sleeps only. MeshLab runs
# without a network where `unshare -n` works (root), and its update check is marked done for
# today in the fresh user's settings: it sends nothing anywhere.
#
# Needs: the project installed in $PYTHON (default: python on PATH), cmake, g++, Debian's
# qtbase5-dev libqt5opengl5-dev libglew-dev libeigen3-dev, and xvfb xdotool imagemagick.
# Environment: GUI_CHECK_MODEL=FILE uses that model instead of training the ICT PCA model;
# GUI_CHECK_KEEP=1 keeps the temporary folder; GUI_CHECK_PLUGIN_ARCHIVE=FILE installs the plugin of that
# release archive (shapespace-meshlab-plugin-2025.07-linux.tar.gz) instead of the one built in step 1.
set -euo pipefail

OUT_ARG=${1:?usage: meshlab_plugin/tests/gui_check.sh OUT_DIR}
mkdir -p "$OUT_ARG"
OUT=$(cd "$OUT_ARG" && pwd)
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
PY=${PYTHON:-$(command -v python || command -v python3)}
SHARED=${SHAPESPACE_SHARED:-$ROOT/../shared}
SCAN=$SHARED/data/scans/meshmonk/DemoFace_10K.obj
ICT=$SHARED/data/ict-facekit/ict_narrow_face_mm.npz
TIMEOUT=${GUI_CHECK_TIMEOUT:-180}
T0=$(date +%s)

fail() { echo "gui_check: FAIL: $*" >&2; exit 1; }
step() { echo "gui_check: [$(( $(date +%s) - T0 )) s] $*"; }

for tool in Xvfb xdotool import; do
  command -v "$tool" >/dev/null || fail "$tool not found: apt-get install -y xvfb xdotool imagemagick"
done
[ -f "$SCAN" ] || fail "no scan $SCAN (the shared data, ../shared/data)"
rm -f "$OUT"/filters_menu.png "$OUT"/dialog.png "$OUT"/fitted.png "$OUT"/result.json "$OUT"/meshlab.log

# ---- 1. the GUI and the plugin (reused when built)
step "MeshLab GUI (built once into ${SHAPESPACE_MESHLAB_GUI_DIR:-~/.cache/shapespace-meshlab-gui})"
MESHLAB=$("$PY" -m shapespace_meshlab build-gui)
[ -x "$MESHLAB" ] || fail "no MeshLab program at $MESHLAB"
step "float plugin"
"$PY" -m shapespace_meshlab build --precision float

# ---- 2. a fresh user with the plugin installed
WORK=$(mktemp -d /tmp/shapespace-gui-check.XXXXXX)
XVFB_PID=""; ML_PID=""
cleanup() {
  [ -n "$ML_PID" ] && kill "$ML_PID" 2>/dev/null || true
  [ -n "$XVFB_PID" ] && kill "$XVFB_PID" 2>/dev/null || true
  if [ "${GUI_CHECK_KEEP:-0}" = "1" ]; then echo "gui_check: kept $WORK"; else rm -rf "$WORK"; fi
}
trap cleanup EXIT
export HOME=$WORK/home
unset XDG_DATA_HOME XDG_CONFIG_HOME XDG_CACHE_HOME SHAPESPACE_PYTHON
mkdir -p "$HOME/.config/VCG"
export LANG=C.UTF-8 LC_ALL=C.UTF-8
# the update check at start is marked done for today (MeshLab checks once a day)
printf '[General]\nlastTimeMeshLabVersionCheckedOnStart=%s\n' "$(LC_ALL=C date '+%a %b %-d %Y')" \
  > "$HOME/.config/VCG/MeshLab_64bit_fp.conf"
PLUGIN_DIR=$HOME/.local/share/VCG/MeshLab_64bit_fp/MeshLabExtraPlugins/2025.07
if [ -n "${GUI_CHECK_PLUGIN_ARCHIVE:-}" ]; then
  # the release archive's plugin (python -m shapespace_release), installed as a user installs a download
  step "install-gui --plugin from $(basename "$GUI_CHECK_PLUGIN_ARCHIVE") (checks that it loads first)"
  mkdir -p "$WORK/archive"
  tar -xzf "$GUI_CHECK_PLUGIN_ARCHIVE" -C "$WORK/archive"
  ARCHIVED=$(find "$WORK/archive" -name libfilter_shapespace.so | head -1)
  [ -n "$ARCHIVED" ] || fail "no libfilter_shapespace.so in $GUI_CHECK_PLUGIN_ARCHIVE"
  "$PY" -m shapespace_meshlab install-gui --precision float --plugin "$ARCHIVED"
  cmp -s "$ARCHIVED" "$PLUGIN_DIR/libfilter_shapespace.so" || fail "install-gui did not install the archive's plugin"
else
  step "install-gui (checks that the plugin loads first)"
  "$PY" -m shapespace_meshlab install-gui --precision float
fi
[ -f "$PLUGIN_DIR/libfilter_shapespace.so" ] || fail "install-gui did not install into $PLUGIN_DIR"

if [ -n "${GUI_CHECK_MODEL:-}" ]; then
  MODEL=$(cd "$(dirname "$GUI_CHECK_MODEL")" && pwd)/$(basename "$GUI_CHECK_MODEL")
else
  MODEL=$WORK/ict_pca.npz
  step "training the model (shapespace train ict_narrow_face_mm.npz)"
  "$PY" -m shapespace train "$ICT" -o "$MODEL" >/dev/null
fi
MODEL_VERTICES=$("$PY" -c "import shapespace, sys; print(shapespace.load_model(sys.argv[1]).n_vertices)" "$MODEL")
PROJECT_DIR=$OUT/project
rm -rf "$PROJECT_DIR"; mkdir -p "$PROJECT_DIR"
PROJECT=$PROJECT_DIR/gui_fit.mlp
FIT_PLY=$PROJECT_DIR/DemoFace_10K_fit.ply

# ---- 3. MeshLab under Xvfb
# Xvfb picks a free display itself and writes its number to fd 9
Xvfb -displayfd 9 -screen 0 1600x1000x24 -nolisten tcp 9>"$WORK/display" >"$WORK/xvfb.log" 2>&1 &
XVFB_PID=$!
end=$(( $(date +%s) + TIMEOUT ))
until [ -s "$WORK/display" ] || [ "$(date +%s)" -ge "$end" ]; do
  kill -0 "$XVFB_PID" 2>/dev/null || fail "Xvfb exited: $(cat "$WORK/xvfb.log")"
  sleep 0.2
done
[ -s "$WORK/display" ] || fail "Xvfb gave no display in $TIMEOUT s: $(cat "$WORK/xvfb.log")"
export DISPLAY=:$(tr -dc '0-9' < "$WORK/display")
xdotool getdisplaygeometry >/dev/null 2>&1 || fail "no X server on $DISPLAY: $(cat "$WORK/xvfb.log")"

NET="none"
ISOLATE=()
if unshare -n true 2>/dev/null; then ISOLATE=(unshare -n); NET="isolated (unshare -n)"; fi
step "starting MeshLab ($MESHLAB), network: $NET"
(cd "$WORK" && exec env LIBGL_ALWAYS_SOFTWARE=1 QT_QPA_PLATFORMTHEME= "${ISOLATE[@]}" "$MESHLAB" "$SCAN") \
  >"$OUT/meshlab.log" 2>&1 &
ML_PID=$!

# waits until a visible window's title matches the regular expression $1; prints its id
wait_window() {
  local end=$(( $(date +%s) + TIMEOUT )) w
  while [ "$(date +%s)" -lt "$end" ]; do
    kill -0 "$ML_PID" 2>/dev/null || fail "MeshLab exited while waiting for '$1': $(tail -5 "$OUT/meshlab.log")"
    w=$(xdotool search --onlyvisible --name "$1" 2>/dev/null | tail -1 || true)
    if [ -n "$w" ]; then echo "$w"; return 0; fi
    sleep 0.3
  done
  shot "$OUT/timeout.png"
  fail "no window '$1' after $TIMEOUT s (screenshot: $OUT/timeout.png)"
}
# waits until MeshLab's log (its stderr) has a line matching $1
wait_log() {
  local end=$(( $(date +%s) + TIMEOUT ))
  while [ "$(date +%s)" -lt "$end" ]; do
    grep -qE "$1" "$OUT/meshlab.log" && return 0
    kill -0 "$ML_PID" 2>/dev/null || fail "MeshLab exited while waiting for '$1': $(tail -5 "$OUT/meshlab.log")"
    sleep 0.3
  done
  shot "$OUT/timeout.png"
  fail "no log line '$1' after $TIMEOUT s (screenshot: $OUT/timeout.png)"
}
# like wait_window, for at most $2 seconds; returns 1 instead of failing
try_window() {
  local end=$(( $(date +%s) + $2 )) w
  while [ "$(date +%s)" -lt "$end" ]; do
    w=$(xdotool search --onlyvisible --name "$1" 2>/dev/null | tail -1 || true)
    if [ -n "$w" ]; then echo "$w"; return 0; fi
    sleep 0.3
  done
  return 1
}
# waits until no visible window's title matches $1
wait_gone() {
  local end=$(( $(date +%s) + TIMEOUT ))
  while [ "$(date +%s)" -lt "$end" ]; do
    xdotool search --onlyvisible --name "$1" >/dev/null 2>&1 || return 0
    sleep 0.3
  done
  fail "window '$1' still open after $TIMEOUT s"
}
re_escape() { printf '%s' "$1" | sed 's/[][\.*^$(){}?+|]/\\&/g'; }
shot() { sleep 0.7; import -window root "$1"; }
key() { xdotool key --clearmodifiers --delay 80 "$@"; sleep 0.3; }
type_text() { xdotool type --clearmodifiers --delay 20 "$1"; sleep 0.3; }
activate() { { xdotool windowactivate --sync "$1" 2>/dev/null || xdotool windowfocus --sync "$1"; } || return; sleep 0.3; }

fail_on_filter_failure() {
  if xdotool search --onlyvisible --name "^Filter Failure$" >/dev/null 2>&1; then
    shot "$OUT/failure.png"
    fail "MeshLab reported a filter failure: $(grep -E '^LOG: .*failed' "$OUT/meshlab.log" | tail -1) (screenshot: $OUT/failure.png)"
  fi
}

# first run: the usage-statistics question, answered No (its button's mnemonic, n)
step "first-run question: usage statistics -> No"
W=$(wait_window "^Send Anonymous Statistics$")
# a key sent before the box has the keyboard is lost: retried; the box may take seconds to close on a
# loaded machine, and focusing a window that closed meanwhile is an X error (BadWindow): each try waits
# up to 6 s for it to go, and a failed focus ends the tries (wait_gone then says whether it went)
for _ in 1 2 3; do
  activate "$W" || break
  key n
  for _ in $(seq 20); do
    xdotool search --onlyvisible --name "^Send Anonymous Statistics$" >/dev/null 2>&1 || break 2
    sleep 0.3
  done
done
wait_gone "^Send Anonymous Statistics$"

MAIN=$(wait_window "^MeshLab 2025\.07 - ")
wait_log "^LOG: [0-9]+ Opened mesh .*DemoFace_10K\.obj"
step "scan opened"
# no window manager here to maximise it: fill the screen (retried until the X server has it)
for _ in $(seq 20); do
  xdotool windowsize "$MAIN" 1600 1000
  sleep 0.5
  xdotool getwindowgeometry "$MAIN" | grep -q "Geometry: 1600x1000" && break
done
activate "$MAIN"

# Filters (Alt+L) > Remeshing, Simplification and Reconstruction: keyboard navigation
# skips the disabled "Apply filter"; from "Show current filter script", 4 down (Selection,
# Cleaning and Repairing, Create New Mesh Layer, Remeshing...), Right opens the submenu
# with its first filter highlighted. Return opens the dialog, whose title is the filter's
# name: waiting for it proves the menu item was the right one.
step "Filters menu"
D=""
for attempt in 1 2 3; do  # retried if the keys went elsewhere (the menus closed with Escape)
  activate "$MAIN"
  key alt+l
  for _ in 1 2 3 4; do key Down; done
  key Right
  shot "$OUT/filters_menu.png"
  key Return
  D=$(try_window "^Fit Statistical Shape Model$" 20) && break
  step "no dialog after attempt $attempt: again"
  key Escape Escape Escape
done
[ -n "$D" ] || D=$(wait_window "^Fit Statistical Shape Model$")
step "dialog open"
activate "$D"

# the model, with the dialog's file chooser: from Apply (focused when the dialog opens),
# Tab 4 times reaches the "..." button of "Model file"; Space opens MeshLab's "Open" chooser
key Tab Tab Tab Tab
key space
O=$(wait_window "^Open$")
activate "$O"
type_text "$MODEL"
key Return
wait_gone "^Open$"
activate "$D"
shot "$OUT/dialog.png"
# back to Apply (4 x Shift+Tab) and press it
key shift+Tab shift+Tab shift+Tab shift+Tab
step "Apply"
FIT_START=$(date +%s)
key space
end=$(( $(date +%s) + TIMEOUT ))
until grep -qE "^LOG: [0-9]+ Applied filter: Fit Statistical Shape Model" "$OUT/meshlab.log"; do
  fail_on_filter_failure
  kill -0 "$ML_PID" 2>/dev/null || fail "MeshLab exited during the fit: $(tail -5 "$OUT/meshlab.log")"
  [ "$(date +%s)" -lt "$end" ] || { shot "$OUT/timeout.png"; fail "the fit did not finish in $TIMEOUT s"; }
  sleep 0.5
done
FIT_SECONDS=$(( $(date +%s) - FIT_START ))
step "fitted in $FIT_SECONDS s"
# Close the dialog (Shift+Tab from Apply is Close) and show the fit over the scan
activate "$D"
key shift+Tab
key space
wait_gone "^Fit Statistical Shape Model$"
activate "$MAIN"
shot "$OUT/fitted.png"

# File > Save Project As (Ctrl+S): the project, then the fit layer (not yet a file) as PLY
# with its vertex colours and quality (MeshLab's defaults in its saving options)
step "saving the project"
key ctrl+s
W=$(wait_window "^Save Project File$")
activate "$W"
type_text "$PROJECT"
key Return
W=$(wait_window "^Layer\(s\) not saved$")
activate "$W"
key Return
W=$(wait_window "^Save \"DemoFace_10K\.obj fit\" Layer$")
activate "$W"
type_text "$FIT_PLY"
key Return
W=$(wait_window "^Choose Saving Options for")
activate "$W"
key Return
wait_window "^MeshLab 2025\.07 - \[$(re_escape "$PROJECT")\]$" >/dev/null
[ -f "$PROJECT" ] || fail "MeshLab did not write $PROJECT"
step "project saved"
kill "$ML_PID" 2>/dev/null || true
wait "$ML_PID" 2>/dev/null || true
ML_PID=""

# ---- 4. what MeshLab saved, and its log
"$PY" - "$OUT" "$PROJECT" "$MODEL" "$MODEL_VERTICES" "$SCAN" "$NET" "$FIT_SECONDS" \
  "$HOME/.config/VCG/MeshLab_64bit_fp.conf" "$PLUGIN_DIR" "$MESHLAB" <<'PYEOF'
"""Reads the saved project and fit layer, writes result.json, exits 1 unless all holds."""
import json
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

out, project, model, model_vertices, scan, net, fit_seconds, conf, plugin_dir, meshlab = sys.argv[1:]
project = Path(project)
problems = []


def read_ply_vertices(path):
    """(vertex count, per-vertex quality or None, has colour) of a binary little-endian PLY."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: not a binary little-endian PLY")
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "char": "i1", "int": "<i4", "uint": "<u4",
             "short": "<i2", "ushort": "<u2"}
    count, fields, element = 0, [], None
    for line in header:
        words = line.split()
        if words[:1] == ["element"]:
            element = words[1]
            if element == "vertex":
                count = int(words[2])
        elif words[:1] == ["property"] and element == "vertex":
            fields.append((words[2], types[words[1]]))
    verts = np.frombuffer(data, dtype=np.dtype(fields), count=count, offset=end)
    names = verts.dtype.names
    return count, (verts["quality"].astype(float) if "quality" in names else None), "red" in names


layers = [(m.get("label"), (project.parent / m.get("filename")).resolve())
          for m in ET.parse(project).getroot().iter("MLMesh")]
fit = [(label, f) for label, f in layers if label.endswith(" fit")]
result = {"project": str(project), "layers": [label for label, _ in layers], "scan": scan, "model": model,
          "meshlab": meshlab, "plugin_installed_in": plugin_dir, "network": net,
          "fit_seconds_wall": int(fit_seconds)}
if len(fit) != 1:
    problems.append(f"the saved project has no fit layer: {result['layers']}")
else:
    label, path = fit[0]
    n, quality, colour = read_ply_vertices(path)
    result.update(fit_layer=label, fit_layer_file=str(path), fit_layer_vertices=n,
                  fit_layer_has_colour=colour, fit_layer_has_quality=quality is not None)
    if n != int(model_vertices):
        problems.append(f"the fit layer has {n} vertices, the model {model_vertices}")
    if quality is None or not colour:
        problems.append("the saved fit layer has no vertex quality or colour")
    else:
        result["fit_layer_quality_median_mm"] = round(float(np.median(quality)), 4)

log = Path(out, "meshlab.log").read_text(errors="replace").splitlines()
lines = [ln for ln in log if ln.startswith("LOG: ")
         and re.search(r"shapespace|Fit Statistical Shape Model", ln)]
result["log"] = lines
m = [re.search(r"shapespace fit: median ([0-9.]+) mm, mean ([0-9.]+) mm, max ([0-9.]+) mm", ln) for ln in lines]
m = [x for x in m if x]
if not m:
    problems.append("no 'shapespace fit: median ...' line in MeshLab's log")
else:
    result["median_distance_mm"], result["mean_distance_mm"], result["max_distance_mm"] = map(float, m[-1].groups())
    q = result.get("fit_layer_quality_median_mm")
    if q is not None and abs(q - result["median_distance_mm"]) > 0.01:
        problems.append(f"the saved fit layer's median quality {q} mm is not the logged median "
                        f"{result['median_distance_mm']} mm")
if not any("Applied filter: Fit Statistical Shape Model" in ln for ln in lines):
    problems.append("MeshLab did not log the filter as applied")
settings = Path(conf).read_text()
stats = re.search(r'sendAnonymousData=.*?value=\\"(\w+)\\"', settings)
result["usage_statistics"] = stats.group(1) if stats else None
if result["usage_statistics"] != "false":
    problems.append(f"MeshLab's usage statistics setting is {result['usage_statistics']}, not false")
result["ok"] = not problems
result["problems"] = problems
Path(out, "result.json").write_text(json.dumps(result, indent=2) + "\n")
print(json.dumps({k: result[k] for k in ("fit_layer_vertices", "median_distance_mm", "ok")
                  if k in result}))
for p in problems:
    print("gui_check: FAIL:", p, file=sys.stderr)
sys.exit(0 if not problems else 1)
PYEOF
for f in filters_menu.png dialog.png fitted.png result.json; do
  [ -s "$OUT/$f" ] || fail "no $OUT/$f"
done
step "passed: $OUT/{filters_menu,dialog,fitted}.png, result.json"
