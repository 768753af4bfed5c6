#!/usr/bin/env bash
# Pipeline benchmark: FRAMES (default 1000) 640x480 RGB frames through the real processes
# (`dejavu up`: ingest -> extractor -> mapper over iceoryx2), release build.
#
# Frames: the bundled sequence has 160x120 JPEGs (data/corridor, 222 images), so the script
# first writes a 640x480 copy of it into a temp folder (Lanczos upscale, JPEG quality 90, with
# python3 + Pillow, else ImageMagick `convert`): ingest then decodes real 640x480 JPEGs straight
# into 921,600-byte loaned samples, as from a camera. The traversal loops (ref then query, 222
# images) until FRAMES frames were sent. Nothing from ../shared is needed.
#
# Three passes over the same frames, each with a fresh map and its own service prefix:
#   1. max rate: fps = 0 (back-pressure, the config's in_flight): sustained frames/s and the overhead.
#      Ingest decodes the next frame while the extractor runs the forward pass, so frames
#      normally wait in the queue (queue wait) and find the data already there (transport =
#      the receive call only).
#   2. wake-up: fps = 50% of pass 1's rate: frames find the extractor idle, so transport is the
#      shared-memory hop plus the iceoryx2 event wake-up (the target: p99 <= 100 us). A fixed
#      rate is a camera: when the extractor falls behind (a busy machine), the frame queue
#      (transport.frame_buffer) drops the oldest frames, and the frames that did wait show as
#      queue wait, not as transport.
#   3. wake-up again without the config's CPU layout ([cpu]; the shipped configs split the CPUs:
#      ingest and the extractor's receiving thread on one, the rest on the others, so that the
#      receiver wakes on the sender's CPU; docs/algorithms/pipeline.md, "CPU layout"), for
#      comparison. Only where the config sets a layout.
#
# Definitions (all from the mapper's per-stage histograms of one pass):
#   per-frame time  T = 1 / sustained frames/s (mapper, first to last frame)
#   CNN compute     C = mean(preprocess) + mean(CNN forward)   (the work `dejavu describe` does
#                       per image after decoding; decode runs in ingest, overlapped)
#   overhead        (T - C) / T: everything the pipeline adds per frame beyond CNN compute
#                   (receive, descriptor publish, waits, scheduling); also printed with
#                   C = mean(forward) alone. The extractor's own split of its time (compute,
#                   publish, waiting for frames, waiting for acks, other) is printed after it.
#
# Usage: scripts/bench-pipeline.sh [FRAMES] [CONFIG]   (CONFIG default configs/default.toml)
set -euo pipefail
cd "$(dirname "$0")/.."
FRAMES=${1:-1000}
BASE=${2:-configs/default.toml}
cargo build --release -q -p dejavu -p dejavu-ingest -p dejavu-extractor -p dejavu-mapper
TMP=$(mktemp -d)
CFG="$(dirname "$BASE")/.bench-$$.toml"   # beside the base config so its relative paths resolve
trap 'rm -rf "$TMP" "$CFG"' EXIT

# 640x480 copy of the bundled sequence
mkdir -p "$TMP/frames/ref" "$TMP/frames/query"
if python3 -c 'import PIL' 2>/dev/null; then
  python3 - "$TMP/frames" <<'EOF'
import sys, pathlib
from PIL import Image
out = pathlib.Path(sys.argv[1])
for run in ("ref", "query"):
    for p in sorted(pathlib.Path("data/corridor", run).glob("*.jpg")):
        Image.open(p).convert("RGB").resize((640, 480), Image.LANCZOS).save(out / run / p.name, quality=90)
EOF
elif command -v convert >/dev/null; then
  for run in ref query; do
    for p in data/corridor/$run/*.jpg; do convert "$p" -filter Lanczos -resize 640x480! -quality 90 "$TMP/frames/$run/$(basename "$p")"; done
  done
else
  echo "need python3 with Pillow or ImageMagick convert to write the 640x480 frames" >&2; exit 1
fi
echo "640x480 frames: $(ls "$TMP/frames/ref" "$TMP/frames/query" | grep -c jpg) images in $TMP/frames ($(file -b "$TMP/frames/ref/0000000.jpg" | grep -o '[0-9]*x[0-9]*' | tail -1))"

# stage FILE STAGE COLUMN: a cell of the summary's stage table in ns (4 = p50, 6 = p99, 7 = max, 8 = mean)
stage() { awk -F'|' -v s=" $2 " -v c="$3" '$2 == s { split($c, a, " "); m = (a[2]=="ns")?1:(a[2]=="µs")?1e3:(a[2]=="ms")?1e6:1e9; printf "%.0f", a[1]*m; exit }' "$1"; }
fps_of() { sed -n 's/^throughput: \([0-9.]*\) frames\/s.*/\1/p' "$1"; }

