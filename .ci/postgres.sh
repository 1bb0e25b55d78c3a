#!/usr/bin/env bash
# Start a throw-away PostgreSQL on loopback for the fleet tests; print its URL on stdout.
# PostgreSQL refuses to run as root, so the cluster belongs to the postgres user.
# `postgres.sh stop` stops the one this script started last, and does nothing when none was
# (or when starting failed before the cluster existed), so a trap may call it at any time.
set -euo pipefail
STATE=/tmp/raccon-pg.last
if [ "${1:-}" = "stop" ]; then
    [ -f "$STATE" ] || exit 0
    read -r BIN DATA < "$STATE" || true
    rm -f "$STATE"
    if [ -n "${BIN:-}" ] && [ -n "${DATA:-}" ]; then
        [ -d "$DATA/db" ] && su postgres -s /bin/sh -c "'$BIN/pg_ctl' -D '$DATA/db' -m fast stop" \
            >/dev/null 2>&1 || true
        rm -rf "$DATA"
    fi
    exit 0
fi
rm -f "$STATE"  # not a previous run's cluster
PORT="${RACCON_PG_PORT:-$(python -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")}"
if ! command -v pg_ctl >/dev/null 2>&1 && [ ! -x /usr/lib/postgresql/15/bin/pg_ctl ]; then
    (apt-get update -qq && apt-get install -y -qq postgresql >/dev/null) 1>&2
fi
BIN="$(dirname "$(readlink -f "$(command -v pg_ctl || ls /usr/lib/postgresql/*/bin/pg_ctl | head -1)")")"
id postgres >/dev/null 2>&1 || useradd --system --home /var/lib/postgresql postgres
DATA="$(mktemp -d /tmp/raccon-pg.XXXXXX)"
echo "$BIN $DATA" > "$STATE"  # before anything can fail: `stop` finds what to clean up
chown postgres "$DATA"
su postgres -s /bin/sh -c "'$BIN/initdb' -D '$DATA/db' -A trust -U postgres >'$DATA/initdb.log' 2>&1"
su postgres -s /bin/sh -c "'$BIN/pg_ctl' -D '$DATA/db' -l '$DATA/server.log' -w -t 60 \
    -o \"-c listen_addresses=127.0.0.1 -p $PORT -k '$DATA' -c fsync=on\" start" 1>&2
su postgres -s /bin/sh -c "'$BIN/createdb' -h 127.0.0.1 -p $PORT -U postgres raccon_test"
echo "postgresql://postgres@127.0.0.1:$PORT/raccon_test"
