#!/usr/bin/env bash
# Crash consistency, long form: KILLS (default 50) kill -9s of the real server during concurrent
# RegisterSku / AddPatches / DeleteSku from 3 clients on SQLite, each followed by a restart and a check
# of every SKU against the acknowledged writes, integrity_check, and Segment for every SKU at the end.
# Prints kills, writes acknowledged, writes lost (must be 0). CRASH_SEED=N replays a run.
# Usage: scripts/crash.sh [kills=50]
set -euo pipefail
cd "$(dirname "$0")/.."
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores"
CRASH_KILLS=${1:-50} nice -n 15 cargo test --test reliability crash:: -- --nocapture --test-threads 1
