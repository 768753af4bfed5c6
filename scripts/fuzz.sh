#!/usr/bin/env bash
# Fuzz one parser (or all) for SECONDS each with the in-tree, stable-Rust harness (fuzz/).
#   scripts/fuzz.sh PARSER SECONDS [extra dejavu-fuzz options]
#   PARSER: prototxt | caffemodel | safetensors | mapfile | headers | bag | cdr | all
# Prints, per parser, the inputs executed, exec/s and findings; the inputs of findings are
# saved under FUZZ_OUT/crashes/ (replay them with
#   ${CARGO_TARGET_DIR:-target}/release/dejavu-fuzz replay PARSER FILE...).
# Environment: FUZZ_JOBS (worker processes, default 2), FUZZ_SEED (default 1),
# FUZZ_MEM_MB (memory cap per worker, default 1024), FUZZ_OUT (default target/fuzz),
# CARGO_TARGET_DIR (where cargo builds the harness, default target).
# Exit status: 0 without findings, 1 with findings, 2 on a usage or harness error.
set -euo pipefail

if [[ $# -lt 2 ]]; then
    sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
fi
parser=$1
seconds=$2
shift 2
case "$parser" in
    prototxt | caffemodel | safetensors | mapfile | headers | bag | cdr | all) ;;
    *) echo "fuzz.sh: unknown parser '$parser' (prototxt, caffemodel, safetensors, mapfile, headers, bag, cdr, all)" >&2; exit 2 ;;
esac
[[ "$seconds" =~ ^[0-9]+([.][0-9]+)?$ ]] || { echo "fuzz.sh: SECONDS must be a number, got '$seconds'" >&2; exit 2; }

root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
cargo build --release -p dejavu-fuzz --quiet
target_dir=${CARGO_TARGET_DIR:-target}
echo "dejavu-fuzz: $(date -u +%Y-%m-%dT%H:%MZ), $(nproc) cores, $(uname -m), $(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
exec "$target_dir/release/dejavu-fuzz" run "$parser" \
    --seconds "$seconds" \
    --jobs "${FUZZ_JOBS:-2}" \
    --seed "${FUZZ_SEED:-1}" \
    --mem-mb "${FUZZ_MEM_MB:-1024}" \
    --out "${FUZZ_OUT:-target/fuzz}" \
    "$@"
