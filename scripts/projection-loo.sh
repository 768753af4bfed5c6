#!/bin/bash
# Leave-one-dataset-out evaluation of a compact-descriptor projection (docs/algorithms/projection.md):
# for each shipped dataset, a projection trained on the OTHER datasets' images only, then
# `dejavu eval --projection` on that dataset's pairings (both matchers). Outputs under OUT/NAME-*.
#   scripts/projection-loo.sh OUT NAME [train-projection options...]
#   e.g. scripts/projection-loo.sh reports/projection pca512 --dim 512
# Needs ../shared/datasets; descriptors come from the eval cache ($DEJAVU_CACHE or --cache in CACHE).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=$1; NAME=$2; shift 2
. scripts/projection-common.sh
declare -A TRAIN=(
  [corridor]="$GP/day_left,$GP/day_right,$GP/night_right,$L6"
  [gardens_point]="$L6,$CO/ref,$CO/query"
  [lip6]="$GP/day_left,$GP/day_right,$GP/night_right,$CO/ref,$CO/query"
)
declare -A EVAL=(
  [corridor]="$D/corridor.toml"
  [gardens_point]="$D/gardens_point_day_left-day_right.toml,$D/gardens_point_day_left-night_right.toml,$D/gardens_point_day_right-night_right.toml"
  [lip6]="$D/lip6_outdoor.toml"
)
mkdir -p "$OUT"
for s in corridor gardens_point lip6; do
  f=$OUT/$NAME-$s.safetensors
  "$B" train-projection --model squeezenet --layer pool5 --images "${TRAIN[$s]}" --out "$f" "${C[@]}" --quiet "$@"
  "$B" eval --dataset "${EVAL[$s]}" --model squeezenet --layers pool5 "${C[@]}" --quiet \
    --out "$OUT/$NAME-$s" --projection "$f" > /dev/null
  "$B" eval --dataset "${EVAL[$s]}" --model squeezenet --layers pool5 "${C[@]}" --quiet \
    --out "$OUT/full-$s" > /dev/null
done
echo "results: $OUT/{full,$NAME}-*/results.csv"
