#!/usr/bin/env bash
# PostgreSQL 15 for the multi-host test, with the official postgres image's interface
# (POSTGRES_USER, POSTGRES_DB, POSTGRES_PASSWORD_FILE), so compose.yaml's settings work with
# either image. Initialises the cluster on first start (password authentication over the
# network, as in production), then runs the server in the foreground as `postgres`.
set -euo pipefail
bin=/usr/lib/postgresql/15/bin
data=${PGDATA:-/var/lib/postgresql/data}
user=${POSTGRES_USER:-postgres}
db=${POSTGRES_DB:-$user}
as_pg() { setpriv --reuid=postgres --regid=postgres --init-groups -- "$@"; }

if [[ ! -s "$data/PG_VERSION" ]]; then
    password=$(cat "${POSTGRES_PASSWORD_FILE:?POSTGRES_PASSWORD_FILE must name the password file}")
    install -d -o postgres -g postgres -m 700 "$data"
    as_pg "$bin/initdb" -D "$data" -U postgres --auth-local=trust --auth-host=scram-sha-256 \
        -E UTF8 --no-sync >/dev/null
    echo "host all all 0.0.0.0/0 scram-sha-256" >>"$data/pg_hba.conf"
    # Only the local socket while the role and database are made.
    as_pg "$bin/pg_ctl" -D "$data" -w -o "-c listen_addresses= -k /tmp" start >/dev/null
    if [[ "$user" != postgres ]]; then
        as_pg "$bin/psql" -h /tmp -U postgres -v ON_ERROR_STOP=1 -q \
            -c "CREATE ROLE \"$user\" LOGIN PASSWORD '$password'"
    else
        as_pg "$bin/psql" -h /tmp -U postgres -v ON_ERROR_STOP=1 -q \
            -c "ALTER ROLE postgres PASSWORD '$password'"
    fi
    if [[ "$db" != postgres ]]; then
        as_pg "$bin/createdb" -h /tmp -U postgres -O "$user" "$db"
    fi
    as_pg "$bin/pg_ctl" -D "$data" -w -m fast stop >/dev/null
fi
exec setpriv --reuid=postgres --regid=postgres --init-groups -- "$bin/postgres" -D "$data" \
    -c listen_addresses='*' -c max_connections=200 -c unix_socket_directories=/tmp