run_pass() { # NAME FPS [none]   none: without the config's CPU layout
  local layout=()
  if [ "${3:-}" = none ]; then
    layout=(-e "s#^split = .*#split = false#" -e "s#^ingest = .*#ingest = []#" -e "s#^extractor = .*#extractor = []#" \
            -e "s#^extractor_workers = .*#extractor_workers = []#" -e "s#^mapper = .*#mapper = []#" -e "s#^extractor_slice_us = .*#extractor_slice_us = 0#")
  fi
  sed "${layout[@]}" -e "s#^loop = .*#loop = true#" -e "s#^session_per_folder = .*#session_per_folder = false#" -e "s#^max_frames = .*#max_frames = $FRAMES#" -e "s#^fps = .*#fps = $2#" \
      -e "s#^prefix = \"\\([^\"]*\\)\"#prefix = \"\\1-bench-$1-$$\"#" \
      -e "s#^folders = .*#folders = [\"$TMP/frames/ref\", \"$TMP/frames/query\"]#" \
      -e "s#^map_file = .*#map_file = \"$TMP/$1.djm\"#" "$BASE" > "$CFG"
  echo "== pass $1: $FRAMES frames, fps = $2 =="
  local before; before=$(head -1 /proc/stat)
  target/release/dejavu up --config "$CFG" 2>"$TMP/$1.log" | tee "$TMP/$1.txt"
  # CPU time the hypervisor gave to others while this VM wanted it (/proc/stat "steal")
  { echo "$before"; head -1 /proc/stat; } | awk 'NR == 1 { for (i = 2; i <= NF; i++) a[i] = $i } NR == 2 { for (i = 2; i <= NF; i++) { d = $i - a[i]; t += d; if (i == 9) s = d } printf "%.1f\n", t ? 100 * s / t : 0 }' > "$TMP/$1.steal"
}

run_pass max 0
FPS=$(fps_of "$TMP/max.txt")
T=$(awk -v f="$FPS" 'BEGIN { printf "%.0f", 1e9 / f }')
PRE=$(stage "$TMP/max.txt" preprocess 8); FWD=$(stage "$TMP/max.txt" "CNN forward" 8)
WAKE_FPS=$(awk -v f="$FPS" 'BEGIN { printf "%.1f", 0.5 * f }')
run_pass wake "$WAKE_FPS"
# 3. the same wake-up pass without the config's CPU layout ([cpu]), where it sets one.
if grep -qE '^(split = true|(ingest|extractor|extractor_workers|mapper) = \[ *[0-9])' "$BASE"; then run_pass nolayout "$WAKE_FPS" none; fi

us() { awk -v n="$1" 'BEGIN { printf "%.1f us", n / 1e3 }'; }
echo
echo "== result ($(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg); CPU steal: pass 1 $(cat "$TMP/max.steal") %, pass 2 $(cat "$TMP/wake.steal") %; CPU layout: $(grep -E '^(split|ingest|extractor|extractor_workers|mapper) = ' "$BASE" | sed 's/ *#.*//' | paste -sd, - | sed 's/,/, /g')) =="
echo "sustained: $FPS frames/s (per-frame time T = $(us "$T"))"
awk -v t="$T" -v p="$PRE" -v f="$FWD" 'BEGIN {
  printf "CNN compute C = preprocess mean %.2f ms + forward mean %.2f ms = %.2f ms\n", p/1e6, f/1e6, (p+f)/1e6;
  printf "overhead beyond CNN compute (T - C) / T = %.1f %%  (beyond the forward alone: %.1f %%)\n", 100*(t-p-f)/t, 100*(t-f)/t }'
echo "extractor, max rate: $(sed 's/\x1b\[[0-9;]*m//g' "$TMP/max.log" | grep -o 'time per frame over.*' | tail -1)"
echo "transport, max rate (frames mostly queued): p50 $(us "$(stage "$TMP/max.txt" transport 4)"), p99 $(us "$(stage "$TMP/max.txt" transport 6)"); queue wait p50 $(us "$(stage "$TMP/max.txt" "queue wait" 4)")"
echo "transport with event wake-up ($WAKE_FPS frames/s): p50 $(us "$(stage "$TMP/wake.txt" transport 4)"), p99 $(us "$(stage "$TMP/wake.txt" transport 6)"), max $(us "$(stage "$TMP/wake.txt" transport 7)"); queue wait p99 $(us "$(stage "$TMP/wake.txt" "queue wait" 6)")"
if [ -f "$TMP/nolayout.txt" ]; then
  echo "transport with event wake-up, without the CPU layout (pass 3, CPU steal $(cat "$TMP/nolayout.steal") %): p50 $(us "$(stage "$TMP/nolayout.txt" transport 4)"), p99 $(us "$(stage "$TMP/nolayout.txt" transport 6)"), max $(us "$(stage "$TMP/nolayout.txt" transport 7)"); queue wait p99 $(us "$(stage "$TMP/nolayout.txt" "queue wait" 6)")"
fi
