#!/usr/bin/env bash
# A checkpoint on several sets of unseen SKUs at once, one table: 30 SKUs a set is a small sample
# (the shipped checkpoint's hard mask mAP50 spans 0.66-0.77 over four draws), so compare stages on all.
# Usage: scripts/eval_sets.sh [model=models/cpu] [set ...]   (sets made by README's synth commands;
#        `val`: the three validation draws stages and settings are chosen on; `report`: the five draws
#        nothing is chosen on; default: both). Extra eval flags via EVAL_FLAGS; REPORT_DIR=dir keeps
#        each set's JSON report there as eval_<set>.json (else in a temporary folder, removed at exit).
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:-models/cpu}
shift || true
val=(data/val data/val3002 data/val3003)
report=(data/heldout data/test4001 data/test5001 data/test6001 data/test6002)
sets=()
for a in "$@"; do
  case $a in
    val) sets+=("${val[@]}") ;;
    report) sets+=("${report[@]}") ;;
    *) sets+=("$a") ;;
  esac
done
[ ${#sets[@]} -gt 0 ] || sets=("${val[@]}" "${report[@]}")
bin=${CARGO_TARGET_DIR:-target}/release/skupatch
[ -x "$bin" ] || cargo build --release --bin skupatch
if [ -n "${REPORT_DIR:-}" ]; then
  mkdir -p "$REPORT_DIR"
  dir=$REPORT_DIR
else
  dir=$(mktemp -d)
  trap 'rm -rf "$dir"' EXIT
fi
reports=()
for s in "${sets[@]}"; do
  [ -f "$s/annotations.json" ] || { echo "skipping $s: no annotations.json (see README's synth commands)" >&2; continue; }
  out="$dir/eval_$(basename "$s").json"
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
rows = []
for pair in pairs:
    name, path = pair.split("=", 1)
    by = json.load(open(path))["by_patches"]
    vals = [(by[p][sub]["segm"]["map50"], by[p][sub]["segm"]["map75"])
            for p in ("1", "5") for sub in ("easy", "hard")]
    rows.append(vals)
    print(f"| {name} | " + " | ".join(f"{a:.3f} / {b:.3f}" for a, b in vals) + " |")
# One draw of 30 SKUs swings hard figures by ~0.02 between stages: the mean is steadier.
if len(rows) > 1:
    mean = [tuple(sum(r[i][k] for r in rows) / len(rows) for k in (0, 1)) for i in range(4)]
    print(f"| mean of {len(rows)} | " + " | ".join(f"{a:.3f} / {b:.3f}" for a, b in mean) + " |")
PY
