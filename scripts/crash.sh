#!/usr/bin/env bash
# Crash consistency, long form: KILLS (default 50) kill -9s of the real server during concurrent
# RegisterSku / AddPatches / DeleteSku from 3 clients, each followed by a restart and a check of every
# SKU against the acknowledged writes (SQLite: and integrity_check), and Segment for every SKU at the
# end. Prints kills, writes acknowledged, writes lost (must be 0). CRASH_SEED=N replays a run.
# BACKEND postgres runs it on SKUPATCH_TEST_POSTGRES_URL's server, or on a throwaway one from
# scripts/pg_tmp.sh when that is not set.
# Usage: scripts/crash.sh [kills=50] [backend=sqlite|postgres]
set -euo pipefail
cd "$(dirname "$0")/.."
backend=${2:-sqlite}
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; registry: $backend"
if [ "$backend" = postgres ] && [ -z "${SKUPATCH_TEST_POSTGRES_URL:-}" ]; then
  pg_dir=$(mktemp -d)
  trap 'scripts/pg_tmp.sh destroy "$pg_dir"' EXIT
  SKUPATCH_TEST_POSTGRES_URL=$(scripts/pg_tmp.sh init "$pg_dir")
  export SKUPATCH_TEST_POSTGRES_URL
fi
CRASH_DATABASE=$backend CRASH_KILLS=${1:-50} nice -n 15 cargo test --test reliability crash:: -- --nocapture --test-threads 1
