#!/usr/bin/env bash
# Fuzzing, long form: the property tests of tests/reliability/fuzz.rs (image decoding, RLE against a
# naive reference, validation, protobuf and the gRPC boundary) with a large PROPTEST_CASES, repeated
# with fresh random seeds (proptest's own, and FUZZ_SEED for the gRPC boundary's messages) until
# DURATION (default 1h) is spent. A round that panics, fails or runs past
# 30 minutes (a hang) stops the run.
# Usage: scripts/fuzz.sh [duration=1h] [cases per property per round=20000]
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-1h}
cases=${2:-20000}
secs=$(python3 -c "import re,sys; m=re.fullmatch(r'(\d+)([smh]?)', sys.argv[1]); print(int(m[1]) * {'': 1, 's': 1, 'm': 60, 'h': 3600}[m[2]])" "$duration")
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; $duration, PROPTEST_CASES=$cases"
nice -n 15 cargo test --test reliability --no-run
start=$(date +%s)
rounds=0
while [ $(( $(date +%s) - start )) -lt "$secs" ]; do
  log=$(mktemp)
  if ! FUZZ_SEED=$(( (RANDOM << 15) | RANDOM )) PROPTEST_CASES=$cases timeout 30m nice -n 15 cargo test -q --test reliability fuzz:: -- --nocapture >"$log" 2>&1; then
    tail -n 60 "$log"
    echo "FUZZ FAILED in round $((rounds + 1)) (exit above; timeout = hang)"
    exit 1
  fi
  rounds=$((rounds + 1))
  grep -E 'test result|grpc boundary' "$log" | sed "s/^/round $rounds: /"
  rm -f "$log"
done
echo "fuzz: $rounds rounds x $cases cases per property in $(( $(date +%s) - start )) s, 0 panics, 0 hangs"
