#!/usr/bin/env bash
# GPU benchmark of the wgpu backend, for a machine with a real GPU (Vulkan / Metal / DX12):
#   1. builds the wgpu backend, its tests and its bench in release mode;
#   2. runs the parity checks on the hardware adapter (every layer type against the CPU backend,
#      SqueezeNet on the golden input, same nearest neighbours on corridor frames);
#   3. times SqueezeNet and GoogLeNet (to prob) and AlexNet up to pool5 at batch 1, 8 and 64,
#      GPU (device timestamps + wall time including upload and read-back) and CPU beside it;
#   4. prints the table last (Markdown, ready for docs/PERFORMANCE.md with the card's name).
# Designed to finish in under 5 minutes on a 16-core machine.
#
#   scripts/gpu-bench.sh                 # hardware GPU
#   scripts/gpu-bench.sh --software      # Mesa lavapipe, small batches: checks the script only
#   DEJAVU_SHARED=/path/to/shared scripts/gpu-bench.sh
# Extra arguments go to the bench binary (see shared/engine-wgpu/benches/gpu_forward.rs).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
invocation="$0 $*"

SHARED=${DEJAVU_SHARED:-../shared}
if [[ ! -d "$SHARED/models" ]]; then
  echo "error: $SHARED/models not found (../shared beside the repository, or set DEJAVU_SHARED)" >&2
  exit 1
fi
export DEJAVU_SHARED="$SHARED" DEJAVU_MODELS="$SHARED/models"

adapter=hardware
bench_args=(--cpu --batches 1,8,64 --warmup 3 --runs 20 --budget-s 5)
if [[ "${1:-}" == "--software" ]]; then
  shift
  adapter=software
  bench_args=(--software --cpu --batches 1,2 --warmup 1 --runs 2 --budget-s 3)
fi

echo "== build (release)"
cargo build --release -p dejavu-engine-wgpu --tests --benches

echo "== parity checks on the $adapter adapter"
log=$(mktemp)
trap 'rm -f "$log"' EXIT
if ! DEJAVU_TEST_ADAPTER=$adapter cargo test --release -p dejavu-engine-wgpu -- --test-threads 1 --nocapture >"$log" 2>&1; then
  grep -v XDG_RUNTIME_DIR "$log" | tail -40
  echo "error: parity checks failed on the $adapter adapter (log above)" >&2
  exit 1
fi
grep -E "^(test result|adapter:|SKIPPED)|vs golden|nearest" "$log" | awk '!seen[$0]++'

echo "== timing"
cargo bench -p dejavu-engine-wgpu --bench gpu_forward -- "${bench_args[@]}" "$@"
echo "(total $(( $(date +%s) - start )) s; command: $invocation)"
