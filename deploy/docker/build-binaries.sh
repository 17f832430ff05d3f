#!/usr/bin/env bash
# Runs in the Dockerfile's build stage, in /src. Leaves the binaries in /src/prebuilt/bin and
# the trainer's libtorch in /src/prebuilt/torch (a site-packages layout: torch/lib, plus
# nvidia/*/lib for the CUDA wheel).
#
# - With /src/prebuilt/bin in the context (deploy/build-images.sh --bin-dir), that is all: the
#   binaries were built outside Docker; their libtorch goes into the trainer image straight
#   from the context (the Dockerfile's TORCH), so prebuilt/torch stays empty here.
# - Otherwise it compiles the workspace here (the default for users with a registry, in a
#   rust:1-bookworm image): PyPI torch==2.15.0 into a venv, CPU wheel or CUDA wheel
#   (TORCH_VARIANT), then `cargo build --release --locked` of the four binaries.
set -euo pipefail
cd /src
bins=(pushgen pushgen-coordinator pushgen-worker pushgen-trainer)

if [[ -d prebuilt/bin ]]; then
    # The context of one image may hold only that image's binaries; the Dockerfile's COPY
    # then names what is missing. Here: say what came in.
    ls -l prebuilt/bin >&2
    # Not empty: an empty COPY layer breaks the legacy builder on some storage drivers
    # ("failed to get layer ... layer does not exist").
    mkdir -p prebuilt/torch
    echo "libtorch: copied from the build machine with the prebuilt binaries" >prebuilt/torch/SOURCE
    exit 0
fi

variant=${TORCH_VARIANT:-cpu}
profile=${CARGO_PROFILE:-release}
apt-get update
DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3-venv
python3 -m venv /opt/venv
case "$variant" in
    # The project's own set-up: the pinned CUDA wheels of scripts/torch-requirements.txt into
    # /src/.venv, which .cargo/config.toml already points torch-sys at.
    cuda) bash scripts/setup-torch.sh ;;
    cpu)
        /opt/venv/bin/pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu \
            torch==2.15.0
        mkdir -p .venv
        ln -sfn "$(/opt/venv/bin/python -c 'import os, torch; print(os.path.dirname(torch.__file__))')" \
            .venv/libtorch
        ;;
    *) echo "build-binaries.sh: TORCH_VARIANT must be cpu or cuda, not $variant" >&2; exit 2 ;;
esac
cargo build --profile "$profile" --locked -p pushgen-cli -p pushgen-coordinator -p pushgen-worker \
    -p pushgen-trainer
dir=target/$profile
[[ "$profile" == dev ]] && dir=target/debug
mkdir -p prebuilt/bin prebuilt/torch/torch
for b in "${bins[@]}"; do cp "$dir/$b" prebuilt/bin/; done
site=$(dirname "$(readlink -f .venv/libtorch)")
cp -a "$site/torch/lib" prebuilt/torch/torch/lib
echo "libtorch: PyPI torch==2.15.0 ($variant wheel), built in Docker" >prebuilt/torch/SOURCE
if [[ -d "$site/nvidia" ]]; then
    # Only the shared libraries of the CUDA wheels (headers and Python files stay behind).
    (cd "$site" && find nvidia -path '*/lib/*' -name '*.so*' -exec cp -a --parents -t /src/prebuilt/torch {} +)
fi
rm -rf target
