#!/usr/bin/env bash
# A checkpoint on several sets of unseen SKUs at once, one table: 30 SKUs a set is a small sample
# (the shipped checkpoint's hard mask mAP50 spans 0.66-0.77 over four draws), so compare stages on all.
# Usage: scripts/eval_sets.sh [model=models/cpu] [set ...]   (default sets: data/heldout data/val
#        data/test4001 data/test5001, made by README's synth commands). Extra eval flags via EVAL_FLAGS.
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:-models/cpu}
shift || true
sets=("$@")
[ ${#sets[@]} -gt 0 ] || sets=(data/heldout data/val data/test4001 data/test5001)
bin=${CARGO_TARGET_DIR:-target}/release/skupatch
[ -x "$bin" ] || cargo build --release --bin skupatch
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
reports=()
for s in "${sets[@]}"; do
  [ -f "$s/annotations.json" ] || { echo "skipping $s: no annotations.json (see README's synth commands)" >&2; continue; }
  out="$tmp/$(basename "$s").json"
  # shellcheck disable=SC2086
  "$bin" eval --model "$model" --data "$s" --patches 1,5 --out "$out" ${EVAL_FLAGS:-} >/dev/null 2>&1
  reports+=("$s=$out")
done
python3 - "$model" "${reports[@]}" <<'PY'
import json, sys
model, pairs = sys.argv[1], sys.argv[2:]
print(f"{model}: mask mAP50 / mAP75")
print("| set | 1 patch easy | 1 patch hard | 5 patches easy | 5 patches hard |")
print("| --- | --- | --- | --- | --- |")
for pair in pairs:
    name, path = pair.split("=", 1)
    by = json.load(open(path))["by_patches"]
    cells = []
    for p in ("1", "5"):
        for sub in ("easy", "hard"):
            m = by[p][sub]["segm"]
            cells.append(f"{m['map50']:.3f} / {m['map75']:.3f}")
    print(f"| {name} | " + " | ".join(cells) + " |")
PY
