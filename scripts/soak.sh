#!/usr/bin/env bash
# scripts/soak.sh MINUTES [FPS]: runs the pipeline over the bundled Corridor, looping, at FPS
# (default 30) for MINUTES minutes (MINUTES * 60 * FPS frames), and reports:
#   - per-process RSS (ingest, extractor, mapper, the dejavu up supervisor) every 10 s, and each
#     one's growth from the first minute's end to the run's end;
#   - end-to-end p50/p99 and the other stages (the run summary's table);
#   - every loss counter: frames expected vs in the map, seqs missing or duplicated in the map
#     file, the mapper's duplicates / gap refusals / source-skipped seqs, ingest's skipped,
#     re-sent and rewinds.
# Release build: cargo build --release --bins. Output folder: $SOAK_OUT (default a temp folder).
# SOAK_PROJECTION=FILE: descriptors projected with FILE (`dejavu train-projection`), so that the
# mapper's per-frame search costs the projected dimension instead of pool5's 50 176 values.
set -euo pipefail
MIN=${1:?usage: soak.sh MINUTES [FPS]}
FPS=${2:-30}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BIN=${DEJAVU_BIN:-$ROOT/target/release}
[ -x "$BIN/dejavu" ] || { echo "no $BIN/dejavu: cargo build --release --bins" >&2; exit 2; }
OUT=${SOAK_OUT:-$(mktemp -d)}
mkdir -p "$OUT"
FRAMES=$(python3 -c "print(int($MIN * 60 * $FPS))")
cat > "$OUT/soak.toml" <<TOML
[system]
prefix = "soak-$$"
iceoryx2_config = "$ROOT/configs/iceoryx2.toml"
[source]
folders = ["$ROOT/data/corridor/ref", "$ROOT/data/corridor/query"]
fps = $FPS
loop = true
max_frames = $FRAMES
[model]
name = "squeezenet"
layers = ["pool5"]
${SOAK_PROJECTION:+projection = \"$SOAK_PROJECTION\"}
[mapper]
layer = "pool5"
map_file = "$OUT/soak.djm"
exclude_window = 108
threshold = 0.70
threads = 1
[cpu]
split = true
extractor_slice_us = 100
TOML
rm -f "$OUT/soak.djm"
DEJAVU_MODELS="$ROOT/models" "$BIN/dejavu" up --config "$OUT/soak.toml" >"$OUT/summary.txt" 2>"$OUT/stderr.txt" &
UP=$!
rss() { awk '/^VmRSS/ {print $2}' "/proc/$1/status" 2>/dev/null || echo -; }
child() { pgrep -P "$UP" -f "$1" | head -1 || true; }
echo "t_s ingest_kB extractor_kB mapper_kB up_kB" >"$OUT/rss.txt"
t0=$(date +%s)
while kill -0 "$UP" 2>/dev/null; do
  t=$(( $(date +%s) - t0 ))
  line="$t"
  for s in dejavu-ingest dejavu-extractor dejavu-mapper; do
    p=$(child "$s"); if [ -n "$p" ]; then line="$line $(rss "$p")"; else line="$line -"; fi
  done
  echo "$line $(rss "$UP")" >>"$OUT/rss.txt"
  for _ in $(seq 1 10); do kill -0 "$UP" 2>/dev/null || break; sleep 1; done
done
st=0; wait "$UP" || st=$?
echo "== soak: $MIN min at $FPS fps ($FRAMES frames), dejavu up exit $st, output in $OUT"
echo "-- RSS (kB) every 10 s:"; column -t "$OUT/rss.txt" | sed -n '1p;2~6p'
python3 - "$OUT/rss.txt" <<'PY'
import sys
rows = [l.split() for l in open(sys.argv[1]).read().splitlines()[1:]]
names = ["ingest", "extractor", "mapper", "up"]
for i, n in enumerate(names, start=1):
    v = [(int(r[0]), int(r[i])) for r in rows if len(r) > i and r[i] != "-"]
    if not v:
        print(f"{n}: no samples"); continue
    warm = [x for t, x in v if t >= 60] or [x for _, x in v]
    print(f"{n}: RSS first {v[0][1]} kB, after 1 min {warm[0]} kB, end {warm[-1]} kB, "
          f"max {max(x for _, x in v)} kB, growth after 1 min {(warm[-1] - warm[0]) / 1024:.1f} MB")
PY
echo "-- map file:"
python3 "$ROOT/scripts/map_seqs.py" "$OUT/soak.djm" --check "$FRAMES"
echo "links $(python3 "$ROOT/scripts/map_seqs.py" "$OUT/soak.djm" --links) (one per accepted closure)"
echo "-- summary:"; grep -E "frames in map|end-to-end|look-ahead|search|queue wait|transport|restarted|skipped|lost" "$OUT/summary.txt" || true
echo "-- loss counters (services' last lines):"
grep -E "mapper stopped|ingest done|extractor stopped|end of stream" "$OUT/stderr.txt" | sed 's/^.*\(INFO\|WARN\)/\1/' || true
echo "-- warnings: $(grep -c WARN "$OUT/stderr.txt" || true)"; grep WARN "$OUT/stderr.txt" | head -5 || true
exit "$st"
