#!/usr/bin/env bash
# Side-by-side CPU timing on this machine: dejavu vs onnxruntime (the same graphs, built from our
# prototxt with Caffe ceil pooling) and, when installed, PyTorch (torchvision's squeezenet1_1 and
# googlenet; CaffeNet built layer by layer as in its prototxt, since torchvision has none).
# Batch 1, 2 threads, median ms/image. Random weights everywhere: timing only.
#
#   scripts/bench-vs-peer.sh            # onnxruntime (pip-installed into .venv-peer) + dejavu
#   PEER_TORCH=1 scripts/bench-vs-peer.sh   # also pip install torch torchvision (large download)
#   WAIT_IDLE=1 scripts/bench-vs-peer.sh    # on a shared machine: before each measurement wait (up
#                                           # to 60 s) for >= 92 % idle CPU over 2 s
set -euo pipefail
cd "$(dirname "$0")/.."
THREADS=${THREADS:-2}
RUNS=${RUNS:-30}
VENV=${VENV:-.venv-peer}
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
"$PY" -c "import onnxruntime, onnx, numpy" 2>/dev/null || "$VENV/bin/pip" install -q onnxruntime onnx numpy
if [ "${PEER_TORCH:-0}" = 1 ]; then
  "$PY" -c "import torch, torchvision" 2>/dev/null || "$VENV/bin/pip" install -q torch torchvision
fi
cargo build --release -q -p dejavu
DEJAVU=target/release/dejavu

# model  prototxt  full-tap  early-tap  torchvision-name
MODELS=(
  "squeezenet models/squeezenet_v1.1/deploy.prototxt prob pool5 squeezenet1_1"
  "googlenet models/googlenet/deploy.prototxt prob - googlenet"
  "caffenet models/caffenet/deploy.prototxt prob pool5 caffenet"
)

wait_idle() {
  [ "${WAIT_IDLE:-0}" = 1 ] || return 0
  local end=$((SECONDS + 60)) t1 i1 t2 i2 a
  while [ $SECONDS -lt $end ]; do
    read -r -a a < /proc/stat; t1=$((a[1]+a[2]+a[3]+a[4]+a[5]+a[6]+a[7]+a[8])); i1=$((a[4]+a[5]))
    sleep 2
    read -r -a a < /proc/stat; t2=$((a[1]+a[2]+a[3]+a[4]+a[5]+a[6]+a[7]+a[8])); i2=$((a[4]+a[5]))
    [ $((100 * (i2 - i1) / (t2 - t1 + 1))) -ge 92 ] && return 0
  done
  echo "(no idle window within 60 s: measuring anyway)" >&2
}

dejavu_ms() { # model tap
  wait_idle
  # The JSON is read after the bench exits: piping it straight into python would start the
  # interpreter beside the timed forwards (+0.5-1 ms on the median on 2 cores).
  local json
  json=$("$DEJAVU" bench --model "$1" --layer "$2" --batch 1 --threads "$THREADS" --runs "$RUNS" --json)
  "$PY" -c "import json,sys; print('%.3f' % json.loads(sys.argv[1])['median_ms_per_image'])" "$json"
}

printf "%-12s %-6s %10s %10s %8s %10s %8s\n" model tap dejavu onnxrt ratio torch ratio
for line in "${MODELS[@]}"; do
  read -r name proto full early tv <<<"$line"
  [ -f "$proto" ] || { echo "$name: $proto missing, skipped"; continue; }
  for tap in "$full" "$early"; do
    [ "$tap" = "-" ] && continue
    d=$(dejavu_ms "$name" "$tap")
    wait_idle
    o=$("$PY" scripts/peer_onnx.py "$proto" "$tap" "$THREADS" "$RUNS")
    t="-"
    if [ "${PEER_TORCH:-0}" = 1 ] && [ "$tap" = "$full" ]; then
      t=$("$PY" - "$tv" "$THREADS" "$RUNS" <<'PYEOF'
import sys, time, statistics, torch, torchvision
name, threads, runs = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
torch.set_num_threads(threads)
nn = torch.nn
size = 224
if name == "caffenet":
    # torchvision has no CaffeNet (its alexnet is the later one-GPU variant: other widths, no
    # groups, no LRN), so the same graph as models/caffenet/deploy.prototxt is built here:
    # grouped conv2/4/5, Caffe LRN (alpha divided by the window, as Caffe), ceil pooling, 227 input.
    pool = lambda: nn.MaxPool2d(3, 2, ceil_mode=True)
    lrn = lambda: nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=1.0)
    m = nn.Sequential(
        nn.Conv2d(3, 96, 11, 4), nn.ReLU(), pool(), lrn(),
        nn.Conv2d(96, 256, 5, padding=2, groups=2), nn.ReLU(), pool(), lrn(),
        nn.Conv2d(256, 384, 3, padding=1), nn.ReLU(),
        nn.Conv2d(384, 384, 3, padding=1, groups=2), nn.ReLU(),
        nn.Conv2d(384, 256, 3, padding=1, groups=2), nn.ReLU(), pool(), nn.Flatten(),
        nn.Linear(9216, 4096), nn.ReLU(), nn.Linear(4096, 4096), nn.ReLU(), nn.Linear(4096, 1000), nn.Softmax(1),
    ).eval()
    size = 227
else:
    m = getattr(torchvision.models, name)(weights=None, **({"aux_logits": False, "init_weights": False} if name == "googlenet" else {})).eval()
x = torch.randn(1, 3, size, size)
with torch.no_grad():
    for _ in range(5): m(x)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter(); m(x); ts.append((time.perf_counter() - t0) * 1e3)
print("%.3f" % statistics.median(ts))
PYEOF
)
    fi
    ro=$("$PY" -c "print('%.2f' % ($d / $o))")
    rt="-"; [ "$t" != "-" ] && rt=$("$PY" -c "print('%.2f' % ($d / $t))")
    printf "%-12s %-6s %10s %10s %8s %10s %8s\n" "$name" "$tap" "$d" "$o" "$ro" "$t" "$rt"
  done
done
echo "ratio = dejavu / peer (below 1: dejavu faster). ms/image, batch 1, $THREADS threads, median of $RUNS."
