#!/usr/bin/env bash
# The shared dev set's protocol over gRPC for one checkpoint: starts `skupatch serve` on a fresh SQLite
# file and a loopback port, runs ../shared/devset/client.py (registers every SKU, asks each image's
# query_skus, scores with evaluate.py) and stops the server.
#
#   scripts/devset_eval.sh MODEL_DIR OUT.json [DATA_DIR] [extra serve flags...]
#
# DATA_DIR defaults to ../shared/devset/skupatch_dev_v1; the printed table row is the figure to report.
# Needs: pip install grpcio grpcio-tools pycocotools numpy; a release build (target/release/skupatch).
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:?model dir}; out=${2:?results json}; data=${3:-../shared/devset/skupatch_dev_v1}
shift $(( $# < 3 ? $# : 3 ))
bin=${SKUPATCH_BIN:-${CARGO_TARGET_DIR:-target}/release/skupatch}
tmp=$(mktemp -d)
port=$((20000 + RANDOM % 20000))
"$bin" serve --listen "127.0.0.1:$port" --database "sqlite://$tmp/dev.db?mode=rwc" --model "$model" \
  "$@" >"$tmp/server.log" 2>&1 &
pid=$!
cleanup() { kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; rm -rf "$tmp"; }
trap cleanup EXIT
python3 - "$port" "$pid" <<'PY'
import sys, time, grpc, os
port, pid = sys.argv[1], int(sys.argv[2])
for _ in range(600):
    try:
        os.kill(pid, 0)
    except OSError:
        sys.exit("server exited before it was ready")
    try:
        ch = grpc.insecure_channel(f"127.0.0.1:{port}")
        grpc.channel_ready_future(ch).result(timeout=0.5)
        break
    except Exception:
        time.sleep(0.5)
PY
python3 ../shared/devset/client.py --data "$data" --addr "127.0.0.1:$port" --proto-root . \
  --out "$out" --concurrency 4 --eval
