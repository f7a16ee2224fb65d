#!/usr/bin/env bash
# Regenerate the README picture: a headless screenshot of a Rerun recording.
#
#   tools/screenshot.sh [FILE.rrd] [OUT.png]
#
# Without FILE.rrd it first replays data_samples/paper-tdoa-300ms.mcap with tdoa and
# tdoa-kf into out/demo.rrd. OUT.png defaults to docs/demo.png. Rendering needs a
# Vulkan driver; on a machine without a GPU that is Mesa's software rasterizer
# (apt-get install -y mesa-vulkan-drivers), installed here when missing and allowed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
RRD=${1:-}
PNG=${2:-docs/demo.png}
SIZE=${WINDOW_SIZE:-1200x700}

if ! ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "installing mesa-vulkan-drivers (software Vulkan for the headless viewer)" >&2
        apt-get install -y -qq mesa-vulkan-drivers >/dev/null
    else
        echo "error: no Vulkan driver; run: sudo apt-get install -y mesa-vulkan-drivers" >&2
        exit 1
    fi
fi

if [ -z "$RRD" ]; then
    RRD=out/demo.rrd
    mkdir -p out
    "$PY" - "$RRD" <<'PY'
import sys
from workbench.logformat.reader import read_log
from workbench.replay.run import replay
from workbench.viewer.sink import log_replay

log = read_log("data_samples/paper-tdoa-300ms.mcap")
log_replay([replay(log, m) for m in ("tdoa", "tdoa-kf")], log, rrd_path=sys.argv[1])
PY
fi

# The viewer's own `rerun --headless --screenshot-to` fires before a larger file has
# loaded; save_screenshot drives the headless viewer until the frame has settled.
"$PY" -c 'import sys; from workbench.viewer.sink import save_screenshot
print(save_screenshot(sys.argv[1], sys.argv[2], window_size=sys.argv[3], at_fraction=0.5))' \
    "$RRD" "$PNG" "$SIZE"
