#!/usr/bin/env bash
# Overload, long form: the release server with a small queue, its unloaded capacity measured first,
# then closed-loop (64 clients, back to back, no backoff), the same 64 clients honouring the server's
# retry pushback (grpc-retry-pushback-ms, as gRPC's retry policy does) and open-loop (4x the measured
# capacity) load for SECONDS each, then a check that it serves normally right after.
# Prints refusal latency p50/p99, accepted throughput vs unloaded, accepted p99 vs queue x service
# time, the server's own admission counters and its peak RSS.
# The load generator (examples/loadgen.rs, one tokio thread) runs on the same machine and shares the
# server's cores.
# Usage: scripts/overload.sh [seconds=60] [max_queue=16] [max_batch_size=8]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
queue=${2:-16}
batch=${3:-8}
target=${CARGO_TARGET_DIR:-target}
nice -n 15 cargo build --release --bin skupatch --example loadgen
bin=$target/release/skupatch
gen=$target/release/examples/loadgen
tmp=$(mktemp -d)
port=$((20000 + RANDOM % 20000))
addr=127.0.0.1:$port
maddr=127.0.0.1:$((port + 1))
"$bin" serve --listen "$addr" --database "sqlite://$tmp/o.db?mode=rwc" --max-queue "$queue" \
  --max-batch-size "$batch" --metrics-listen "$maddr" >"$tmp/server.log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true; rm -rf "$tmp"' EXIT
for _ in $(seq 1 600); do
  "$gen" --addr "$addr" --register >/dev/null 2>&1 && break
  kill -0 $pid || { tail -20 "$tmp/server.log"; exit 1; }
  sleep 0.2
done
field() { sed -n "s/.*$1=\([^ ]*\).*/\1/p"; }
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; server and load generator share them"
echo "server: --max-queue $queue --max-batch-size $batch, $(grep -o 'decode_concurrency[^,]*' "$tmp/server.log" | head -1)"

# Unloaded capacity: enough closed-loop clients to fill batches, no refusals expected.
base=$("$gen" --addr "$addr" --mode closed --clients "$batch" --seconds 20)
echo "unloaded:    $base"
cap=$(echo "$base" | field accepted_per_s)
service_ms=$(python3 -c "print(1000.0 / $cap)")
bound_ms=$(python3 -c "print($queue * $service_ms)")

closed=$("$gen" --addr "$addr" --mode closed --clients 64 --seconds "$seconds")
echo "closed x64:  $closed"
pushback=$("$gen" --addr "$addr" --mode closed --clients 64 --pushback --seconds "$seconds")
echo "pushback x64: $pushback"
rate=$(python3 -c "print(round(4 * $cap, 1))")
open=$("$gen" --addr "$addr" --mode open --rate "$rate" --seconds "$seconds")
echo "open 4x:     $open"
after=$("$gen" --addr "$addr" --mode closed --clients 1 --seconds 5)
echo "right after: $after"
hwm_kb=$(awk '/VmHWM/ {print $2}' /proc/$pid/status)

for name in closed pushback open; do
  line=${!name}
  python3 - "$name" "$cap" "$bound_ms" "$service_ms" <<PY
import sys
name, cap, bound, service = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
kv = dict(f.split("=", 1) for f in """$line""".split() if "=" in f)
acc = float(kv["accepted_per_s"])
print(f"{name:8}: refusal p50 {kv['refusal_p50_ms']} ms / p99 {kv['refusal_p99_ms']} ms; "
      f"accepted {acc:.2f}/s = {100 * acc / cap:.0f}% of unloaded {cap:.2f}/s; "
      f"accepted p99 {kv['accepted_p99_ms']} ms vs queue x service time {bound:.0f} ms "
      f"({service:.0f} ms per call at capacity); refused {kv['refused']}, other {kv['other']}")
PY
done
echo "server counters:"
curl -s "http://$maddr/metrics" | grep -E '^skupatch_(refused_before_decode|calls_expired_before_decode|items_deadline_exceeded|items_cancelled|decodes)_total' || true
echo "peak RSS of the server: $((hwm_kb / 1024)) MB"
echo "$after" | grep -q 'other={}' && [ "$(echo "$after" | field refused)" = 0 ] \
  && echo "serves normally right after: yes" || { echo "serves normally right after: NO"; exit 1; }
