#!/usr/bin/env bash
# The artifacts crate's S3 path against a real S3-compatible server on loopback, and the
# Python shard reader: sets up .venv, starts moto_server (scripts/moto-server.sh) and runs the
# S3 and Python tests with PUSHGEN_REQUIRE_S3=1 PUSHGEN_REQUIRE_PYTHON=1, so a missing server
# or Python is a failure, not a skip. Extra arguments go to `cargo test`.
#
# Usage: scripts/moto-test.sh [cargo test args...]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
scripts/setup-python.sh
# shellcheck source=scripts/moto-server.sh
source scripts/moto-server.sh
trap pushgen_moto_stop EXIT
export PUSHGEN_REQUIRE_S3=1 PUSHGEN_REQUIRE_PYTHON=1
cargo test -p pushgen-artifacts --test s3 --test python_shard "$@" -- --nocapture
