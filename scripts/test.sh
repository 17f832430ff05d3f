#!/usr/bin/env bash
# The project's test command (README, `.ci/run`): formatting, lints, then every test.
# Installs nothing yet: the pushing world needs only cargo. Exits non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy"
cargo clippy --workspace --all-targets --locked -- -D warnings
echo "== cargo test"
cargo test --workspace --locked
echo "== all tests passed"
