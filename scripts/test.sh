#!/usr/bin/env bash
# The project's test command (README, `.ci/run`). Installs what the tests need when it is
# missing (the project-local .venv with numpy, safetensors, moto[server] and torch==2.15.0 for
# tch), starts a throwaway PostgreSQL 15 and an S3 test server (moto) on loopback, then runs
# formatting, lints, the build of every binary and every test, bounded fuzzing, with the PostgreSQL, S3 and
# Python tests required (a missing server is a failure, not a skip). Exits non-zero on any
# failure; the servers stop when it exits.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== setup: .venv (numpy, safetensors, moto, torch)"
scripts/setup-python.sh
scripts/setup-torch.sh

echo "== PostgreSQL 15 and moto (S3) on loopback"
# shellcheck source=scripts/postgres-test.sh
source scripts/postgres-test.sh
# moto stops by itself after PUSHGEN_MOTO_LIFETIME_S; from a fresh clone on a loaded 2-core
# machine the S3 tests can start 35 minutes in, so give it CI's whole 90-minute bound.
export PUSHGEN_MOTO_LIFETIME_S="${PUSHGEN_MOTO_LIFETIME_S:-5400}"
# shellcheck source=scripts/moto-server.sh
source scripts/moto-server.sh
trap 'pushgen_moto_stop; pushgen_postgres_stop' EXIT
export PUSHGEN_REQUIRE_POSTGRES=1 PUSHGEN_REQUIRE_S3=1 PUSHGEN_REQUIRE_PYTHON=1 PUSHGEN_REQUIRE_TMPFS=1

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy"
cargo clippy --workspace --all-targets --locked -- -D warnings
# Builds every binary too (each crate with one has integration tests), before any test runs:
# the whole-system tests in tests/ start them.
echo "== cargo test"
cargo test --workspace --locked
# Bounded fuzzing of the readers of untrusted input (about 2 minutes; BENCHMARKS.md has the
# 1,000,000-execution runs).
echo "== fuzz"
scripts/fuzz.sh --seconds-per-target 15
echo "== deploy: k8s manifests validated, multi-host test (docker compose)" && bash deploy/ci.sh
echo "== all tests passed"
