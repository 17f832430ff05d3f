#!/usr/bin/env bash
# Idempotent set-up of the PyTorch that the `pushgen-trainer` crate (tch 0.27) links against.
#
# - Creates the project-local virtual environment `.venv` (ignored by git) if it is missing.
# - Installs PyPI `torch==2.15.0` (the exact version tch 0.27 expects), numpy and safetensors
#   into it when they are missing or torch has another version: the pinned wheels of
#   `scripts/torch-requirements.txt`, one at a time, without pip's cache (~4.6 GB; it first
#   checks that 6 GB are free and says so if not).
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

# Refuses, with the numbers, when the disk holding the venv has too little room for torch:
# about 6 GB in all, less what an interrupted earlier install already put there.
_pushgen_check_disk() {
    local need_mb=6000 have_mb used_mb dir="$1"
    used_mb="$(du -sm "$dir" 2>/dev/null | cut -f1)"
    need_mb=$((need_mb - ${used_mb:-0}))
    ((need_mb < 1000)) && need_mb=1000
    have_mb="$(df --output=avail -BM "$dir" 2>/dev/null | tail -1 | tr -dc 0-9)"
    if [[ -n "$have_mb" && "$have_mb" -lt "$need_mb" ]]; then
        echo "setup-torch: torch needs about ${need_mb} MB free under $dir; only ${have_mb} MB" \
            "are. Free some space (or put the checkout on a larger disk) and rerun." >&2
        return 1
    fi
}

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
        _pushgen_check_disk "$venv" || return 1
        "$py" -m pip install --disable-pip-version-check --quiet --no-cache-dir --upgrade pip \
            || return 1
        "$py" -m pip install --disable-pip-version-check --quiet --no-cache-dir numpy safetensors \
            || return 1
        if [[ "$version" == "2.15.0" && "$(uname -sm)" == "Linux x86_64" ]]; then
            # One pinned wheel at a time (see the requirements file for why), and no cache:
            # pip's cache would keep another 3 GB of wheels after the install.
            local req
            while read -r req; do
                req="${req%$'\r'}"
                [[ -z "$req" || "$req" == \#* ]] && continue
                echo "setup-torch: $req" >&2
                "$py" -m pip install --disable-pip-version-check --quiet --no-cache-dir \
                    --no-deps "$req" || return 1
            done < "$root/scripts/torch-requirements.txt"
        else
            "$py" -m pip install --disable-pip-version-check --no-cache-dir "torch==$version" \
                || return 1
        fi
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
