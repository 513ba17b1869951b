#!/usr/bin/env bash
# A throwaway PostgreSQL for tests, from Debian's packages: a temporary data directory, trust auth,
# listening on 127.0.0.1 only. Debian's initdb/pg_ctl refuse to run as root, so as root they run as
# the `postgres` user the package creates.
#
#   pg_tmp.sh init DIR        initdb + start on a free port >= 55432; prints the superuser URL
#   pg_tmp.sh stop|start DIR  stop (fast: connections are cut) or start it again on the same port
#   pg_tmp.sh destroy DIR     stop and delete DIR
set -euo pipefail
cmd=${1:?usage: pg_tmp.sh init|start|stop|destroy DIR}
dir=${2:?usage: pg_tmp.sh init|start|stop|destroy DIR}
bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n1)
[ -x "$bin/pg_ctl" ] || { echo "pg_tmp.sh: no PostgreSQL under /usr/lib/postgresql (apt-get install postgresql)" >&2; exit 1; }
as_pg() { if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi; }
port_free() { ! (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }
pg_start() {
  as_pg "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 \
    -o "-c listen_addresses=127.0.0.1 -p $(cat "$dir/port") -k $dir -c max_connections=200 -c fsync=off" \
    start >/dev/null
}
case $cmd in
  init)
    mkdir -p "$dir"
    port=55432
    while ! port_free "$port"; do port=$((port + 1)); done
    echo "$port" >"$dir/port"
    [ "$(id -u)" = 0 ] && chown -R postgres "$dir"
    as_pg "$bin/initdb" -D "$dir/data" -U postgres --auth=trust -E UTF8 --no-sync >"$dir/initdb.log" 2>&1 \
      || { cat "$dir/initdb.log" >&2; exit 1; }
    pg_start
    echo "postgres://postgres@127.0.0.1:$port/postgres"
    ;;
  start) pg_start ;;
  stop) as_pg "$bin/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null ;;
  destroy)
    as_pg "$bin/pg_ctl" -D "$dir/data" -m immediate -w stop >/dev/null 2>&1 || true
    rm -rf "$dir"
    ;;
  *) echo "pg_tmp.sh: unknown command $cmd" >&2; exit 2 ;;
esac
