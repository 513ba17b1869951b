#!/usr/bin/env bash
# A training run judged as a shipping candidate, the way the shipped checkpoint was made and measured:
# export f16 with the shipped operating point, measure its own score threshold on `data/valart` (the
# validation draw whose artwork sources training never sees), then report `data/valart`,
# `data/valart2` (5 patches) and the shared dev set over gRPC.
#
#   scripts/candidate_eval.sh RUN_DIR OUT_DIR
#
# OUT_DIR gets the checkpoint (model.safetensors, config.json, inference.json) and eval_valart.json,
# eval_valart2.json, dev.json (+ dev.summary.json). Needs the sets of README's recipe, a release build and what
# scripts/devset_eval.sh needs.
set -euo pipefail
cd "$(dirname "$0")/.."
run=${1:?training run dir}; out=${2:?output dir}
bin=${CARGO_TARGET_DIR:-target}/release/skupatch
"$bin" export --run "$run" --out "$out" >/dev/null
cp models/cpu/inference.json "$out/inference.json"
"$bin" eval --model "$out" --data data/valart --patches 5 --out "$out/eval_valart.json" \
  --mask-threshold 0.45 --write-threshold >/dev/null 2>&1
"$bin" eval --model "$out" --data data/valart2 --patches 5 --out "$out/eval_valart2.json" >/dev/null 2>&1
scripts/devset_eval.sh "$out" "$out/dev.json" >"$out/dev.log" 2>&1
python3 - "$out" <<'PY'
import json, sys
out = sys.argv[1]
thr = json.load(open(f"{out}/inference.json"))["score_threshold"]
print(f"{out} (score threshold {thr:.3f}): 5 patches, mask mAP50 easy / hard (mAP75 easy / hard)")
for name in ("valart", "valart2"):
    by = json.load(open(f"{out}/eval_{name}.json"))["by_patches"]["5"]
    e, h = by["easy"]["segm"], by["hard"]["segm"]
    print(f"| data/{name} | {e['map50']:.3f} / {h['map50']:.3f} ({e['map75']:.3f} / {h['map75']:.3f}) |")
m = json.load(open(f"{out}/dev.summary.json"))["metrics"]
e, h, hb = m["easy"]["segm"], m["hard"]["segm"], m["hard"]["bbox"]
print(f"| dev set (gRPC) | {e['mAP50']:.3f} / {h['mAP50']:.3f} ({e['mAP75']:.3f} / {h['mAP75']:.3f}); "
      f"hard mAP50:95 {h['mAP50:95']:.3f}, AR@100 {h['AR@100']:.3f}, box mAP75 {hb['mAP75']:.3f} |")
PY
