#!/usr/bin/env bash
# Idempotent set-up of the project-local Python that the artifacts tests use.
#
# Creates the virtual environment `.venv` (ignored by git) with `python3 -m venv` when it is
# missing, and pip-installs numpy, safetensors, moto[server], grpcio and grpcio-tools (the policy
# server's Python client) into it when any is missing.
# Another script (scripts/setup-torch.sh) adds torch to the same `.venv`; this one never
# installs torch. Prints what it did on stderr; exits non-zero when the set-up failed.
#
# Usage: scripts/setup-python.sh
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
py="$venv/bin/python"

if [[ ! -x "$py" ]]; then
    echo "setup-python: creating $venv" >&2
    python3 -m venv "$venv"
fi

# Succeeds when numpy, safetensors, moto (with its server) and grpc (with its tools) are
# importable.
have() {
    "$py" - <<'PY' 2>/dev/null
import importlib
for m in ("numpy", "safetensors.numpy", "moto", "moto.server", "flask", "grpc", "grpc_tools.protoc"):
    importlib.import_module(m)
PY
}

if ! have; then
    echo "setup-python: installing numpy safetensors moto[server] grpcio grpcio-tools into $venv" >&2
    "$py" -m pip install --quiet --disable-pip-version-check --no-cache-dir numpy safetensors "moto[server]" grpcio grpcio-tools
    have || { echo "setup-python: packages still not importable after pip install" >&2; exit 1; }
fi
echo "setup-python: $py has numpy, safetensors, moto[server], grpcio and grpcio-tools" >&2
