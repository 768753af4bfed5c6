#!/usr/bin/env bash
# Pipeline benchmark: N frames (default 1000) through the real processes (dejavu up) as fast as
# the pipeline sustains (fps = 0, back-pressure), then the per-stage table from the mapper:
# transport p50/p99 (ingest send -> extractor receive, event wake-up), CNN forward, end-to-end,
# frames/s. Overhead beyond CNN compute = (end-to-end p50 - forward p50) / end-to-end p50.
# Usage: scripts/bench-pipeline.sh [FRAMES] [CONFIG]   (release build)
set -euo pipefail
cd "$(dirname "$0")/.."
FRAMES=${1:-1000}
BASE=${2:-configs/default.toml}
cargo build --release --bins -q
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
# same folder as the base config so its relative paths still resolve
CFG="$(dirname "$BASE")/.bench-$$.toml"
trap 'rm -rf "$TMP" "$CFG"' EXIT
sed -e "s#^loop = false#loop = true#" -e "s#^max_frames = 0#max_frames = $FRAMES#" \
    -e "s#^prefix = \"\\([^\"]*\\)\"#prefix = \"\\1-bench-$$\"#" \
    -e "s#^map_file = .*#map_file = \"$TMP/bench.djm\"#" "$BASE" > "$CFG"
target/release/dejavu up --config "$CFG" | tee "$TMP/summary.txt"
