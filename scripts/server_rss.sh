#!/usr/bin/env bash
# Peak memory of the server process alone under concurrent Segment load: the release server on the
# shipped checkpoint, C grpcurl loops (separate processes) for S seconds, then VmHWM from /proc.
# Usage: scripts/server_rss.sh [clients=8] [seconds=20] [max_batch_size=8]
set -euo pipefail
cd "$(dirname "$0")/.."
clients=${1:-8}
seconds=${2:-20}
max_batch=${3:-8}
bin=${CARGO_TARGET_DIR:-target}/release/skupatch
grpcurl=target/tools/grpcurl
[ -x "$bin" ] || cargo build --release --bin skupatch
[ -x "$grpcurl" ] || bash scripts/fetch_grpcurl.sh
tmp=$(mktemp -d)
addr=127.0.0.1:$((20000 + RANDOM % 20000))
"$bin" serve --listen "$addr" --database "sqlite://$tmp/rss.db?mode=rwc" \
  --max-batch-size "$max_batch" >"$tmp/server.log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true; rm -rf "$tmp"' EXIT
for _ in $(seq 1 300); do
  "$grpcurl" -plaintext "$addr" grpc.health.v1.Health/Check 2>/dev/null | grep -q '"SERVING"' && break
  sleep 0.2
done
idle_kb=$(awk '/VmRSS/ {print $2}' /proc/$pid/status)

"$bin" synth --out "$tmp/data" --scenes 1 --skus 2 --seed 7 --split test >/dev/null
python3 - "$tmp" <<'PY'
import base64, glob, json, sys
tmp = sys.argv[1]
ann = json.load(open(f"{tmp}/data/annotations.json"))
sku = ann["categories"][0]["name"]
patches = [base64.b64encode(open(p, "rb").read()).decode()
           for p in sorted(glob.glob(f"{tmp}/data/patches/{sku}/*.png"))]
json.dump({"sku_id": sku, "patches": patches}, open(f"{tmp}/register.json", "w"))
scene = open(f"{tmp}/data/images/{ann['images'][0]['file_name']}", "rb").read()
json.dump({"image": base64.b64encode(scene).decode(), "sku_ids": [sku]}, open(f"{tmp}/segment.json", "w"))
PY
"$grpcurl" -plaintext -d @ "$addr" skupatch.v1.SkuRegistry/RegisterSku <"$tmp/register.json" >/dev/null

end=$(( $(date +%s) + seconds ))
for c in $(seq 1 "$clients"); do
  (n=0; while [ "$(date +%s)" -lt "$end" ]; do
     "$grpcurl" -plaintext -d @ "$addr" skupatch.v1.Segmenter/Segment <"$tmp/segment.json" >/dev/null && n=$((n + 1))
   done; echo "$n" >"$tmp/calls.$c") &
done
wait $(jobs -p | grep -v "^$pid$") 2>/dev/null || true
calls=$(cat "$tmp"/calls.* | awk '{s += $1} END {print s}')
hwm_kb=$(awk '/VmHWM/ {print $2}' /proc/$pid/status)
echo "server alone: idle RSS $((idle_kb / 1024)) MB, peak RSS $((hwm_kb / 1024)) MB after $calls Segment calls from $clients clients in ${seconds}s (max batch $max_batch)"
