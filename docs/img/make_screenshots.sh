#!/bin/bash
# Regenerates the PNGs of docs/views.md (run from the repository root; needs the view extra, the
# shared data in ../shared/data and, for the Rerun screenshot, Debian's chromium).
# Usage: bash docs/img/make_screenshots.sh [WORK_DIR]
set -euo pipefail
W=${1:-/tmp/himo_shots}; mkdir -p "$W"; IMG=docs/img; PY=.venv/bin/python; HIMO=.venv/bin/himo
DATA=${HIMO_SHARED_DATA:-../shared/data}
$HIMO simulate -o "$W/s.h5" --rig av2 --frames 3 --seed 0
$HIMO undistort "$W/s.h5" -o "$W/r_sim.h5"
$HIMO undistort "$DATA/av2_sensor_test_logs/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede" -o "$W/r_av2.h5"
$HIMO undistort "$DATA/ouster_os1_128_3scans/OS-1-128_v2.3.0_1024x10_lb_n3.pcap" -o "$W/r_ouster.h5"
for n in sim av2 ouster; do
  rm -rf "$W/plots_$n"; $HIMO plot "$W/r_$n.h5" -o "$W/plots_$n" --frames middle
  cp "$W"/plots_$n/*_bev.png "$IMG/plot_${n}_bev.png"; cp "$W"/plots_$n/*_objects.png "$IMG/plot_${n}_objects.png"
done
# the Rerun web viewer in headless Chromium (software WebGL), camera on the AV2 car id 92
$PY - "$W" <<'PY'
import sys
from himo_lib.io.h5 import read_scene_result
from himo_lib import views
s, r = read_scene_result(f"{sys.argv[1]}/r_av2.h5")
views.write_rrd(s, r, f"{sys.argv[1]}/av2.rrd", frames=[1], max_arrows=150,
                layout=views.blueprint(collapse_panels=True, eye_m=(-9, -13, 15), look_at_m=(-4, -2.5, 0)))
PY
RR=$($PY -c "import rerun_cli, os; print(os.path.join(os.path.dirname(rerun_cli.__file__), 'rerun'))")
"$RR" --web-viewer --web-viewer-port 9091 --port 9878 --hide-welcome-screen "$W/av2.rrd" > "$W/web.log" 2>&1 &
PID=$!; trap 'kill $PID' EXIT
for i in $(seq 60); do curl -s -o /dev/null http://127.0.0.1:9091/ && break; sleep 0.5; done
timeout 180 chromium --headless --no-sandbox --use-gl=angle --use-angle=swiftshader --enable-unsafe-swiftshader \
  --ignore-gpu-blocklist --hide-scrollbars --screenshot="$W/rerun.png" --window-size=1600,1000 \
  --virtual-time-budget=45000 "http://127.0.0.1:9091/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9878%2Fproxy&renderer=webgl"
cp "$W/rerun.png" "$IMG/rerun_av2.png"
# keep every PNG under 300 KB: shrink and quantise (octree keeps the few highlight colours)
$PY - <<'PY'
from pathlib import Path
from PIL import Image
for p in sorted(Path("docs/img").glob("*.png")):
    if p.stat().st_size > 300_000:
        im = Image.open(p).convert("RGB")
        if im.width > 1400:
            im = im.resize((1400, round(im.height * 1400 / im.width)), Image.LANCZOS)
        im.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(p, optimize=True)
    print(p, p.stat().st_size)
PY
