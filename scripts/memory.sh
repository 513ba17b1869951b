#!/usr/bin/env bash
# Memory under hostile sizes, long form: the release server's peak RSS while C clients send
# (a) Segment calls with a scene at the 40 MP pixel limit asking 16 SKUs, and (b) RegisterSku calls
# with 32 photos at the 16 MP patch limit; for each --decode-concurrency D and client count C given.
# Peak RSS should follow D (and --max-queue), not C. The load generator shares the server's cores.
# Usage: scripts/memory.sh [seconds=20] [decode_concurrency list="1 2"] [clients list="4 16"]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-20}
decodes=${2:-1 2}
clientss=${3:-4 16}
target=${CARGO_TARGET_DIR:-target}
nice -n 15 cargo build --release --bin skupatch --example loadgen
bin=$target/release/skupatch
gen=$target/release/examples/loadgen
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; server and load generator share them"
for d in $decodes; do
  tmp=$(mktemp -d)
  addr=127.0.0.1:$((20000 + RANDOM % 20000))
  "$bin" serve --listen "$addr" --database "sqlite://$tmp/m.db?mode=rwc" --decode-concurrency "$d" \
    >"$tmp/server.log" 2>&1 &
  pid=$!
  for _ in $(seq 1 600); do
    "$gen" --addr "$addr" --register --skus 16 >/dev/null 2>&1 && break
    sleep 0.2
  done
  idle_kb=$(awk '/VmRSS/ {print $2}' /proc/$pid/status)
  for c in $clientss; do
    echo 5 >/proc/$pid/clear_refs # resets the peak (VmHWM) to the current RSS
    out=$("$gen" --addr "$addr" --mode closed --clients "$c" --seconds "$seconds" --skus 16 --image-megapixels 40)
    seg_kb=$(awk '/VmHWM/ {print $2}' /proc/$pid/status)
    echo 5 >/proc/$pid/clear_refs
    reg=$("$gen" --addr "$addr" --mode register --clients "$c" --seconds "$seconds" --patches 32 --patch-megapixels 16)
    reg_kb=$(awk '/VmHWM/ {print $2}' /proc/$pid/status)
    echo "decode-concurrency $d, $c clients: idle $((idle_kb / 1024)) MB; 40 MP x 16 SKUs Segment peak $((seg_kb / 1024)) MB ($(echo "$out" | grep -o 'accepted=[0-9]*') $(echo "$out" | grep -o 'refused=[0-9]*') $(echo "$out" | grep -o 'other=.*')); 32 x 16 MP RegisterSku peak $((reg_kb / 1024)) MB ($(echo "$reg" | grep -o 'accepted=[0-9]*') $(echo "$reg" | grep -o 'other=.*'))"
  done
  kill $pid; wait $pid 2>/dev/null || true
  rm -rf "$tmp"
done
