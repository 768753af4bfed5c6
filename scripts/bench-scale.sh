#!/usr/bin/env bash
# The map at scale: for each size, build a map of real projected descriptors plus Gaussian
# distractors (fitted to them in the projected space) through DurableMap (f16 codes,
# approximate index), reload it in a fresh process and query it (approximate at several efforts,
# then exact), then faiss HNSWFlat and IVF-PQ (and with PEERS=1 hnsw_rs) on the same vectors.
# Results: one JSON line per phase in $OUT/results.jsonl, plotted (recall@10 against query time,
# scripts/plot-scale.py) to $OUT/recall-latency.png and .svg.
#
#   scripts/bench-scale.sh [SIZES...]          (default: 10000 100000)
#   env: DIM=256 CACHE=(dejavu eval's cache folder) OUT=target/bench-scale THREADS=2 QUERIES=500
#        REBUILD=1 WHITEN= (a shrinkage: whiten the projection, the nearly isotropic worst case;
#        empty: train-projection's default PCA) LEADING=N (the graph over each place's first N
#        values, `[mapper.graph] leading_values`; faiss and hnsw_rs keep all; and what exact
#        search on those values finds: scripts/bench-scale-leading.py) PEERS=1 (also
#        hnsw_rs on the same vectors: scripts/ann-peers, a crate of its own outside the
#        workspace)
#
# docs/PERFORMANCE.md (Map at scale) records the figures and the machine.
set -euo pipefail
cd "$(dirname "$0")/.."
DIM=${DIM:-256}
CACHE=${CACHE:-${DEJAVU_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/dejavu/descriptors}}
OUT=${OUT:-target/bench-scale}
THREADS=${THREADS:-2}
QUERIES=${QUERIES:-500}
REBUILD=${REBUILD:-1}
WHITEN=${WHITEN:-}
PEERS=${PEERS:-0}
LEADING=${LEADING:-}
SIZES=("$@")
[ ${#SIZES[@]} -gt 0 ] || SIZES=(10000 100000)
python3 -c "import faiss" 2>/dev/null || { echo "faiss missing: pip install faiss-cpu" >&2; exit 1; }
cargo build --release -p dejavu-index --example scale
if [ "$PEERS" = 1 ]; then
  cargo build --release --manifest-path scripts/ann-peers/Cargo.toml
  PEER_BIN=scripts/ann-peers/target/release/ann-peers
fi
BIN=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')/release/examples/scale
mkdir -p "$OUT"
echo "# $(date -u +%FT%TZ) $(hostname) $(nproc) CPUs, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" >> "$OUT/results.jsonl"
for n in "${SIZES[@]}"; do
  dir="$OUT/n$n"
  rb=()
  [ "$REBUILD" = 1 ] && rb=(--rebuild)
  [ -n "$WHITEN" ] && rb+=(--whiten "$WHITEN")
  lead=()
  [ -n "$LEADING" ] && lead=(--leading-values "$LEADING")
  "$BIN" build --places "$n" --dim "$DIM" --cache "$CACHE" --out "$dir" --queries "$QUERIES" --threads "$THREADS" "${rb[@]}" "${lead[@]}" | tee -a "$OUT/results.jsonl"
  # the peers build their graphs with the map's M and ef_construction (the build line's)
  read -r M EFC < <(tail -n 1 "$OUT/results.jsonl" | python3 -c 'import json,sys; d=json.load(sys.stdin); print(d["connectivity"], d["expansion_add"])')
  "$BIN" query --out "$dir" --threads "$THREADS" "${lead[@]}" | tee -a "$OUT/results.jsonl"
  python3 scripts/bench-scale-faiss.py "$dir" "$DIM" "$THREADS" "$M" "$EFC" | tee -a "$OUT/results.jsonl"
  if [ -n "$LEADING" ]; then
    python3 scripts/bench-scale-leading.py "$dir" "$DIM" "$LEADING" "$THREADS" | tee -a "$OUT/results.jsonl"
  fi
  if [ "$PEERS" = 1 ]; then
    "$PEER_BIN" "$dir" "$DIM" "$THREADS" "$M" "$EFC" | tee -a "$OUT/results.jsonl"
  fi
  rm -f "$dir/base.f32"
done
if python3 -c "import matplotlib" 2>/dev/null; then
  python3 scripts/plot-scale.py "$OUT/results.jsonl" "$OUT/recall-latency"
else
  echo "matplotlib missing (pip install matplotlib): no plot of $OUT/results.jsonl" >&2
fi
