#!/usr/bin/env bash
# deploy/'s part of the project's test command (scripts/test.sh runs it after the cargo
# tests): the Kubernetes manifests validated offline, then the multi-host test, both on the
# binaries the tests just built (target/debug; PUSHGEN_DEPLOY_BIN_DIR for others). Needs
# kubectl, docker with compose, and network access to deb.debian.org and PyPI the first time.
set -euo pipefail
cd "$(dirname "$0")/.."
bin_dir=${PUSHGEN_DEPLOY_BIN_DIR:-target/debug}
bash deploy/k8s/validate.sh --bin-dir "$bin_dir"
bash deploy/multihost/run.sh --bin-dir "$bin_dir"
