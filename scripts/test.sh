#!/usr/bin/env bash
# The project's test command (README, `.ci/run`): formatting, lints, then every test.
# Installs PyTorch for the trainer into .venv when it is missing (scripts/setup-torch.sh);
# everything else needs only cargo. Exits non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== setup-torch (libtorch for pushgen-trainer)"
bash scripts/setup-torch.sh

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy"
cargo clippy --workspace --all-targets --locked -- -D warnings
echo "== cargo test"
cargo test --workspace --locked
echo "== all tests passed"
