#!/usr/bin/env bash
# scripts/kill-test.sh SERVICES RUNS [FPS] [FRAMES]: the kill -9 matrix. For each SERVICE (a
# comma-separated list of ingest, extractor, mapper, supervisor, or `all`) and each FPS (a
# comma-separated list, default 0), RUNS consecutive runs of the bundled Corridor, looping
# (FRAMES frames; default 666 at fps 0, 222 at fps <= 30, 7 s of frames above), each with
# SERVICE killed with SIGKILL at a random moment 1-6 s after ingest started (KILL_DELAY="LO HI"
# changes it). Then the map file is checked: every seq 0..FRAMES-1 exactly once, in order.
#
#   ingest, extractor, mapper: `dejavu up` restarts the killed service and must exit 0.
#   supervisor: `dejavu up` itself is killed; its services must die with it (the time until the
#     last is gone is printed), and a new `dejavu up` over the same config and map file must
#     finish the traversal (exit 0).
#
# A run where the service was no longer running at the chosen moment (the run was over) does
# not count: the run is made again, up to 2 * RUNS tries per cell. A `dejavu up` that has not
# exited after KILL_RUN_LIMIT seconds (default 300) is interrupted and counted as failed.
# Prints one line per run, then a table per (service, fps): runs killed mid-run, frames lost and
# duplicated, runs failed, and the mapper's gap refusals (descriptors refused because a frame
# before them had not arrived, sent again after: no loss in the map, but a frame the transport
# dropped or a stale one of a killed process). Logs of failed runs are kept in KILL_OUT (default a temp folder).
# Release build first: cargo build --release --bins. Run it niced on a shared machine:
#   nice -n 10 scripts/kill-test.sh all 20 0,30,100
set -euo pipefail
USAGE="usage: kill-test.sh ingest|extractor|mapper|supervisor|all[,...] RUNS [FPS[,FPS...]] [FRAMES]"
SERVICES=${1:?$USAGE}
RUNS=${2:?$USAGE}
FPSES=${3:-0}
FRAMES_ARG=${4:-}
[ "$SERVICES" = all ] && SERVICES=ingest,extractor,mapper,supervisor
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BIN=${DEJAVU_BIN:-$ROOT/target/release}
[ -x "$BIN/dejavu" ] || { echo "no $BIN/dejavu: cargo build --release --bins" >&2; exit 2; }
read -r DLO DHI <<<"${KILL_DELAY:-1 6}"
LIMIT=${KILL_RUN_LIMIT:-300}
OUT=${KILL_OUT:-$(mktemp -d)}
mkdir -p "$OUT"
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

# map file helpers: scripts/map_seqs.py reads the place records (docs/MAPFILE.md)
map_check() { python3 "$(dirname "$0")/map_seqs.py" "$1" --check "$2"; }
map_records() { python3 "$(dirname "$0")/map_seqs.py" "$1" --count 2>/dev/null || echo 0; }
rand_delay() { python3 -c "import random; print(round(random.uniform($DLO, $DHI), 2))"; }

# waits (bounded by LIMIT) for the `dejavu up` of pid $1 (a child of this shell); sets ST to its
# status ("ok", "exit N", "hang")
wait_up() {
  local up=$1 t=0
  while kill -0 "$up" 2>/dev/null; do
    if [ "$t" -ge $((LIMIT * 10)) ]; then
      kill -INT "$up" 2>/dev/null || true; sleep 5; kill -9 "$up" 2>/dev/null || true
      wait "$up" 2>/dev/null || true; ST=hang; return
    fi
    sleep 0.1; t=$((t + 1))
  done
  if wait "$up"; then ST=ok; else ST="exit $?"; fi
}

start_up() { # config stdout stderr
  # one session for every `dejavu up` of a run: the one after a killed supervisor continues its
  # traversal (a new session would store the sequence again from its start)
  DEJAVU_MODELS="$ROOT/models" "$BIN/dejavu" up --config "$1" --session kill-test >>"$2" 2>>"$3" &
  UP=$!
}

write_config() { # path prefix fps frames map
  cat >"$1" <<TOML
[system]
prefix = "$2"
iceoryx2_config = "$ROOT/configs/iceoryx2.toml"
restart_backoff_ms = 100
[source]
folders = ["$ROOT/data/corridor/ref", "$ROOT/data/corridor/query"]
fps = $3
loop = true
max_frames = $4
[model]
name = "squeezenet"
layers = ["pool5"]
[mapper]
layer = "pool5"
map_file = "$5"
exclude_window = 30
threshold = 0.68
threads = 1
[cpu]
split = true
TOML
}

