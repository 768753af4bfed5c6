#!/bin/bash
# A compact-descriptor projection trained with the robot's own earlier run of the route
# (docs/algorithms/projection.md, "Training data"): for each Gardens Point pairing A -> B, a
# projection trained on the route's third run C (never evaluated in that pairing) plus the other
# datasets' images (scripts/projection-loo.sh's training set for Gardens Point), then
# `dejavu eval --projection` on A -> B (both matchers) beside the full descriptor. Only Gardens
# Point has a third run of its route among the shipped data. Outputs under OUT/NAME-*.
#   scripts/projection-own-run.sh OUT NAME [train-projection options...]
#   e.g. scripts/projection-own-run.sh reports/projection-own-run pca512 --dim 512
# Needs ../shared/datasets; descriptors come from the eval cache ($DEJAVU_CACHE or --cache in CACHE).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=$1; NAME=$2; shift 2
. scripts/projection-common.sh
OTHERS="$L6,$CO/ref,$CO/query"
# pairing -> the route's run it leaves out
declare -A THIRD=(
  [day_left-day_right]=night_right
  [day_left-night_right]=day_right
  [day_right-night_right]=day_left
)
mkdir -p "$OUT"
for p in day_left-day_right day_left-night_right day_right-night_right; do
  f=$OUT/$NAME-$p.safetensors
  "$B" train-projection --model squeezenet --layer pool5 --images "$GP/${THIRD[$p]},$OTHERS" \
    --out "$f" "${C[@]}" --quiet "$@"
  "$B" eval --dataset "$D/gardens_point_$p.toml" --model squeezenet --layers pool5 "${C[@]}" \
    --quiet --out "$OUT/$NAME-$p" --projection "$f" > /dev/null
  "$B" eval --dataset "$D/gardens_point_$p.toml" --model squeezenet --layers pool5 "${C[@]}" \
    --quiet --out "$OUT/full-$p" > /dev/null
done
echo "results: $OUT/{full,$NAME}-*/results.csv"
