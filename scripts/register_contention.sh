#!/usr/bin/env bash
# Segment latency for one client while another registers SKUs back to back (RegisterSku, 5 patches
# each), against the release server; each round measures Segment alone first, then with the
# registrations. Servers given as arguments take turns round by round (A/B of two builds on the same
# machine in the same hour); the figure per server is the median over its rounds.
# The load generator (examples/loadgen.rs, one tokio thread per process) shares the server's cores.
# Usage: scripts/register_contention.sh [seconds=20] [rounds=3] [server binary ...]
#   (default server: $CARGO_TARGET_DIR/release/skupatch, built here)
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-20}
rounds=${2:-3}
shift $(($# < 2 ? $# : 2))
target=${CARGO_TARGET_DIR:-target}
nice -n 15 cargo build --release --bin skupatch --example loadgen
bins=("$@")
[ ${#bins[@]} -gt 0 ] || bins=("$target/release/skupatch")
gen=$target/release/examples/loadgen
tmp=$(mktemp -d)
pid=
trap '[ -n "$pid" ] && kill $pid 2>/dev/null; wait 2>/dev/null; rm -rf "$tmp"' EXIT
field() { sed -n "s/.*$1=\([^ ]*\).*/\1/p"; }
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; servers and load generators share them"
echo "round | server | Segment alone p50 / p99 ms | Segment while registering p50 / p99 ms | RegisterSku/s"
for round in $(seq 1 "$rounds"); do
  for i in "${!bins[@]}"; do
    bin=${bins[$i]}
    port=$((20000 + RANDOM % 20000))
    addr=127.0.0.1:$port
    "$bin" serve --listen "$addr" --database "sqlite://$tmp/r$round-$i.db?mode=rwc" >"$tmp/server.log" 2>&1 &
    pid=$!
    for _ in $(seq 1 600); do
      "$gen" --addr "$addr" --register >/dev/null 2>&1 && break
      kill -0 $pid || { tail -20 "$tmp/server.log"; exit 1; }
      sleep 0.2
    done
    alone=$("$gen" --addr "$addr" --mode closed --clients 1 --seconds "$seconds")
    "$gen" --addr "$addr" --mode register --clients 1 --seconds "$seconds" >"$tmp/register.txt" &
    reg=$!
    loaded=$("$gen" --addr "$addr" --mode closed --clients 1 --seconds "$seconds")
    wait $reg
    kill $pid; wait $pid 2>/dev/null || true
    pid=
    echo "$round $i $(echo "$alone" | field accepted_p50_ms) $(echo "$alone" | field accepted_p99_ms)" \
      "$(echo "$loaded" | field accepted_p50_ms) $(echo "$loaded" | field accepted_p99_ms)" \
      "$(field accepted_per_s <"$tmp/register.txt")" | tee -a "$tmp/rows"
  done
done
echo "medians over $rounds rounds of ${seconds} s:"
python3 - "$tmp/rows" "${bins[@]}" <<'PY'
import statistics, sys
rows = [l.split() for l in open(sys.argv[1])]
for i, name in enumerate(sys.argv[2:]):
    mine = [[float(v) for v in r[2:]] for r in rows if r[1] == str(i)]
    m = [statistics.median(col) for col in zip(*mine)]
    print(f"{name}: Segment alone p50 {m[0]:.1f} / p99 {m[1]:.1f} ms; while registering "
          f"p50 {m[2]:.1f} / p99 {m[3]:.1f} ms; RegisterSku {m[4]:.2f}/s")
PY
