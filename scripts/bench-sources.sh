#!/usr/bin/env bash
# The GStreamer source against the folder source, through `dejavu up` (issue 15's targets):
#  1. the same N 640x480 JPEG frames (videotestsrc, jpegenc; chroma sampling 4:2:0, as the
#     shipped datasets' JPEGs and most cameras' files have it, or FORMAT=Y444 for 4:4:4), once
#     as a folder and once as `multifilesrc ! jpegdec ! videoconvert`, both paced by the
#     extractor's back-pressure: the ingest process's CPU time per frame (all its threads: for
#     the folder the image crate's decode, for GStreamer libjpeg's decode, conversion and the
#     copy into shared memory) and its decode stage (time to get a frame's pixels into the
#     loaned sample);
#  2. a live 640x480 30 fps videotestsrc with live_policy = "latest" for SECS seconds: frames in
#     per second, published, dropped, and ingest's peak memory (no queue grows).
# Needs the binaries (cargo build --release && cargo build --release -p dejavu-ingest --features
# gstreamer) and gst-launch-1.0. BIN=target/debug to use the dev build.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release}
N=${N:-300}
SECS=${SECS:-20}
FORMAT=${FORMAT:-I420}
root=$(pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/frames"
gst-launch-1.0 -q videotestsrc num-buffers="$N" pattern=smpte \
  ! video/x-raw,width=640,height=480,format=$FORMAT ! jpegenc quality=95 ! multifilesink location="$work/frames/%05d.jpg"

config() { # name, [source] lines
  cat >"$work/$1.toml" <<TOML
[system]
prefix = "bench-src-$1-$$"
iceoryx2_config = "$root/configs/iceoryx2.toml"
log = "info"
[source]
$2
[model]
name = "squeezenet"
layers = ["pool5"]
backend = "cpu"
[mapper]
layer = "pool5"
map_file = "$work/$1.djm"
exclude_window = 30
threshold = 0.5
[cpu]
split = true
TOML
}

# Runs `dejavu up` on config $1, sampling the ingest process's CPU ticks and peak RSS until it
# ends; prints "ticks rss_kb" into $work/$1.cpu and the log into $work/$1.log.
run() {
  DEJAVU_MODELS="$root/models" "$BIN/dejavu" up --config "$work/$1.toml" >"$work/$1.out" 2>"$work/$1.log" &
  local up=$! pid="" ticks=0 rss=0
  while kill -0 "$up" 2>/dev/null; do
    [[ -z $pid ]] && pid=$(pgrep -P "$up" -f dejavu-ingest | head -1 || true)
    if [[ -n $pid && -r /proc/$pid/stat ]]; then
      ticks=$(awk '{print $14 + $15}' "/proc/$pid/stat" 2>/dev/null || echo "$ticks")
      rss=$(awk '/VmHWM/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo "$rss")
    fi
    sleep 0.05
  done
  wait "$up" || { echo "dejavu up failed:"; tail -20 "$work/$1.log"; exit 1; }
  echo "$ticks $rss" >"$work/$1.cpu"
}

plain() { sed 's/\x1b\[[0-9;]*m//g' "$1"; }
field() { # log, message, key
  plain "$1" | grep "$2" | grep -o "$3=[^ ]*" | head -1 | cut -d= -f2 | tr -d '"'
}
stage() { # log, stage -> p50_us
  plain "$1" | grep 'latency' | grep 'ingest' | grep "stage=\"\?$2" | grep -o 'p50_us=[^ ]*' | head -1 | cut -d= -f2
}

hz=$(getconf CLK_TCK)
config folder "folders = [\"$work/frames\"]"
config gst "gstreamer = \"multifilesrc location=$work/frames/%05d.jpg caps=image/jpeg,framerate=30/1 ! jpegdec ! videoconvert\""
for s in folder gst; do run $s; done
echo "== 1. $N frames 640x480 JPEG from $FORMAT, back-pressure ($BIN, $(nproc) CPUs)"
printf '%-10s %12s %16s %14s\n' source frames cpu_ms/frame decode_p50_us
for s in folder gst; do
  read -r ticks _ <"$work/$s.cpu"
  frames=$(field "$work/$s.log" "$([[ $s == folder ]] && echo 'ingest done' || echo 'gstreamer done')" frames)
  awk -v t="$ticks" -v hz="$hz" -v n="$frames" -v s="$s" -v d="$(stage "$work/$s.log" decode)" \
    'BEGIN { printf "%-10s %12d %16.3f %14s\n", s, n, t * 1000 / hz / n, d }'
done
read -r tf _ <"$work/folder.cpu"; read -r tg _ <"$work/gst.cpu"
awk -v a="$tf" -v b="$tg" -v hz="$hz" -v n="$N" \
  'BEGIN { printf "gstreamer adds %.3f ms of ingest CPU per frame over the folder source\n", (b - a) * 1000 / hz / n }'

config live "gstreamer = \"videotestsrc is-live=true num-buffers=$((30 * SECS)) ! video/x-raw,width=640,height=480,framerate=30/1 ! videoconvert\"
live_policy = \"latest\""
run live
log="$work/live.log"
frames=$(field "$log" "gstreamer done" frames)
dropped=$(field "$log" "gstreamer done" dropped)
read -r _ rss <"$work/live.cpu"
echo "== 2. live 640x480 at 30 fps for ${SECS} s, live_policy = \"latest\""
awk -v f="$frames" -v d="$dropped" -v s="$SECS" -v r="$rss" \
  'BEGIN { printf "frames in %d (%.1f/s), published %d (%.1f/s), dropped %d; ingest peak RSS %.1f MiB\n", f + d, (f + d) / s, f, f / s, d, r / 1024 }'
