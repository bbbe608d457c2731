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
# GUI_CHECK_KEEP=1 keeps the temporary folder.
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
step "install-gui (checks that the plugin loads first)"
"$PY" -m shapespace_meshlab install-gui --precision float
PLUGIN_DIR=$HOME/.local/share/VCG/MeshLab_64bit_fp/MeshLabExtraPlugins/2025.07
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
DISPLAY_NUM=${GUI_CHECK_DISPLAY:-$(( 90 + RANDOM % 100 ))}
Xvfb ":$DISPLAY_NUM" -screen 0 1600x1000x24 -nolisten tcp >"$WORK/xvfb.log" 2>&1 &
XVFB_PID=$!
export DISPLAY=:$DISPLAY_NUM
for _ in $(seq 100); do xdotool getdisplaygeometry >/dev/null 2>&1 && break; sleep 0.1; done
xdotool getdisplaygeometry >/dev/null 2>&1 || fail "Xvfb did not start on $DISPLAY: $(cat "$WORK/xvfb.log")"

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
# waits until no visible window's title matches $1
wait_gone() {
  local end=$(( $(date +%s) + TIMEOUT ))
  while [ "$(date +%s)" -lt "$end" ]; do
    xdotool search --onlyvisible --name "$1" >/dev/null 2>&1 || return 0
    sleep 0.3
  done
  fail "window '$1' still open after $TIMEOUT s"
}
shot() { sleep 0.7; import -window root "$1"; }
key() { xdotool key --clearmodifiers --delay 80 "$@"; sleep 0.3; }
type_text() { xdotool type --clearmodifiers --delay 20 "$1"; sleep 0.3; }
activate() { xdotool windowactivate --sync "$1" 2>/dev/null || xdotool windowfocus --sync "$1"; sleep 0.3; }

# first run: the usage-statistics question, answered No ("n", its button's mnemonic)
step "first-run question: usage statistics -> No"
W=$(wait_window "^Send Anonymous Statistics$")
activate "$W"
key n
wait_gone "^Send Anonymous Statistics$"

MAIN=$(wait_window "^MeshLab 2025\.07")
wait_log "Opened mesh .*DemoFace_10K\.obj"
step "scan opened"
activate "$MAIN"

# Filters (Alt+L) > Remeshing, Simplification and Reconstruction: the 4th submenu after
# "Apply filter", "Show current filter script" and Selection, Cleaning and Repairing,
# Create New Mesh Layer (keyboard: disabled entries are skipped)
step "Filters menu"
key alt+l
for _ in $(seq "${GUI_CHECK_MENU_DOWNS:-4}"); do key Down; done
key Right
shot "$OUT/filters_menu.png"
key Return
D=$(wait_window "^Fit Statistical Shape Model$")
step "dialog open"
activate "$D"
shot "$OUT/dialog.png"
