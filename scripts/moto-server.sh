#!/usr/bin/env bash
# Starts `moto_server` (an S3-compatible test server from PyPI moto[server], installed into
# .venv by scripts/setup-python.sh) on a free loopback port. It stops by itself after
# PUSHGEN_MOTO_LIFETIME_S (default 1800 s), or with `pushgen_moto_stop`.
#
#   source scripts/moto-server.sh    # exports PUSHGEN_TEST_S3_ENDPOINT, defines pushgen_moto_stop
_pushgen_moto_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PUSHGEN_MOTO_LOG="$(mktemp -t pushgen-moto.XXXXXX)"
timeout "${PUSHGEN_MOTO_LIFETIME_S:-1800}" "$_pushgen_moto_root/.venv/bin/moto_server" -H 127.0.0.1 -p 0 \
    >"$PUSHGEN_MOTO_LOG" 2>&1 &
PUSHGEN_MOTO_PID=$!

pushgen_moto_stop() {
    kill "$PUSHGEN_MOTO_PID" 2>/dev/null || true
    wait "$PUSHGEN_MOTO_PID" 2>/dev/null || true
    rm -f "$PUSHGEN_MOTO_LOG"
}

_pushgen_moto_endpoint=""
for _ in $(seq 300); do
    _pushgen_moto_endpoint="$(grep -o 'http://127\.0\.0\.1:[0-9]*' "$PUSHGEN_MOTO_LOG" | head -n1 || true)"
    [[ -n "$_pushgen_moto_endpoint" ]] && break
    if ! kill -0 "$PUSHGEN_MOTO_PID" 2>/dev/null; then
        echo "moto-server: moto_server exited:" >&2
        cat "$PUSHGEN_MOTO_LOG" >&2
        return 1 2>/dev/null || exit 1
    fi
    sleep 0.1
done
if [[ -z "$_pushgen_moto_endpoint" ]]; then
    echo "moto-server: moto_server did not listen within 30 s" >&2
    cat "$PUSHGEN_MOTO_LOG" >&2
    pushgen_moto_stop
    return 1 2>/dev/null || exit 1
fi
export PUSHGEN_TEST_S3_ENDPOINT="$_pushgen_moto_endpoint"
echo "moto-server: moto_server at $PUSHGEN_TEST_S3_ENDPOINT" >&2
