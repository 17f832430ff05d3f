#!/usr/bin/env bash
# Scale-out figure (BENCHMARKS.md, "Deploy"): the rollouts-heavy bench campaign
# (bench/workers.toml, data only) on 1, 2 and 4 worker containers of one simulation thread
# each, on the multi-host test's stack (deploy/compose.yaml + compose.test.yaml: PostgreSQL,
# the S3 test server, TLS), with the compose.yaml lease settings (30 s TTL, 5 s heartbeats).
# For each count: campaign wall time from submit to the end of `pushgen watch`, image/action pairs per
# second, and the coordinator's load per worker: its CPU seconds and PostgreSQL's (cgroup
# cpuacct), leases and completions (its /metrics), per job and per worker-second.
# A fresh stack per count; everything it made is removed, also on failure.
#
# Usage: deploy/multihost/scale.sh [--workers "1 2 4"] [--tag multihost]
# Needs the images of deploy/multihost/run.sh (pushgen:TAG, pushgen-testinfra:TAG).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
counts="1 2 4"
tag=multihost
while (($#)); do
    case "$1" in
        --workers) counts=$2; shift 2 ;;
        --tag) tag=$2; shift 2 ;;
        -h | --help) sed -n '2,13p' "$0"; exit 0 ;;
        *) echo "scale.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
for i in "pushgen:$tag" "pushgen-testinfra:$tag"; do
    docker image inspect "$i" >/dev/null 2>&1 || { echo "scale.sh: no image $i (run deploy/multihost/run.sh first)" >&2; exit 1; }
done
if docker compose version >/dev/null 2>&1; then compose_cmd=(docker compose); else compose_cmd=(docker-compose); fi
work=$(mktemp -d /tmp/pushgen-scale.XXXXXX)
project="pgscale$$"
files=(-p "$project" -f deploy/compose.yaml -f deploy/multihost/compose.test.yaml)
compose() { timeout 300 "${compose_cmd[@]}" "${files[@]}" "$@"; }
cleanup() {
    compose down -v --remove-orphans -t 5 >/dev/null 2>&1 || true
    rm -rf "$work"
}
trap cleanup EXIT

deploy/gen-secrets.sh --dir "$work/secrets" --names coordinator >/dev/null 2>&1
export PUSHGEN_SECRETS="$work/secrets" PUSHGEN_TAG="$tag" PUSHGEN_TEST_SPEC_DIR="$root/bench"
export PUSHGEN_TEST_LEASE_TTL_S=30 PUSHGEN_TEST_HEARTBEAT_S=5
export PUSHGEN_GRPC_PUBLISH=127.0.0.1: PUSHGEN_METRICS_PUBLISH=127.0.0.1:
export PUSHGEN_PROMETHEUS_PUBLISH=127.0.0.1: PUSHGEN_GRAFANA_PUBLISH=127.0.0.1:
if [[ $(id -u) -ne 0 ]]; then
    PUSHGEN_UID=$(id -u)
    PUSHGEN_GID=$(id -g)
    export PUSHGEN_UID PUSHGEN_GID
fi
# CPU nanoseconds a container has used (cgroup v1 cpuacct, or v2 cpu.stat).
cpu_ns() {
    local id
    id=$(docker inspect -f '{{.Id}}' "$1")
    if [[ -r /sys/fs/cgroup/cpuacct/docker/$id/cpuacct.usage ]]; then
        cat "/sys/fs/cgroup/cpuacct/docker/$id/cpuacct.usage"
    else
        docker exec "$1" sh -c 'awk "/usage_usec/ {print \$2 * 1000}" /sys/fs/cgroup/cpu.stat'
    fi
}

for n in $counts; do
    compose up -d --no-build --scale "worker=$n" postgres s3 s3-init coordinator worker client \
        >"$work/up.log" 2>&1 || { cat "$work/up.log" >&2; exit 1; }
    client=$(compose ps -q client)
    coordinator=$(compose ps -q coordinator)
    postgres=$(compose ps -q postgres)
    for _ in $(seq 120); do
        docker exec "$client" pushgen status >/dev/null 2>&1 && break
        sleep 0.5
    done
    c0=$(cpu_ns "$coordinator")
    p0=$(cpu_ns "$postgres")
    t0=$(date +%s.%N)
    id=$(docker exec "$client" pushgen submit --spec /spec/workers.toml)
    load0=$(cut -d' ' -f1 /proc/loadavg)
    # One WatchCampaign stream until the end (a status poll loop would add its own load).
    timeout 600 docker exec "$client" pushgen watch "$id" >/dev/null 2>&1 || true
    state=$(docker exec "$client" pushgen status "$id" --json | python3 -c 'import json,sys; print(json.load(sys.stdin)["state"])')
    t1=$(date +%s.%N)
    c1=$(cpu_ns "$coordinator")
    p1=$(cpu_ns "$postgres")
    [[ "$state" == succeeded ]] || { echo "scale.sh: $n workers: campaign $state" >&2; exit 1; }
    docker exec "$client" pushgen report "$id" --json >"$work/report.json"
    docker exec "$coordinator" bash -c 'exec 3<>/dev/tcp/127.0.0.1/7071 && printf "GET /metrics HTTP/1.0\r\n\r\n" >&3 && cat <&3' >"$work/metrics.txt"
    load1=$(cut -d' ' -f1 /proc/loadavg)
    python3 - "$n" "$t0" "$t1" "$c0" "$c1" "$p0" "$p1" "$work/report.json" "$work/metrics.txt" "$load0" "$load1" <<'PY'
import json, re, sys
n, t0, t1, c0, c1, p0, p1 = int(sys.argv[1]), *map(float, sys.argv[2:8])
load = [float(sys.argv[10]), float(sys.argv[11])]
pairs = json.load(open(sys.argv[8]))["dataset"]["pairs"]
text = open(sys.argv[9]).read()
total = lambda name: sum(float(v) for v in re.findall(rf"^{name}(?:{{[^}}]*}})? (\S+)$", text, re.M))
secs = t1 - t0
leases, done = total("pushgen_leases_granted_total"), total("pushgen_jobs_completed_total")
coord, pg = (c1 - c0) / 1e9, (p1 - p0) / 1e9
print(json.dumps({
    "workers": n, "campaign_s": round(secs, 1), "pairs": pairs, "pairs_per_s": round(pairs / secs, 1),
    "jobs": int(done), "jobs_per_s": round(done / secs, 2), "leases": int(leases),
    "coordinator_cpu_s": round(coord, 2), "postgres_cpu_s": round(pg, 2),
    "coordinator_cpu_ms_per_job": round(1000 * coord / done, 1),
    "postgres_cpu_ms_per_job": round(1000 * pg / done, 1),
    "coordinator_cpu_share_per_worker": round(coord / secs / n, 4),
    "load_average_1m_start_end": load,
}))
PY
    compose down -v --remove-orphans -t 5 >/dev/null 2>&1
done
