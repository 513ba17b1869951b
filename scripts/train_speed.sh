#!/usr/bin/env bash
# Training samples per second, split batches (the default) against one pass (--single-pass), the two
# alternated twice on the same machine: median step time of STEPS steps (the first two left out).
#
#   scripts/train_speed.sh [DATA_DIR] [STEPS] [BATCH]
#
# Starts from the shipped checkpoint's weights with the last recipe stage's config; writes to /tmp only.
# With SKUPATCH_BIN_B=OTHER_BINARY, compares two builds (split batches both) instead of the two modes:
# e.g. a build of the commit before a change against one of the change, alternated the same way.
set -euo pipefail
cd "$(dirname "$0")/.."
data=${1:-data/val}; steps=${2:-12}; batch=${3:-2}
bin=${SKUPATCH_BIN:-${CARGO_TARGET_DIR:-target}/release/skupatch}
lscpu | grep -E 'Model name' || true
grep -o -w -E 'avx512f|avx2|fma' /proc/cpuinfo | sort -u | tr '\n' ' '; echo
modes=(split single); [ -n "${SKUPATCH_BIN_B:-}" ] && modes=(A B)
for run in 1 2; do
  for mode in "${modes[@]}"; do
    out=$(mktemp -d)
    extra=(); [ "$mode" = single ] && extra=(--single-pass)
    exe=$bin; [ "$mode" = B ] && exe=$SKUPATCH_BIN_B
    "$exe" train --model-config configs/cpu_stage18.json --data "$data" --out "$out" --steps "$steps" \
      --batch-size "$batch" --lr 1e-5 --log-every 0 --checkpoint-every 0 --mask-dice 2 \
      --init-weights models/cpu/model.safetensors --class-iou-power 1 --class-mask-iou \
      "${extra[@]}" 2>/dev/null >"$out/summary.json"
    python3 - "$mode" "$run" "$batch" "$out/summary.json" <<'PY'
import json, statistics, sys
mode, run, batch, path = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
secs = [r["secs"] for r in json.load(open(path))["history"]][2:]
m = statistics.median(secs)
print(f"run {run} {mode:6s} median step {m:.3f} s  {batch / m:.2f} samples/s")
PY
    rm -rf "$out"
  done
done
