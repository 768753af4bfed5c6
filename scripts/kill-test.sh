#!/usr/bin/env bash
# scripts/kill-test.sh SERVICE RUNS [FPS] [FRAMES]: RUNS consecutive runs of the bundled Corridor
# (FRAMES frames, default 222; more loop over it), each with SERVICE (ingest, extractor or mapper)
# killed with SIGKILL at a random moment (1-6 s after ingest started), then checks the map file:
# every seq 0..FRAMES-1 exactly once, in order. Prints one line per run and the totals (lost,
# duplicated, runs failed). Release build: cargo build --release --bins.
set -euo pipefail
SERVICE=${1:?usage: kill-test.sh ingest|extractor|mapper RUNS [FPS] [FRAMES]}
RUNS=${2:?usage: kill-test.sh SERVICE RUNS [FPS] [FRAMES]}
FPS=${3:-0}
FRAMES=${4:-222}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BIN=${DEJAVU_BIN:-$ROOT/target/release}
[ -x "$BIN/dejavu" ] || { echo "no $BIN/dejavu: cargo build --release --bins" >&2; exit 2; }
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

# seqs of a map file (docs/MAPFILE.md: header of H bytes, records of R bytes, seq first)
map_check() {
  python3 - "$1" "$FRAMES" <<'PY'
import struct, sys
data = open(sys.argv[1], 'rb').read()
n = int(sys.argv[2])
h, dim, r = struct.unpack_from('<III', data, 12)
seqs = [struct.unpack_from('<Q', data, h + i * r)[0] for i in range((len(data) - h) // r)]
want = set(range(n))
dup = len(seqs) - len(set(seqs))
lost = len(want - set(seqs))
extra = len(set(seqs) - want)
print(f"records {len(seqs)} lost {lost} duplicated {dup} unexpected {extra} ordered {seqs == sorted(seqs)}")
PY
}

fail=0; lost_total=0; dup_total=0
for i in $(seq 1 "$RUNS"); do
  cat > "$WORK/run.toml" <<TOML
[system]
prefix = "killtest-$$-$i"
iceoryx2_config = "$ROOT/configs/iceoryx2.toml"
restart_backoff_ms = 100
[source]
folders = ["$ROOT/data/corridor/ref", "$ROOT/data/corridor/query"]
fps = $FPS
loop = true
max_frames = $FRAMES
[model]
name = "squeezenet"
layers = ["pool5"]
[mapper]
layer = "pool5"
map_file = "$WORK/map-$i.djm"
exclude_window = 30
threshold = 0.68
threads = 1
[cpu]
split = true
TOML
  DEJAVU_MODELS="$ROOT/models" "$BIN/dejavu" up --config "$WORK/run.toml" >"$WORK/out-$i.txt" 2>"$WORK/err-$i.txt" &
  up=$!
  # wait for ingest, then kill the service at a random moment
  for _ in $(seq 1 600); do pgrep -P "$up" -f dejavu-ingest >/dev/null && break; sleep 0.1; done
  delay=$(python3 -c "import random; print(round(random.uniform(1, 6), 2))")
  sleep "$delay"
  pid=$(pgrep -P "$up" -f "dejavu-$SERVICE" || true)
  if [ -n "$pid" ]; then kill -9 "$pid"; killed="killed $pid after ${delay}s"; else killed="not running after ${delay}s"; fi
  if wait "$up"; then st=ok; else st="exit $?"; fail=$((fail + 1)); fi
  res=$(map_check "$WORK/map-$i.djm")
  lost=$(echo "$res" | awk '{print $4}'); dup=$(echo "$res" | awk '{print $6}')
  lost_total=$((lost_total + lost)); dup_total=$((dup_total + dup))
  [ "$lost" = 0 ] && [ "$dup" = 0 ] || fail=$((fail + 1))
  echo "run $i: $SERVICE $killed; dejavu up $st; $res"
  [ "$st" = ok ] || tail -5 "$WORK/err-$i.txt"
done
echo "== $SERVICE at fps $FPS, $RUNS runs of $FRAMES frames: lost $lost_total, duplicated $dup_total, runs failed $fail"
[ "$fail" = 0 ]
