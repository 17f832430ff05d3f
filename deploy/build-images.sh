#!/usr/bin/env bash
# Builds pushgen's two images from deploy/Dockerfile:
#   pushgen:TAG          coordinator, worker and the `pushgen` CLI (no libtorch)
#   pushgen-trainer:TAG  the trainer with its libtorch
#
# By default the Dockerfile compiles the workspace inside a Rust image (needs a registry).
# With --bin-dir the binaries already built on this machine are used instead (CI:
# target/debug after the cargo tests; or target/release): the script stages a small context
# holding only them (and, for the trainer, the libtorch they were linked against, from
# --libtorch), so nothing is compiled and no Rust image is pulled. The staging uses hard links
# where it can, so the 4 GB of the CUDA wheel are not copied on the host.
#
# Usage: deploy/build-images.sh [--bin-dir DIR] [--libtorch DIR] [--base IMAGE] [--tag TAG]
#                               [--torch-variant cpu|cuda] [--only pushgen|trainer]
#   --base           runtime base (default debian:bookworm-slim; without a registry make
#                    pushgen-base:bookworm with deploy/base-image.sh and pass that)
#   --libtorch       the torch directory the prebuilt trainer links (default $LIBTORCH, else
#                    .venv/libtorch of this checkout)
#   --torch-variant  for the source build only: the CPU wheel (default) or PyPI's CUDA wheel
# Prints the seconds each image took.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

bin_dir=""
libtorch=${LIBTORCH:-$root/.venv/libtorch}
base=debian:bookworm-slim
tag=dev
variant=cpu
only=""
while (($#)); do
    case "$1" in
        --bin-dir) bin_dir=$2; shift 2 ;;
        --libtorch) libtorch=$2; shift 2 ;;
        --base) base=$2; shift 2 ;;
        --tag) tag=$2; shift 2 ;;
        --torch-variant) variant=$2; shift 2 ;;
        --only) only=$2; shift 2 ;;
        -h | --help) sed -n '2,21p' "$0"; exit 0 ;;
        *) echo "build-images.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done

# Hard links where source and staging share a file system, copies otherwise.
link_or_copy() {
    cp -al "$@" 2>/dev/null || cp -a "$@"
}

# docker build with the shared arguments; $1 is the target, $2 the context, then extra
# arguments.
build() {
    local target=$1 context=$2 t0
    shift 2
    t0=$(date +%s)
    docker build -q -f "$root/deploy/Dockerfile" --target "$target" -t "$target:$tag" \
        --build-arg "BASE=$base" --build-arg "BUILD_BASE=$build_base" \
        --build-arg "TORCH_VARIANT=$variant" "$@" "$context" >/dev/null
    echo "build-images.sh: $target:$tag in $(($(date +%s) - t0)) s" >&2
}

if [[ -z "$bin_dir" ]]; then
    # The Dockerfile's build stage compiles (the context is the repository; .dockerignore
    # keeps target/, .venv/ and data out).
    build_base=rust:1-bookworm
    [[ "$only" != trainer ]] && build pushgen "$root"
    [[ "$only" != pushgen ]] && build pushgen-trainer "$root"
    exit 0
fi

# Prebuilt: the build stage only checks what it was given, so it can run on the runtime base.
build_base=$base
stage=$(mktemp -d /tmp/pushgen-images.XXXXXX)
trap 'rm -rf "$stage"' EXIT
# The build stage's part of a context (the Dockerfile's SRC): the binaries and the script.
stage_context() {
    local dir=$1/src
    shift
    mkdir -p "$dir/prebuilt/bin" "$dir/deploy/docker"
    cp "$root/deploy/docker/build-binaries.sh" "$dir/deploy/docker/"
    for b in "$@"; do
        [[ -x "$bin_dir/$b" ]] || { echo "build-images.sh: no $bin_dir/$b (build it first)" >&2; exit 1; }
        link_or_copy "$bin_dir/$b" "$dir/prebuilt/bin/"
    done
}

if [[ "$only" != trainer ]]; then
    stage_context "$stage/pushgen" pushgen pushgen-coordinator pushgen-worker
    build pushgen "$stage/pushgen" --build-arg SRC=src
fi
if [[ "$only" != pushgen ]]; then
    # The legacy builder builds every stage before the target, so the trainer's context holds
    # the other binaries too.
    stage_context "$stage/trainer" pushgen pushgen-coordinator pushgen-worker pushgen-trainer
    torch_dir=$(readlink -f "$libtorch")
    site=$(dirname "$torch_dir")
    [[ -d "$torch_dir/lib" ]] || { echo "build-images.sh: no libtorch at $libtorch (scripts/setup-torch.sh)" >&2; exit 1; }
    mkdir -p "$stage/trainer/torch/torch"
    link_or_copy "$torch_dir/lib" "$stage/trainer/torch/torch/lib"
    if [[ -d "$site/nvidia" ]]; then
        # The CUDA wheel's libraries, where libtorch_cuda's rpaths look for them; only the
        # shared objects (headers and Python files stay behind).
        dest="$stage/trainer/torch"
        (cd "$site" && { find nvidia -path '*/lib/*' -name '*.so*' -exec cp -al --parents -t "$dest" {} + 2>/dev/null ||
            find nvidia -path '*/lib/*' -name '*.so*' -exec cp -a --parents -t "$dest" {} +; })
    fi
    build pushgen-trainer "$stage/trainer" --build-arg SRC=src --build-arg TORCH=torch
fi
