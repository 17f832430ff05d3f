#!/usr/bin/env bash
# Idempotent set-up of the PyTorch that the `pushgen-trainer` crate (tch 0.27) links against.
#
# - Creates the project-local virtual environment `.venv` (ignored by git) if it is missing.
# - Installs PyPI `torch==2.15.0` (the exact version tch 0.27 expects), numpy and safetensors
#   into it when they are missing or torch has another version (~75 s, ~5.3 GB the first time).
# - Points the stable link `.venv/libtorch` at the venv's `site-packages/torch`, which is where
#   `.cargo/config.toml` tells torch-sys to find libtorch (`LIBTORCH`, a path relative to the
#   workspace), so `cargo build` / `cargo test` need no environment variables at all.
#   `trainer/build.rs` bakes an rpath to `torch/lib` into the trainer's binaries and tests, so
#   they run without LD_LIBRARY_PATH.
#
# Usage: scripts/setup-torch.sh           install if needed (prints the libtorch path)
#        source scripts/setup-torch.sh    the same, and also exports LIBTORCH_USE_PYTORCH=1
#                                         and puts the venv first on PATH in this shell
#                                         (not needed by cargo; handy for running Python)
# Environment: PUSHGEN_TORCH_VERSION overrides the version (only for trying a new tch).

_pushgen_setup_torch() {
    local version="${PUSHGEN_TORCH_VERSION:-2.15.0}"
    local root venv py
    root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)" || return 1
    venv="$root/.venv"
    py="$venv/bin/python"

    if [[ ! -x "$py" ]]; then
        echo "setup-torch: creating $venv" >&2
        python3 -m venv "$venv" || return 1
    fi

    if ! "$py" - "$version" 2>/dev/null <<'PY'
import sys, importlib.metadata as md
try:
    ok = md.version("torch").split("+")[0] == sys.argv[1]
    md.version("numpy"); md.version("safetensors")
except md.PackageNotFoundError:
    ok = False
sys.exit(0 if ok else 1)
PY
    then
        echo "setup-torch: installing torch==$version numpy safetensors into $venv" >&2
        "$py" -m pip install --disable-pip-version-check --quiet --upgrade pip || return 1
        "$py" -m pip install --disable-pip-version-check "torch==$version" numpy safetensors \
            || return 1
    fi

    local torch_dir
    torch_dir="$("$py" -c 'import os, torch; print(os.path.dirname(torch.__file__))')" || return 1
    # A relative link, so the venv can be moved together with the checkout.
    local rel="${torch_dir#"$venv"/}"
    if [[ "$(readlink "$venv/libtorch" 2>/dev/null)" != "$rel" ]]; then
        ln -sfn "$rel" "$venv/libtorch" || return 1
    fi
    echo "setup-torch: torch $("$py" -c 'import torch; print(torch.__version__)') at $torch_dir" >&2

    export LIBTORCH_USE_PYTORCH=1
    export VIRTUAL_ENV="$venv"
    case ":$PATH:" in
        *":$venv/bin:"*) ;;
        *) export PATH="$venv/bin:$PATH" ;;
    esac
}

if [[ "${BASH_SOURCE[0]}" == "$0" ]]; then
    set -euo pipefail
    _pushgen_setup_torch
else
    _pushgen_setup_torch
fi
