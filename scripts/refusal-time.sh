#!/usr/bin/env bash
# scripts/refusal-time.sh [RUNS]: how long `dejavu up` takes to refuse what can never work
# (issue 16, item 4), each case RUNS times (default 3): from the start of `dejavu up` to its
# exit, the exit status (78, EXIT_PERMANENT, expected), whether the last line names the key,
# and whether the map file stayed absent (refused before any frame). Prints a table: the cases,
# min / max seconds, and "ok" when every run exited 78 naming the key with no map written.
# Release build first: cargo build --release --bins.
set -euo pipefail
RUNS=${1:-3}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BIN=${DEJAVU_BIN:-$ROOT/target/release}
[ -x "$BIN/dejavu" ] || { echo "no $BIN/dejavu: cargo build --release --bins" >&2; exit 2; }
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
touch "$WORK/plain-file"

# config NAME, with sed-style edits applied to the base text
base() { # name
  cat <<TOML
[system]
prefix = "refuse-$$-$1"
iceoryx2_config = "$ROOT/configs/iceoryx2.toml"
restart_backoff_ms = 100
[source]
folders = ["$ROOT/data/corridor/ref", "$ROOT/data/corridor/query"]
[model]
name = "squeezenet"
layers = ["pool5"]
backend = "cpu"
[mapper]
layer = "pool5"
map_file = "$WORK/$1.djm"
exclude_window = 30
TOML
}

# name | key the refusal must name | edit (a python expression over the text t)
CASES=(
  "layer the model lacks|model.layers|t.replace('layers = [\"pool5\"]', 'layers = [\"pool99\"]').replace('layer = \"pool5\"', 'layer = \"pool99\"')"
  "model.threads beyond the machine|model.threads|t.replace('backend = \"cpu\"', 'backend = \"cpu\"\nthreads = 100000')"
  "mapper.threads beyond the machine|mapper.threads|t + 'threads = 100000\n'"
  "max_descriptor_dim below the layer|transport.max_descriptor_dim|t + '[transport]\nmax_descriptor_dim = 100\n'"
  "unwritable map folder|mapper.map_file|t.replace('map_file = \"$WORK/', 'map_file = \"$WORK/plain-file/')"
  "missing source folder|source.folders|t.replace('corridor/query', 'corridor/nonesuch')"
)

ms() { echo $(( $(date +%s%N) / 1000000 )); }
printf '| refusal | key | runs | min s | max s | exit status | names the key | map absent |\n'
printf '| --- | --- | ---: | ---: | ---: | --- | --- | --- |\n'
all_ok=0
for c in "${CASES[@]}"; do
  IFS='|' read -r name key edit <<<"$c"
  tag=$(echo "$name" | tr -c 'a-z0-9' '-')
  base "$tag" >"$WORK/$tag.base"
  python3 - "$WORK/$tag.base" "$WORK/$tag.toml" <<PY
import sys
t = open(sys.argv[1]).read()
open(sys.argv[2], 'w').write($edit)
PY
  min=""; max=0; codes=""; named=yes; absent=yes
  for _ in $(seq 1 "$RUNS"); do
    rm -f "$WORK/$tag.djm"
    t0=$(ms)
    st=0
    DEJAVU_MODELS="$ROOT/models" "$BIN/dejavu" up --config "$WORK/$tag.toml" \
      >"$WORK/$tag.out" 2>"$WORK/$tag.err" || st=$?
    dt=$(( $(ms) - t0 ))
    [ -z "$min" ] || [ "$dt" -lt "$min" ] && min=$dt
    [ "$dt" -gt "$max" ] && max=$dt
    case " $codes " in *" $st "*) ;; *) codes="$codes $st" ;; esac
    tail -3 "$WORK/$tag.err" | grep -q -- "$key" || named=no
    [ -e "$WORK/$tag.djm" ] && absent=no
  done
  codes=${codes# }
  printf '| %s | `%s` | %s | %.2f | %.2f | %s | %s | %s |\n' "$name" "$key" "$RUNS" \
    "$(echo "$min / 1000" | bc -l)" "$(echo "$max / 1000" | bc -l)" "$codes" "$named" "$absent"
  if [ "$codes" != 78 ] || [ "$named" != yes ] || [ "$absent" != yes ] || [ "$max" -ge 2000 ]; then
    all_ok=1
    echo "    last lines of $name:"; tail -3 "$WORK/$tag.err" | sed 's/\x1b\[[0-9;]*m//g; s/^/    /'
  fi
done
echo "== $(date -u +%FT%TZ), $(nproc) CPUs, load $(cut -d' ' -f1-3 /proc/loadavg)"
exit "$all_ok"
