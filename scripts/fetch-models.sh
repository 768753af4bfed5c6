#!/usr/bin/env bash
# Download the official Caffe weights of the AlexNet family and GoogLeNet into a models folder
# that dejavu's search path can see (default: ./models-cache; point DEJAVU_MODELS or
# --models-dir at it). Layout written, one folder per registry model:
#
#   DIR/bvlc_alexnet/bvlc_alexnet.caffemodel                      -> --model alexnet
#   DIR/bvlc_reference_caffenet/bvlc_reference_caffenet.caffemodel -> --model caffenet
#   DIR/bvlc_googlenet/bvlc_googlenet.caffemodel                  -> --model googlenet
#   DIR/places365_alexnet/alexnet_places365.caffemodel            -> --model places365-alexnet
#   DIR/places365_googlenet/googlenet_places365.caffemodel        -> --model places365-googlenet
#   DIR/places205_alexnet/ (placesCNN_upgraded.tar.gz unpacked)   -> --model places205-alexnet
#
# Checksums: BVLC publishes SHA-1 (not SHA-256) for its models (models/*/readme.md in
# BVLC/caffe); those are verified. The Places servers publish no checksum that we know of: for
# those the script prints the SHA-256 it computed so you can record it, and says it could not
# verify. We do not invent checksums.
#
# Usage: scripts/fetch-models.sh [--dir DIR] [MODEL...]   (MODEL: alexnet caffenet googlenet
#        places365-alexnet places365-googlenet places205-alexnet; default: all)
set -euo pipefail

DIR=models-cache
MODELS=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --dir) DIR="$2"; shift 2 ;;
    -h|--help) sed -n '2,22p' "$0"; exit 0 ;;
    *) MODELS+=("$1"); shift ;;
  esac
done
[[ ${#MODELS[@]} -eq 0 ]] && MODELS=(alexnet caffenet googlenet places365-alexnet places365-googlenet places205-alexnet)

if command -v curl >/dev/null; then
  fetch() { curl -fL --retry 2 --connect-timeout 20 -o "$2" "$1"; }
elif command -v wget >/dev/null; then
  fetch() { wget -O "$2" "$1"; }
else
  echo "error: neither curl nor wget is installed" >&2; exit 1
fi

failed=0
# get NAME URL FOLDER FILE SHA1-or-empty
get() {
  local name="$1" url="$2" folder="$DIR/$3" file="$4" sha1="$5"
  mkdir -p "$folder"
  local out="$folder/$file"
  if [[ -s "$out" ]]; then
    echo "$name: $out already present"
  else
    echo "$name: downloading $url"
    if ! fetch "$url" "$out.part"; then
      rm -f "$out.part"
      echo "error: $name: could not download $url - the network or the server is unreachable from here" >&2
      failed=1; return 0
    fi
    mv "$out.part" "$out"
  fi
  if [[ -n "$sha1" ]]; then
    local got; got=$(sha1sum "$out" | cut -d' ' -f1)
    if [[ "$got" != "$sha1" ]]; then
      echo "error: $name: SHA-1 mismatch for $out: got $got, BVLC publishes $sha1 (file removed)" >&2
      rm -f "$out"; failed=1; return 0
    fi
    echo "$name: SHA-1 verified ($sha1)"
  else
    echo "$name: NOT VERIFIED (no published checksum known); SHA-256 $(sha256sum "$out" | cut -d' ' -f1)"
  fi
}

for m in "${MODELS[@]}"; do
  case "$m" in
    alexnet) get alexnet http://dl.caffe.berkeleyvision.org/bvlc_alexnet.caffemodel \
        bvlc_alexnet bvlc_alexnet.caffemodel 9116a64c0fbe4459d18f4bb6b56d647b63920377 ;;
    caffenet) get caffenet http://dl.caffe.berkeleyvision.org/bvlc_reference_caffenet.caffemodel \
        bvlc_reference_caffenet bvlc_reference_caffenet.caffemodel 4c8d77deb20ea792f84eb5e6d0a11ca0a8660a46 ;;
    googlenet) get googlenet http://dl.caffe.berkeleyvision.org/bvlc_googlenet.caffemodel \
        bvlc_googlenet bvlc_googlenet.caffemodel 405fc5acd08a3bb12de8ee5e23a96bec22f08204 ;;
    places365-alexnet) get places365-alexnet http://places2.csail.mit.edu/models_places365/alexnet_places365.caffemodel \
        places365_alexnet alexnet_places365.caffemodel "" ;;
    places365-googlenet) get places365-googlenet http://places2.csail.mit.edu/models_places365/googlenet_places365.caffemodel \
        places365_googlenet googlenet_places365.caffemodel "" ;;
    places205-alexnet)
      get places205-alexnet http://places.csail.mit.edu/model/placesCNN_upgraded.tar.gz \
        places205_alexnet placesCNN_upgraded.tar.gz ""
      tgz="$DIR/places205_alexnet/placesCNN_upgraded.tar.gz"
      if [[ -s "$tgz" ]]; then
        # keep the caffemodel and the mean image (dejavu reads *mean*.binaryproto beside the weights)
        tar -xzf "$tgz" -C "$DIR/places205_alexnet" --strip-components=1 --wildcards '*.caffemodel' '*mean*.binaryproto' \
          || { echo "error: places205-alexnet: $tgz is not a complete archive" >&2; failed=1; }
      fi ;;
    *) echo "error: unknown model '$m'" >&2; failed=1 ;;
  esac
done

echo
echo "models folder: $DIR  (use: export DEJAVU_MODELS=$(cd "$DIR" && pwd), or --models-dir $DIR; check with: dejavu models)"
exit $failed
