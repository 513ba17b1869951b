#!/usr/bin/env bash
# Backup and restore figures (docs/RELIABILITY.md): fills a SQLite registry with SKUS synthetic SKUs
# of PATCHES PNG patches each (examples/registry_fill.rs), then times the real commands: export,
# verify, import into a new SQLite file, online backup; with SKUPATCH_TEST_POSTGRES_URL set (a
# superuser URL, e.g. from scripts/pg_tmp.sh) also import into and export from a new PostgreSQL
# database. Prints wall time and peak RSS (/usr/bin/time) of each command and the file sizes.
# Usage: scripts/backup_figures.sh [skus=1000] [patches=5]
set -euo pipefail
cd "$(dirname "$0")/.."
skus=${1:-1000}
patches=${2:-5}
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; debug profile (dependencies at opt-level 3)"
nice -n 15 cargo build -q --bin skupatch --example registry_fill
bin=$PWD/target/debug/skupatch
dir=$(mktemp -d)
pg_db=""
cleanup() {
  rm -rf "$dir"
  if [ -n "$pg_db" ]; then "$psql" "$SKUPATCH_TEST_POSTGRES_URL" -qc "DROP DATABASE $pg_db" || true; fi
}
trap cleanup EXIT
size() { printf '%.1f MB' "$(echo "$(stat -c %s "$1") / 1000000" | bc -l)"; }
run() {
  echo "\$ skupatch registry $*"
  /usr/bin/time -f "  -> %e s wall, %U s user + %S s sys CPU, peak RSS %M KB" \
    nice -n 15 "$bin" registry "$@" | sed 's/^/  /'
}

nice -n 15 target/debug/examples/registry_fill --database "sqlite://$dir/source.db?mode=rwc" \
  --skus "$skus" --patches "$patches"
echo "source registry: $(size "$dir/source.db")"
run export --database "sqlite://$dir/source.db" "$dir/registry.skureg"
run verify "$dir/registry.skureg"
run import --database "sqlite://$dir/restored.db?mode=rwc" "$dir/registry.skureg"
echo "restored registry: $(size "$dir/restored.db")"
run backup --database "sqlite://$dir/source.db" "$dir/backup.db"

if [ -n "${SKUPATCH_TEST_POSTGRES_URL:-}" ]; then
  psql=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n1)/psql
  pg_db=backup_figures_$$
  "$psql" "$SKUPATCH_TEST_POSTGRES_URL" -qc "CREATE DATABASE $pg_db"
  pg_url=$(echo "$SKUPATCH_TEST_POSTGRES_URL" | sed -E "s#^(postgres(ql)?://[^/]+)/[^?]*#\1/$pg_db#")
  run import --database "$pg_url" "$dir/registry.skureg"
  run export --database "$pg_url" "$dir/from_pg.skureg"
fi
