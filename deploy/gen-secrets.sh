#!/usr/bin/env bash
# Makes what a pushgen cluster needs to keep secret, as files (every service reads them as
# files: none goes on a command line):
#   token             the bearer token every RPC carries
#   ca.pem, ca.key    a private CA (keep ca.key off the cluster; only ca.pem is handed out)
#   tls.crt, tls.key  the coordinator's certificate, signed by that CA, for the names given
#   pg-password       the PostgreSQL password (compose's PostgreSQL reads it)
#   pgpass            the same as a libpq/sqlx password file (PGPASSFILE) for the coordinator
# compose.yaml mounts them as secrets; for Kubernetes, deploy/k8s/README.md shows the
# `kubectl create secret` lines. Existing files are kept unless --force.
#
# Usage: deploy/gen-secrets.sh [--dir deploy/secrets] [--names coordinator,localhost]
#                              [--days 365] [--force]
# --names: the DNS names (and IP addresses) the coordinator is reached by; clients verify
# the certificate against the host of their https:// endpoint.
set -euo pipefail
dir="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/secrets"
names=coordinator,localhost,127.0.0.1
days=365
force=0
while (($#)); do
    case "$1" in
        --dir) dir=$2; shift 2 ;;
        --names) names=$2; shift 2 ;;
        --days) days=$2; shift 2 ;;
        --force) force=1; shift ;;
        -h | --help) sed -n '2,16p' "$0"; exit 0 ;;
        *) echo "gen-secrets.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
command -v openssl >/dev/null || { echo "gen-secrets.sh: openssl is missing" >&2; exit 1; }
mkdir -p "$dir"
chmod 700 "$dir"
if ((force == 0)) && [[ -e "$dir/token" || -e "$dir/tls.crt" ]]; then
    echo "gen-secrets.sh: $dir already holds secrets (--force to replace them)" >&2
    exit 0
fi
# Every file is created owner-only before anything is written to it.
umask 077
openssl rand -hex 32 >"$dir/token"
openssl rand -hex 24 >"$dir/pg-password"
printf '*:*:*:pushgen:%s\n' "$(cat "$dir/pg-password")" >"$dir/pgpass"

san=""
IFS=, read -r -a list <<<"$names"
for n in "${list[@]}"; do
    if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+="IP:$n,"; else san+="DNS:$n,"; fi
done
san=${san%,}
# EC P-256: small, fast, and what rustls (the coordinator's TLS) supports everywhere.
openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$days" \
    -subj "/CN=pushgen CA" -keyout "$dir/ca.key" -out "$dir/ca.pem" \
    -addext basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign,cRLSign \
    2>/dev/null
openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
    -subj "/CN=${list[0]}" -keyout "$dir/tls.key" -out "$dir/tls.csr" 2>/dev/null
openssl x509 -req -in "$dir/tls.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
    -days "$days" -out "$dir/tls.crt" \
    -extfile <(printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth\nbasicConstraints=CA:FALSE\n' "$san") \
    2>/dev/null
rm -f "$dir/tls.csr" "$dir/ca.srl"
chmod 644 "$dir/ca.pem" "$dir/tls.crt"
# The images run as uid 10001: run as root (CI), hand the files to it; otherwise compose
# runs the services as the caller (PUSHGEN_UID/PUSHGEN_GID, see compose.yaml).
if [[ $(id -u) -eq 0 ]]; then
    chown -R 10001:10001 "$dir"
fi
echo "gen-secrets.sh: token, CA, coordinator certificate for $san, PostgreSQL password in $dir" >&2
