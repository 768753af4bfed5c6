#!/usr/bin/env bash
# The C client's delivery at a given closure rate: clients/client/examples/closure_publisher.rs
# publishes COUNT real LoopClosure messages at RATE per second on a private prefix, the way the
# mapper does (one sample, then a map/updates event), and clients/c/examples/count_closures.c
# receives them through libdejavu (release build). Prints what arrived, what was missed and the
# delivery latency; exits non-zero when a closure was missed.
#
#   scripts/bench-c-client.sh [RATE] [COUNT]        (default: 1000 closures/s, 10000 closures)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
RATE=${1:-1000}
COUNT=${2:-10000}

# one cargo invocation, so both libraries share one feature set (no second build of the deps)
cargo build --release -p dejavu-c -p dejavu-client --lib --example closure_publisher

TMP=$(mktemp -d)
RECEIVER_PID=
cleanup() {
  if [ -n "$RECEIVER_PID" ]; then kill "$RECEIVER_PID" 2>/dev/null || true; fi
  rm -rf "$TMP"
}
trap cleanup EXIT

cc -std=c11 -O2 -I clients/c/include clients/c/examples/count_closures.c \
  -L target/release -ldejavu -Wl,-rpath,"$ROOT/target/release" -o "$TMP/count_closures"

# a pipeline config of its own prefix (only system and transport matter here; no services run)
cat >"$TMP/bench.toml" <<TOML
[system]
prefix = "bench-c-client-$$"
iceoryx2_config = "$ROOT/configs/iceoryx2.toml"
[source]
folders = ["$ROOT/data/corridor/ref"]
[model]
name = "squeezenet"
layers = ["pool5"]
[mapper]
layer = "pool5"
map_file = "$TMP/unused.djm"
exclude_window = 30
TOML

echo "machine: $(nproc) CPUs, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), load $(cut -d' ' -f1-3 /proc/loadavg)"
echo "publishing $COUNT closures at $RATE/s to the C client (libdejavu.so, release)"
"$TMP/count_closures" "$TMP/bench.toml" "$COUNT" >"$TMP/receiver.out" 2>&1 &
RECEIVER_PID=$!
for _ in $(seq 300); do
  grep -q '^connected' "$TMP/receiver.out" && break
  kill -0 "$RECEIVER_PID" 2>/dev/null || { cat "$TMP/receiver.out"; exit 1; }
  sleep 0.1
done
grep -q '^connected' "$TMP/receiver.out" || { echo "receiver did not connect"; cat "$TMP/receiver.out"; exit 1; }

target/release/examples/closure_publisher "$TMP/bench.toml" "$RATE" "$COUNT"
status=0
wait "$RECEIVER_PID" || status=$?
RECEIVER_PID=
grep -v '^connected' "$TMP/receiver.out"
echo "load after: $(cut -d' ' -f1-3 /proc/loadavg)"
exit "$status"
