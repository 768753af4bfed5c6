#!/usr/bin/env bash
# The Python client's figures (docs/PERFORMANCE.md, "Python client"), release build:
#  1. delivery: the Rust example `closure_publisher` publishes COUNT LoopClosure messages at RATE
#     per second on a prefix of its own, the way the mapper does; clients/python/bench.py receives
#     them with Client.closures() and reports the share received and the delivery latency;
#  2. the floor under a query round trip, before and after the queries: one byte over two pipes
#     between two processes (the machine's wake-up floor), then the example `rtt_floor`, a bare
#     iceoryx2 server with the mapper's config, services and WaitSet and no map, queried by
#     dejavu_client (each round trip split into its hops), the same server adding the stage
#     summaries the mapper puts in a Stats query's answer to every reply (what they cost), and
#     the bare server queried from Python;
#  3. queries: a Corridor run fills a map, a second run over it (fps 0.5, so the map holds still)
#     keeps the real mapper up, and QUERIES query_seq round trips are timed from Python, then from
#     the Rust client (example `query_rtt`), then the mapper's own parts of an answer are timed in
#     one process on a copy of its map file (example `mapper_parts`: the search as the mapper
#     calls it and on one thread, the stage summaries the mapper builds for a Stats query), and
#     the mapper's own Search stage is read from `dejavu stats`; once over the whole Corridor (222
#     frames of pool5, 50176-d) and once over its first 40 frames.
# Every block prints the load average: other work on the machine shows in the tails.
# DEJAVU_BENCH_FIFO=1 (as root): the query path under SCHED_FIFO, a measure of the round trip
# when it has the CPU on a loaded machine: every timed client (and the floor servers it starts)
# under `chrt -f 10`, the serving pipeline's mapper threads under `chrt -a -f -p 10`.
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
  cargo build --release -q -p dejavu-client --example closure_publisher --example query_rtt \
    --example rtt_floor --example mapper_parts
fi
bin="${CARGO_TARGET_DIR:-target}/release"
fifo=()
[ -n "${DEJAVU_BENCH_FIFO:-}" ] && fifo=(chrt -f 10)
# run CMD...: a timed command, under SCHED_FIFO with DEJAVU_BENCH_FIFO
run() { ${fifo[@]+"${fifo[@]}"} "$@"; }
load() { echo "(load average $(cut -d' ' -f1-3 /proc/loadavg))"; }
tmp=$(mktemp -d)
up=""
floor=""
cleanup() {
  for p in $up $floor; do kill -TERM "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done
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
echo "== $(date -u +'%F %H:%M UTC') $(nproc) CPUs, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)${fifo[*]:+, the query path under SCHED_FIFO}"
echo "== delivery: $COUNT closures at $RATE per s"
write_config closures "bench-py-closures-$$" ""
python3 clients/python/bench.py closures "$tmp/closures.toml" \
  "$bin/examples/closure_publisher" --rate "$RATE" --count "$COUNT"

# queries NAME SEQ EXTRA_SOURCE_LINES EXCLUDE_WINDOW
queries() {
  local prefix="bench-py-$1-$$" serve_source="fps = 0.5
loop = true"
  echo "== query_seq($2) round trips against the real mapper: $1"
  write_config "$1-fill" "$prefix" "$3" "$4"
  "$bin/dejavu" up --config "$tmp/$1-fill.toml" >/dev/null 2>"$tmp/$1-fill.err"
  # the same pipeline again over its map, slowly: the map holds still while it is queried
  write_config "$1-serve" "$prefix" "$3
$serve_source" "$4"
  "$bin/dejavu" up --config "$tmp/$1-serve.toml" >/dev/null 2>"$tmp/$1-serve.err" &
  up=$!
  for _ in $(seq 100); do
    "$bin/dejavu" stats --config "$tmp/$1-serve.toml" --timeout 0.5 >/dev/null 2>&1 && break
    sleep 0.2
  done
  if [ -n "${DEJAVU_BENCH_FIFO:-}" ]; then
    for p in $(pgrep -P "$up" -f dejavu-mapper); do chrt -a -f -p 10 "$p"; done
  fi
  echo "-- the real mapper $(load)"
  run python3 clients/python/bench.py queries "$tmp/$1-serve.toml" --seq "$2" --k 5 \
    --count "$QUERIES"
  run "$bin/examples/query_rtt" "$tmp/$1-serve.toml" "$2" "$QUERIES"
  echo "-- the mapper's Search stage (its histogram, in the Stats reply) $(load)"
  "$bin/dejavu" stats --config "$tmp/$1-serve.toml" | grep -E '^\| (stage|search) '
  echo "-- the mapper's parts, in one process $(load)"
  run "$bin/examples/mapper_parts" "$tmp/$prefix.djm" "$2" 1000 "$4"
  kill -TERM "$up"
  wait "$up" || true
  up=""
}
# floor WHEN: the round trip with no map behind it
floor_block() {
  echo "== the floor, $1 $(load)"
  run "$bin/examples/rtt_floor" --pipe "$QUERIES"
  run "$bin/examples/rtt_floor" "$tmp/closures.toml" "$QUERIES"
  run "$bin/examples/rtt_floor" "$tmp/closures.toml" "$QUERIES" --stats
  # the bare server on a prefix of its own, queried from Python
  write_config floor "bench-py-floor-$$" ""
  ${fifo[@]+"${fifo[@]}"} "$bin/examples/rtt_floor" --serve "$tmp/floor.toml" &
  floor=$!
  for _ in $(seq 100); do
    "$bin/dejavu" stats --config "$tmp/floor.toml" --timeout 0.5 >/dev/null 2>&1 && break
    sleep 0.2
  done
  echo "Python, the bare server:"
  run python3 clients/python/bench.py queries "$tmp/floor.toml" --seq 1 --k 5 --count "$QUERIES"
  kill -TERM "$floor"
  wait "$floor" || true
  floor=""
}
floor_block before
queries corridor 150 "" 108
queries first40 39 "max_frames = 40" 10
floor_block after
