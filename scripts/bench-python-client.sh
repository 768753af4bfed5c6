#!/usr/bin/env bash
# The Python client's figures (docs/PERFORMANCE.md, "Python client"), release build:
#  1. delivery: the Rust example `closure_publisher` publishes COUNT LoopClosure messages at RATE
#     per second on a prefix of its own, the way the mapper does; clients/python/bench.py receives
#     them with Client.closures() and reports the share received and the delivery latency;
#  2. queries: a Corridor run fills a map, a second run over it (fps 0.5, so the map holds still)
#     keeps the real mapper up, and QUERIES query_seq round trips are timed from Python, then from
#     the Rust client (example `query_rtt`) as the baseline on the same machine; once over the
#     whole Corridor (222 frames of pool5, 50176-d) and once over its first 40 frames (where the
#     mapper's search costs little, so the round trip is mostly transport and client).
# Needs python3 with iceoryx2==0.10.0 and numpy (python3 -m pip install iceoryx2==0.10.0 numpy).
# Usage: scripts/bench-python-client.sh [RATE] [COUNT] [QUERIES]
set -euo pipefail
cd "$(dirname "$0")/.."
RATE=${1:-1000}
COUNT=${2:-10000}
QUERIES=${3:-5000}
# DEJAVU_BENCH_NO_BUILD=1: use the release binaries as they are
if [ -z "${DEJAVU_BENCH_NO_BUILD:-}" ]; then
  cargo build --release --bins -q
  cargo build --release -q -p dejavu-client --example closure_publisher --example query_rtt
fi
tmp=$(mktemp -d)
up=""
cleanup() {
  if [ -n "$up" ]; then kill -TERM "$up" 2>/dev/null || true; wait "$up" 2>/dev/null || true; fi
  rm -rf "$tmp"
}
trap cleanup EXIT
# write_config NAME PREFIX EXTRA_SOURCE_LINES [EXCLUDE_WINDOW]
write_config() {
  cat >"$tmp/$1.toml" <<EOF
[system]
prefix = "$2"
iceoryx2_config = "$PWD/configs/iceoryx2.toml"
[source]
folders = ["$PWD/data/corridor/ref", "$PWD/data/corridor/query"]
$3
[model]
name = "squeezenet"
layers = ["pool5"]
[mapper]
layer = "pool5"
map_file = "$tmp/$2.djm"
exclude_window = ${4:-108}
EOF
}
export PYTHONPATH="$PWD/clients/python"
echo "== $(date -u +%F) $(nproc) CPUs, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "== delivery: $COUNT closures at $RATE per s"
write_config closures "bench-py-closures-$$" ""
python3 clients/python/bench.py closures "$tmp/closures.toml" \
  target/release/examples/closure_publisher --rate "$RATE" --count "$COUNT"

# queries NAME SEQ EXTRA_SOURCE_LINES EXCLUDE_WINDOW
queries() {
  local prefix="bench-py-$1-$$" serve_source="fps = 0.5
loop = true"
  echo "== query_seq($2) round trips against the real mapper: $1"
  write_config "$1-fill" "$prefix" "$3" "$4"
  ./target/release/dejavu up --config "$tmp/$1-fill.toml" >/dev/null 2>"$tmp/$1-fill.err"
  # the same pipeline again over its map, slowly: the map holds still while it is queried
  write_config "$1-serve" "$prefix" "$3
$serve_source" "$4"
  ./target/release/dejavu up --config "$tmp/$1-serve.toml" >/dev/null 2>"$tmp/$1-serve.err" &
  up=$!
  for _ in $(seq 100); do
    ./target/release/dejavu stats --config "$tmp/$1-serve.toml" --timeout 0.5 >/dev/null 2>&1 && break
    sleep 0.2
  done
  python3 clients/python/bench.py queries "$tmp/$1-serve.toml" --seq "$2" --k 5 --count "$QUERIES"
  ./target/release/examples/query_rtt "$tmp/$1-serve.toml" "$2" "$QUERIES"
  kill -TERM "$up"
  wait "$up" || true
  up=""
}
echo "== load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
queries corridor 150 "" 108
queries first40 39 "max_frames = 40" 10
echo "== load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
