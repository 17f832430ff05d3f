#!/usr/bin/env bash
# Starts a throwaway PostgreSQL 15 cluster on a loopback port in a temporary directory and
# exports PUSHGEN_TEST_POSTGRES_URL for the job-store conformance tests and the coordinator
# bench. initdb and pg_ctl refuse to run as root, so they run as the `postgres` user.
#
#   source scripts/postgres-test.sh      # starts it, sets PUSHGEN_TEST_POSTGRES_URL and a trap
#   pushgen_postgres_stop                # stops it and removes the directory (the trap does too)
#
# Run directly (`scripts/postgres-test.sh`), it starts the cluster, prints the URL and leaves
# it running; stop it with `pg_ctl -D DIR stop` as printed.
set -euo pipefail

PUSHGEN_PG_BIN=${PUSHGEN_PG_BIN:-/usr/lib/postgresql/15/bin}
if [[ ! -x "$PUSHGEN_PG_BIN/initdb" ]]; then
    echo "postgres-test.sh: no PostgreSQL 15 at $PUSHGEN_PG_BIN (install postgresql-15, or set PUSHGEN_PG_BIN)" >&2
    return 1 2>/dev/null || exit 1
fi

_pushgen_as_pg() {
    if [[ $(id -u) -eq 0 ]]; then
        runuser -u postgres -- "$@"
    else
        "$@"
    fi
}

PUSHGEN_PG_DIR=$(mktemp -d /tmp/pushgen-pg.XXXXXX)
chmod 755 "$PUSHGEN_PG_DIR"
if [[ $(id -u) -eq 0 ]]; then
    chown postgres: "$PUSHGEN_PG_DIR"
fi
# A free loopback port: ask the kernel for one.
PUSHGEN_PG_PORT=${PUSHGEN_PG_PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')}

_pushgen_as_pg "$PUSHGEN_PG_BIN/initdb" -D "$PUSHGEN_PG_DIR/data" -U postgres -A trust \
    --no-sync -E UTF8 >"$PUSHGEN_PG_DIR/initdb.log" 2>&1 || {
    cat "$PUSHGEN_PG_DIR/initdb.log" >&2
    return 1 2>/dev/null || exit 1
}
_pushgen_as_pg "$PUSHGEN_PG_BIN/pg_ctl" -D "$PUSHGEN_PG_DIR/data" -l "$PUSHGEN_PG_DIR/server.log" -w -t 60 \
    -o "-c listen_addresses=127.0.0.1 -p $PUSHGEN_PG_PORT -k $PUSHGEN_PG_DIR -c max_connections=200 -c shared_buffers=128MB" \
    start >/dev/null || {
    cat "$PUSHGEN_PG_DIR/server.log" >&2
    return 1 2>/dev/null || exit 1
}
_pushgen_as_pg "$PUSHGEN_PG_BIN/createdb" -h 127.0.0.1 -p "$PUSHGEN_PG_PORT" -U postgres pushgen_test

export PUSHGEN_TEST_POSTGRES_URL="postgres://postgres@127.0.0.1:$PUSHGEN_PG_PORT/pushgen_test"
export PUSHGEN_PG_DIR PUSHGEN_PG_PORT PUSHGEN_PG_BIN

pushgen_postgres_stop() {
    if [[ -n "${PUSHGEN_PG_DIR:-}" && -d "$PUSHGEN_PG_DIR/data" ]]; then
        _pushgen_as_pg "$PUSHGEN_PG_BIN/pg_ctl" -D "$PUSHGEN_PG_DIR/data" -m fast -w stop >/dev/null 2>&1 || true
        rm -rf "$PUSHGEN_PG_DIR"
    fi
}

echo "PostgreSQL 15 on 127.0.0.1:$PUSHGEN_PG_PORT (data in $PUSHGEN_PG_DIR)"
echo "PUSHGEN_TEST_POSTGRES_URL=$PUSHGEN_TEST_POSTGRES_URL"
if [[ "${BASH_SOURCE[0]}" != "$0" ]]; then
    # Sourced: stop the cluster when the calling shell exits.
    trap pushgen_postgres_stop EXIT
else
    echo "stop it with: runuser -u postgres -- $PUSHGEN_PG_BIN/pg_ctl -D $PUSHGEN_PG_DIR/data stop"
fi
