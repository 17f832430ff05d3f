#!/usr/bin/env bash
# The artifacts crate's S3 path against a real S3-compatible server on loopback.
#
# Sets up `.venv` (scripts/setup-python.sh: numpy, safetensors, moto[server]), starts
# `moto_server` on a free loopback port (it stops by itself after PUSHGEN_MOTO_LIFETIME_S,
# default 300 s, and is stopped when this script exits), exports PUSHGEN_TEST_S3_ENDPOINT and
# runs the S3 and Python shard tests with PUSHGEN_REQUIRE_S3=1 PUSHGEN_REQUIRE_PYTHON=1, so a
# missing server or Python is a failure here, not a skip. Extra arguments go to `cargo test`.
#
# Usage: scripts/moto-test.sh [cargo test args...]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
scripts/setup-python.sh

log="$(mktemp -t pushgen-moto.XXXXXX)"
timeout "${PUSHGEN_MOTO_LIFETIME_S:-300}" .venv/bin/moto_server -H 127.0.0.1 -p 0 >"$log" 2>&1 &
moto_pid=$!
cleanup() {
    kill "$moto_pid" 2>/dev/null || true
    wait "$moto_pid" 2>/dev/null || true
    rm -f "$log"
}
trap cleanup EXIT

endpoint=""
for _ in $(seq 300); do
    endpoint="$(grep -o 'http://127\.0\.0\.1:[0-9]*' "$log" | head -n1 || true)"
    [[ -n "$endpoint" ]] && break
    kill -0 "$moto_pid" 2>/dev/null || { echo "moto-test: moto_server exited:" >&2; cat "$log" >&2; exit 1; }
    sleep 0.1
done
[[ -n "$endpoint" ]] || { echo "moto-test: moto_server did not listen within 30 s" >&2; cat "$log" >&2; exit 1; }
echo "moto-test: moto_server at $endpoint" >&2

export PUSHGEN_TEST_S3_ENDPOINT="$endpoint" PUSHGEN_REQUIRE_S3=1 PUSHGEN_REQUIRE_PYTHON=1
cargo test -p pushgen-artifacts --test s3 --test python_shard "$@" -- --nocapture
