#!/usr/bin/env bash
# Offline validation of deploy/k8s (run by .ci/run through deploy/ci.sh):
#   1. `kubectl kustomize` renders the base and each overlay;
#   2. every rendered object validates against the Kubernetes schemas (PyPI
#      kubernetes-validate, which ships them; strict: unknown fields are errors), for
#      Kubernetes 1.32 and for the newest schemas it has;
#   3. pushgen's own rules hold in every overlay (check.py): the objects the issue asks for,
#      probes on the coordinator, a worker's grace period longer than its drain timeout, every
#      Secret and ConfigMap that is referenced either rendered or documented as made by
#      `kubectl create secret`, and every PUSHGEN_* variable that manifests or compose.yaml set
#      known to the binaries (from their --help; needs the binaries: --bin-dir, default
#      target/debug or target/release).
#
# Usage: deploy/k8s/validate.sh [--bin-dir DIR]
# Installs kubernetes-validate into deploy/.venv (ignored by git) the first time.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
bin_dir=""
while (($#)); do
    case "$1" in
        --bin-dir) bin_dir=$2; shift 2 ;;
        -h | --help) sed -n '2,15p' "$0"; exit 0 ;;
        *) echo "validate.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
if [[ -z "$bin_dir" ]]; then
    for d in "$root/target/debug" "$root/target/release"; do
        if [[ -x "$d/pushgen-worker" && -x "$d/pushgen-trainer" ]]; then bin_dir=$d; break; fi
    done
fi
[[ -n "$bin_dir" && -x "$bin_dir/pushgen-worker" ]] || {
    echo "validate.sh: no pushgen binaries (build them, or pass --bin-dir)" >&2
    exit 1
}
command -v kubectl >/dev/null || { echo "validate.sh: kubectl is missing" >&2; exit 1; }

venv="$root/deploy/.venv"
kv_version=1.37.0
if ! "$venv/bin/kubernetes-validate" --version 2>/dev/null | grep -q "$kv_version"; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check "kubernetes-validate==$kv_version"
fi

out=$(mktemp -d /tmp/pushgen-k8s.XXXXXX)
trap 'rm -rf "$out"' EXIT

# The variables each binary reads, from the `[env: NAME=...]` of its --help (and its
# subcommands').
{
    "$bin_dir/pushgen-coordinator" serve --help
    "$bin_dir/pushgen-worker" --help
    "$bin_dir/pushgen-trainer" --help
    "$bin_dir/pushgen-trainer" serve --help
    for c in status submit watch report cancel up; do "$bin_dir/pushgen" "$c" --help; done
} 2>/dev/null | grep -o 'env: [A-Z0-9_]*' | cut -d' ' -f2 | sort -u >"$out/env-known.txt"

rendered=()
for dir in base overlays/small overlays/large; do
    name=${dir##*/}
    kubectl kustomize "$here/$dir" >"$out/$name.yaml"
    rendered+=("$out/$name.yaml")
    for k in 1.32.0 "$kv_version"; do
        "$venv/bin/kubernetes-validate" --strict --quiet -k "$k" "$out/$name.yaml" || {
            echo "validate.sh: $dir does not validate against Kubernetes $k" >&2
            exit 1
        }
    done
done
"$venv/bin/python" "$here/check.py" --known-env "$out/env-known.txt" \
    --compose "$root/deploy/compose.yaml" --compose "$root/deploy/multihost/compose.test.yaml" \
    "${rendered[@]}"
echo "validate.sh: base, small and large render; every object validates (Kubernetes 1.32 and $kv_version, strict); pushgen's rules hold"
