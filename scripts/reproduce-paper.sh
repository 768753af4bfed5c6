#!/usr/bin/env bash
# Reproduces the paper's per-layer study (Hou, Zhang & Zhou, ICIA 2015, Tables I and III) on the
# datasets shipped in ../shared/datasets: every `all` layer of SqueezeNet v1.1 and GoogLeNet (and
# of the Places365 SqueezeNet when its weights are present) on Lip6 Outdoor, the three Gardens
# Point pairings (±2 frames, ±3 beside it) and Corridor. Writes reports/paper/ (results.csv,
# report.md, PR plots) and reports/paper-lighting/ (the SYNTHETIC lighting suite on Gardens
# Point day_left->day_right and Corridor).
#
# Env: DEJAVU_DATA_ROOT (default ../shared/datasets), DEJAVU_CACHE (default target/dejavu-cache;
# delete it for a cold run; every layer of three networks on 1885 images takes about 33 GB of
# disk there, half-precision), HANDCRAFTED (default "gist,bovw,vlad,fv"; "" for CNN only),
# VOCAB_TRAIN (training images for BoVW/VLAD/FV; default Gardens Point day_left, which is never
# a query in any shipped pairing).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA_ROOT=${DEJAVU_DATA_ROOT:-../shared/datasets}
CACHE=${DEJAVU_CACHE:-target/dejavu-cache}
HANDCRAFTED=${HANDCRAFTED-gist,bovw,vlad,fv}
VOCAB_TRAIN=${VOCAB_TRAIN:-$DATA_ROOT/gardens_point_walking/day_left}
MODELS=squeezenet,googlenet
if [ -f "${DEJAVU_MODELS:-../shared/models}/squeezenet_bn_places365/model.safetensors" ]; then
  MODELS=$MODELS,squeezenet-places365
fi
cargo build --release -p dejavu
DATASETS=configs/datasets/lip6_outdoor.toml,configs/datasets/gardens_point_day_left-day_right.toml,configs/datasets/gardens_point_day_right-night_right.toml,configs/datasets/gardens_point_day_left-night_right.toml,configs/datasets/corridor.toml
start=$(date +%s)
target/release/dejavu eval --dataset "$DATASETS" --model "$MODELS" --layers all \
  --descriptor "cnn${HANDCRAFTED:+,$HANDCRAFTED}" --vocab-train "$VOCAB_TRAIN" \
  --data-root "$DATA_ROOT" --cache "$CACHE" --out reports/paper > /dev/null
mid=$(date +%s)
target/release/dejavu eval --dataset configs/datasets/gardens_point_day_left-day_right.toml,configs/datasets/corridor.toml \
  --model squeezenet --layers pool5,fire6/concat,fire9/concat --lighting \
  --data-root "$DATA_ROOT" --cache "$CACHE" --out reports/paper-lighting > /dev/null
end=$(date +%s)
echo "reproduction: main $((mid - start)) s, lighting $((end - mid)) s, total $((end - start)) s (cache $CACHE)"
