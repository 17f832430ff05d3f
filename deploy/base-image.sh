#!/usr/bin/env bash
# Makes the base image the Dockerfile builds on when no registry is reachable: Debian bookworm
# (minbase) by debootstrap from the Debian package mirror, imported with `docker import` as
# pushgen-base:bookworm. Users who can pull pass nothing and get debian:bookworm-slim instead
# (deploy/build-images.sh --base debian:bookworm-slim, or plain `docker build`).
#
# The root filesystem tarball is cached under $PUSHGEN_DEPLOY_CACHE (default
# ~/.cache/pushgen-deploy) so a second run imports in seconds; nothing depends on the cache
# existing (a missing or unreadable one is rebuilt). An image that already exists is kept.
#
# Usage: deploy/base-image.sh [--tag pushgen-base:bookworm] [--mirror URL] [--force]
# Needs: docker, debootstrap (apt-get install debootstrap), root (debootstrap chroots).
set -euo pipefail

tag=pushgen-base:bookworm
mirror=${PUSHGEN_DEBIAN_MIRROR:-http://deb.debian.org/debian}
force=0
while (($#)); do
    case "$1" in
        --tag) tag=$2; shift 2 ;;
        --mirror) mirror=$2; shift 2 ;;
        --force) force=1; shift ;;
        -h | --help) sed -n '2,12p' "$0"; exit 0 ;;
        *) echo "base-image.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done

if ((force == 0)) && docker image inspect "$tag" >/dev/null 2>&1; then
    echo "base-image.sh: $tag exists" >&2
    exit 0
fi

cache=${PUSHGEN_DEPLOY_CACHE:-$HOME/.cache/pushgen-deploy}
tarball="$cache/bookworm-minbase.tar"
mkdir -p "$cache"

import_tarball() {
    # CMD as in debian:bookworm-slim, so both bases behave alike when run bare.
    docker import --change 'CMD ["bash"]' --change 'ENV LANG=C.UTF-8' - "$tag" <"$tarball" >/dev/null
}

if ((force == 0)) && [[ -s "$tarball" ]] && import_tarball; then
    echo "base-image.sh: $tag imported from the cached $tarball" >&2
    exit 0
fi

# A fresh machine of the project's kind has no debootstrap: install it (Debian's mirror is
# reachable), as the README's commands install what they need.
if ! command -v debootstrap >/dev/null; then
    if [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null; then
        echo "base-image.sh: installing debootstrap" >&2
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null 2>&1 ||
            { apt-get update -qq >/dev/null 2>&1 &&
                DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null; }
    fi
    command -v debootstrap >/dev/null || {
        echo "base-image.sh: debootstrap is missing and could not be installed (apt-get install debootstrap)" >&2
        exit 1
    }
fi
root=$(mktemp -d /tmp/pushgen-debootstrap.XXXXXX)
trap 'rm -rf "$root"' EXIT
echo "base-image.sh: debootstrap bookworm from $mirror (about a minute)" >&2
debootstrap --variant=minbase bookworm "$root/fs" "$mirror" >"$root/debootstrap.log" 2>&1 || {
    tail -n 30 "$root/debootstrap.log" >&2
    exit 1
}
# The same sources as the official image (point releases and security fixes), and no
# downloaded .debs or package lists baked into the layer.
cat >"$root/fs/etc/apt/sources.list" <<SOURCES
deb $mirror bookworm main
deb $mirror bookworm-updates main
deb http://deb.debian.org/debian-security bookworm-security main
SOURCES
rm -rf "$root"/fs/var/cache/apt/archives/*.deb "$root"/fs/var/lib/apt/lists/*
# As in the official image: apt deletes the .debs it downloaded after each install, so image
# layers do not keep them, and downloads no translations.
cat >"$root/fs/etc/apt/apt.conf.d/docker-clean" <<'APT'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache ""; Dir::Cache::srcpkgcache "";
APT
echo 'Acquire::Languages "none";' >"$root/fs/etc/apt/apt.conf.d/docker-no-languages"
# Written to a temporary name first so an interrupted run leaves no truncated cache.
tar --numeric-owner -C "$root/fs" -cf "$tarball.tmp" .
mv "$tarball.tmp" "$tarball"
import_tarball
echo "base-image.sh: $tag built ($(du -h "$tarball" | cut -f1) root filesystem)" >&2