# one run; sets RUN_KILLED (1 when the service was killed while running), RUN_LOST, RUN_DUP,
# RUN_FAILED and prints its line
one_run() { # service fps frames tag
  local service=$1 fps=$2 frames=$3 tag=$4
  local cfg="$WORK/$tag.toml" map="$WORK/$tag.djm" out="$WORK/$tag.out" err="$WORK/$tag.err"
  rm -f "$map" "$out" "$err"
  write_config "$cfg" "kt-$$-$tag" "$fps" "$frames" "$map"
  start_up "$cfg" "$out" "$err"
  local up=$UP
  for _ in $(seq 1 600); do pgrep -P "$up" -f dejavu-ingest >/dev/null && break; sleep 0.1; done
  local delay; delay=$(rand_delay)
  sleep "$delay"
  local at; at=$(map_records "$map")
  local what st extra=""
  RUN_KILLED=0
  if [ "$service" = supervisor ]; then
    local kids; kids=$(pgrep -P "$up" | tr '\n' ' ' || true)
    if kill -0 "$up" 2>/dev/null && [ -n "$kids" ]; then
      kill -9 "$up"; wait "$up" 2>/dev/null || true
      RUN_KILLED=1
      local t0 gone=timeout; t0=$(date +%s%N)
      for _ in $(seq 1 300); do
        local alive=0
        for k in $kids; do kill -0 "$k" 2>/dev/null && alive=1; done
        [ "$alive" = 0 ] && { gone="$(( ($(date +%s%N) - t0) / 1000000 )) ms"; break; }
        sleep 0.1
      done
      what="killed dejavu up $up after ${delay}s ($at stored), services gone in $gone"
      if [ "$gone" = timeout ]; then
        extra="services still alive 30 s after the supervisor: $kids"
        for k in $kids; do kill -9 "$k" 2>/dev/null || true; done
      fi
      echo "-- second dejavu up" >>"$err"
      start_up "$cfg" "$out" "$err"
      wait_up "$UP"; st=$ST
    else
      what="not running after ${delay}s"
      wait_up "$up"; st=$ST
    fi
  else
    local pid; pid=$(pgrep -P "$up" -f "dejavu-$service" | head -1 || true)
    if [ -n "$pid" ]; then
      kill -9 "$pid"; RUN_KILLED=1; what="killed $pid after ${delay}s ($at stored)"
    else
      what="not running after ${delay}s"
    fi
    wait_up "$up"; st=$ST
  fi
  local res; res=$(map_check "$map" "$frames")
  # the mapper's gap refusals, summed over its processes (a killed one prints none)
  RUN_GAPS=$(sed 's/\x1b\[[0-9;]*m//g' "$err" | { grep -o 'mapper stopped.* gaps=[0-9]*' || true; } \
    | sed 's/.*gaps=//' | awk '{s += $1} END {print s + 0}')
  RUN_LOST=$(echo "$res" | awk '{print $4}'); RUN_DUP=$(echo "$res" | awk '{print $6}')
  local unexpected ordered
  unexpected=$(echo "$res" | awk '{print $8}'); ordered=$(echo "$res" | awk '{print $10}')
  RUN_FAILED=0
  if [ "$st" != ok ] || [ "$RUN_LOST" != 0 ] || [ "$RUN_DUP" != 0 ] || [ "$unexpected" != 0 ] \
    || [ "$ordered" != True ] || [ -n "$extra" ]; then
    RUN_FAILED=1
    cp "$cfg" "$out" "$err" "$OUT/" 2>/dev/null || true
  fi
  echo "$tag: $service $what; dejavu up $st; $res; gap refusals $RUN_GAPS${extra:+; $extra}"
  if [ "$RUN_FAILED" = 1 ]; then tail -5 "$err" | sed 's/^/    /'; fi
  rm -f "$map"
}

SUMMARY="$WORK/summary"
: >"$SUMMARY"
all_failed=0
IFS=, read -ra SVC <<<"$SERVICES"
IFS=, read -ra FPS <<<"$FPSES"
t_all=$(date +%s)
for fps in "${FPS[@]}"; do
  for service in "${SVC[@]}"; do
    case $service in ingest | extractor | mapper | supervisor) ;; *) echo "$USAGE" >&2; exit 2 ;; esac
    if [ -n "$FRAMES_ARG" ]; then frames=$FRAMES_ARG
    else frames=$(python3 -c "f=float('$fps'); print(666 if f == 0 else max(222, int(7 * f)))"); fi
    killed=0; tries=0; lost=0; dup=0; failed=0; gaps=0; t0=$(date +%s)
    while [ "$killed" -lt "$RUNS" ] && [ "$tries" -lt $((2 * RUNS)) ]; do
      tries=$((tries + 1))
      one_run "$service" "$fps" "$frames" "$service-$fps-$tries" >"$WORK/line"
      tee -a "$OUT/runs.txt" <"$WORK/line"
      [ "$RUN_KILLED" = 1 ] || continue
      killed=$((killed + 1)); lost=$((lost + RUN_LOST)); dup=$((dup + RUN_DUP))
      failed=$((failed + RUN_FAILED)); gaps=$((gaps + RUN_GAPS))
    done
    all_failed=$((all_failed + failed))
    echo "| $service | $fps | $frames | $killed | $((tries - killed)) | $lost | $dup | $failed | $gaps | $(($(date +%s) - t0)) |" >>"$SUMMARY"
  done
done
{
  echo "== kill -9 matrix, $(date -u +%FT%TZ), $(($(date +%s) - t_all)) s, runs of the bundled Corridor (looping), $(git -C "$ROOT" rev-parse --short HEAD 2>/dev/null), load $(cut -d' ' -f1-3 /proc/loadavg)"
  echo "| killed | fps | frames | runs killed mid-run | runs over before the kill (redone) | lost | duplicated | runs failed | gap refusals | seconds |"
  echo "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
  cat "$SUMMARY"
} | tee -a "$OUT/summary.md"
echo "logs: $OUT"
[ "$all_failed" = 0 ]
