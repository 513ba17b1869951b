#!/usr/bin/env bash
# Operator smoke test with a real grpcurl and no proto file (reflection): list, describe, health,
# RegisterSku and Segment with JSON bodies, and the returned mask decoded by pycocotools.
# Usage: scripts/grpcurl_smoke.sh [path/to/skupatch]   (default target/debug/skupatch)
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${1:-${CARGO_TARGET_DIR:-target}/debug/skupatch}
grpcurl=target/tools/grpcurl
[ -x "$grpcurl" ] || bash scripts/fetch_grpcurl.sh
tmp=$(mktemp -d)
port=$((20000 + RANDOM % 20000))
addr=127.0.0.1:$port
"$bin" serve --listen "$addr" --database "sqlite://$tmp/smoke.db?mode=rwc" >"$tmp/server.log" 2>&1 &
pid=$!
cleanup() { kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; rm -rf "$tmp"; }
trap cleanup EXIT
fail() { echo "SMOKE FAIL: $*"; echo "--- server log"; tail -n 40 "$tmp/server.log"; exit 1; }

for _ in $(seq 1 300); do
  if "$grpcurl" -plaintext "$addr" grpc.health.v1.Health/Check 2>/dev/null | grep -q '"SERVING"'; then break; fi
  kill -0 "$pid" 2>/dev/null || fail "server exited"
  sleep 0.2
done
"$grpcurl" -plaintext "$addr" grpc.health.v1.Health/Check | tee "$tmp/health.json"
grep -q '"SERVING"' "$tmp/health.json" || fail "health is not SERVING"

"$grpcurl" -plaintext "$addr" list | tee "$tmp/list.txt"
for s in skupatch.v1.SkuRegistry skupatch.v1.Segmenter grpc.health.v1.Health; do
  grep -qx "$s" "$tmp/list.txt" || fail "service $s not listed"
done
"$grpcurl" -plaintext "$addr" describe skupatch.v1.Segmenter | tee "$tmp/describe.txt"
grep -q "rpc Segment" "$tmp/describe.txt" || fail "describe lacks Segment"
"$grpcurl" -plaintext "$addr" describe skupatch.v1.SegmentRequest | grep -q "sku_ids" || fail "describe SegmentRequest"

# A synthetic scene and its SKU's patches, made by the binary itself.
"$bin" synth --out "$tmp/data" --scenes 1 --skus 2 --seed 7 --split test >/dev/null
sku=$(python3 -c "import json;print(json.load(open('$tmp/data/annotations.json'))['categories'][0]['name'])")
scene=$(python3 -c "import json;print(json.load(open('$tmp/data/annotations.json'))['images'][0]['file_name'])")
python3 - "$tmp/data" "$sku" "$scene" >"$tmp/register.json" <<'PY'
import base64, glob, json, sys
root, sku, scene = sys.argv[1:]
patches = [base64.b64encode(open(p, "rb").read()).decode() for p in sorted(glob.glob(f"{root}/patches/{sku}/*.png"))]
print(json.dumps({"sku_id": sku, "display_name": "smoke test SKU", "patches": patches}))
PY
"$grpcurl" -plaintext -d @ "$addr" skupatch.v1.SkuRegistry/RegisterSku <"$tmp/register.json" | tee "$tmp/sku.json"
grep -q "\"skuId\": \"$sku\"" "$tmp/sku.json" || fail "RegisterSku did not echo the SKU"
"$grpcurl" -plaintext -d '{"page_size": 10}' "$addr" skupatch.v1.SkuRegistry/ListSkus | grep -q "$sku" || fail "ListSkus"

python3 -c "import base64,json;print(json.dumps({'image':base64.b64encode(open('$tmp/data/images/$scene','rb').read()).decode(),'sku_ids':['$sku'],'score_threshold':0.05}))" >"$tmp/segment.json"
"$grpcurl" -plaintext -d @ "$addr" skupatch.v1.Segmenter/Segment <"$tmp/segment.json" >"$tmp/result.json" || fail "Segment"
python3 - "$tmp/result.json" <<'PY'
import json, sys
import numpy as np
from pycocotools import mask as mu
r = json.load(open(sys.argv[1]))
assert r["imageWidth"] > 0 and r["imageHeight"] > 0 and r["modelId"], r.keys()
n = 0
for inst in r.get("instances", []):
    m = inst["mask"]
    dec = mu.decode({"size": [m["height"], m["width"]], "counts": m["counts"].encode()})
    assert dec.shape == (r["imageHeight"], r["imageWidth"]), dec.shape
    assert int(dec.sum()) == int(m.get("area", 0)), (dec.sum(), m.get("area"))
    n += 1
print(f"Segment: {n} instances, model {r['modelId']}, timing {r.get('timing')}")
PY
# Bad input gets a clear status, not a crash.
out=$("$grpcurl" -plaintext -d '{"image": "aGVsbG8=", "sku_ids": ["'"$sku"'"]}' "$addr" skupatch.v1.Segmenter/Segment 2>&1 || true)
echo "$out" | grep -q "InvalidArgument" || fail "garbage image not INVALID_ARGUMENT: $out"
echo "smoke: 1 passed, 0 failed"
