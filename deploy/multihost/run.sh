#!/usr/bin/env bash
# The multi-host test (issue 12), run by .ci/run after the cargo tests:
#
#   bash deploy/multihost/run.sh [--bin-dir DIR] [--workers N] [--limit-s S]
#
# `docker compose` (deploy/compose.yaml + deploy/multihost/compose.test.yaml) starts
# PostgreSQL, the S3 test server, the coordinator, N workers (default 3), a trainer, Prometheus
# and a client as containers on a private network, each with its own address, gRPC over TLS
# with certificates made for the run. The client submits deploy/multihost/campaign.toml with
# the `pushgen` CLI; while it runs, three faults that only separate hosts show:
#   1. a worker holding a lease is cut off the network (`docker network disconnect`) for longer
#      than the lease TTL and connected again;
#   2. the coordinator container is SIGKILLed and started again;
#   3. a worker holding a lease is frozen (`docker pause`) past its lease and thawed: its late
#      completion is refused (it abandons the job, or its CompleteJob is fenced).
# The campaign must end `succeeded` with every artifact byte-identical to a one-machine run of
# the same spec (`pushgen run` on this host with the same binaries, SQLite and a local
# directory, started at the beginning). The dashboard's queries are checked against the live
# coordinator's /metrics and Prometheus. It prints one JSON object and removes every
# container, network and volume it made, also on failure or timeout (images are kept: they
# are the build cache of the next run). Bounded: --limit-s (default 570) for everything.
#
# Binaries: --bin-dir (default target/debug if it holds the four binaries, else
# target/release); they are copied into the images, nothing is compiled. Set
# PUSHGEN_MULTIHOST_LOGS=DIR to keep every container's log there.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"

bin_dir=""
workers=3
limit_s=570
while (($#)); do
    case "$1" in
        --bin-dir) bin_dir=$2; shift 2 ;;
        --workers) workers=$2; shift 2 ;;
        --limit-s) limit_s=$2; shift 2 ;;
        -h | --help) sed -n '2,28p' "$0"; exit 0 ;;
        *) echo "run.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
((workers >= 2)) || { echo "run.sh: --workers must be at least 2 (two of them get faults)" >&2; exit 2; }
bins=(pushgen pushgen-coordinator pushgen-worker pushgen-trainer)
has_bins() { for b in "${bins[@]}"; do [[ -x "$1/$b" ]] || return 1; done; }
if [[ -z "$bin_dir" ]]; then
    for d in target/debug target/release; do
        if has_bins "$d"; then bin_dir=$d; break; fi
    done
fi
if [[ -z "$bin_dir" ]] || ! has_bins "$bin_dir"; then
    echo "run.sh: no directory with ${bins[*]} (build them, or pass --bin-dir)" >&2
    exit 1
fi
bin_dir=$(cd "$bin_dir" && pwd)

ttl=3 # the lease TTL of compose.test.yaml
t0=$(date +%s)
deadline=$((t0 + limit_s))
work=$(mktemp -d /tmp/pushgen-multihost.XXXXXX)
project="pgmh$$"
tag=multihost
net=""
state=unknown
error=""
bytes_identical=false
faults_json="[]"
hosts_json="[]"
checks_json="{}"
reference_pid=""
testinfra_pid=""

if docker compose version >/dev/null 2>&1; then
    compose_cmd=(docker compose)
elif command -v docker-compose >/dev/null; then
    compose_cmd=(docker-compose)
else
    echo "run.sh: neither \`docker compose\` nor docker-compose is installed" >&2
    exit 1
fi
compose_files=(-p "$project" -f deploy/compose.yaml -f deploy/multihost/compose.test.yaml)
compose() { "${compose_cmd[@]}" "${compose_files[@]}" "$@"; }

# Seconds left; a command run through `bounded` is killed when the run's time is up, so no
# step can outlive --limit-s.
left() { echo $((deadline - $(date +%s))); }
bounded() {
    local l
    l=$(left)
    ((l > 0)) || fail "out of time (--limit-s $limit_s)"
    timeout "$l" "$@"
}
fail() {
    error="$*"
    echo "run.sh: FAILED: $*" >&2
    exit 1
}
log() { echo "run.sh: [$(($(date +%s) - t0)) s] $*" >&2; }

finish() {
    local rc=$?
    trap - EXIT INT TERM
    [[ -n "$reference_pid" ]] && kill "$reference_pid" 2>/dev/null && wait "$reference_pid" 2>/dev/null
    [[ -n "$testinfra_pid" ]] && kill "$testinfra_pid" 2>/dev/null && wait "$testinfra_pid" 2>/dev/null
    local ids
    ids=$(docker ps -aq --filter "label=com.docker.compose.project=$project" 2>/dev/null || true)
    if [[ -n "$ids" ]]; then
        if [[ -n "${PUSHGEN_MULTIHOST_LOGS:-}" ]]; then
            mkdir -p "$PUSHGEN_MULTIHOST_LOGS"
            for c in $ids; do
                docker logs "$c" >"$PUSHGEN_MULTIHOST_LOGS/$(docker inspect -f '{{.Name}}' "$c" | tr -d /).log" 2>&1 || true
            done
        fi
        if ((rc != 0)); then
            for c in $ids; do
                echo "--- $(docker inspect -f '{{.Name}}' "$c" 2>/dev/null) (last 15 lines)" >&2
                docker logs --tail 15 "$c" 2>&1 | cut -c1-300 >&2 || true
            done
        fi
        # A paused container cannot be stopped or removed.
        for c in $ids; do docker unpause "$c" >/dev/null 2>&1 || true; done
    fi
    compose down -v --remove-orphans -t 5 >/dev/null 2>&1 || true
    # Whatever `down` left (a container it did not know, a network a fault re-attached).
    docker ps -aq --filter "label=com.docker.compose.project=$project" | xargs -r docker rm -f >/dev/null 2>&1 || true
    docker network ls -q --filter "label=com.docker.compose.project=$project" | xargs -r docker network rm >/dev/null 2>&1 || true
    docker volume ls -q --filter "label=com.docker.compose.project=$project" | xargs -r docker volume rm >/dev/null 2>&1 || true
    local leftover
    leftover=$(docker ps -aq --filter "label=com.docker.compose.project=$project" | wc -l)
    leftover=$((leftover + $(docker network ls -q --filter "label=com.docker.compose.project=$project" | wc -l)))
    leftover=$((leftover + $(docker volume ls -q --filter "label=com.docker.compose.project=$project" | wc -l)))
    ((leftover == 0)) || { echo "run.sh: $leftover containers/networks/volumes of $project left behind" >&2; rc=1; }
    ((rc != 0)) && [[ -z "$error" ]] && error="exit status $rc"
    python3 - "$rc" "$state" "$(($(date +%s) - t0))" "$bytes_identical" "$error" "$hosts_json" "$faults_json" "$checks_json" <<'PY'
import json, sys
rc, state, secs, same, err, hosts, faults, checks = sys.argv[1:9]
print(json.dumps({
    "ok": rc == "0",
    "hosts": json.loads(hosts),
    "faults": json.loads(faults),
    "campaign_state": state,
    "seconds": int(secs),
    "bytes_identical": same == "true",
    "checks": json.loads(checks),
    "error": err or None,
}))
PY
    rm -rf "$work"
    exit "$rc"
}
trap finish EXIT
trap 'fail "interrupted"' INT TERM

# --- images, secrets and the one-machine reference -------------------------------------------
log "binaries from $bin_dir; one-machine reference run started"
# The reference: the same spec on this host (SQLite, local artifact directory), 2 workers and
# 1 trainer of one thread each, in the background while the images build.
"$bin_dir/pushgen" run --spec deploy/multihost/campaign.toml --workers 2 --trainers 1 \
    --worker-threads 1 --trainer-threads 1 --data "$work/reference" --json \
    >"$work/reference.json" 2>"$work/reference.log" &
reference_pid=$!

# moto's wheels come from this host's pip (a container may not share its network settings).
cache=${PUSHGEN_DEPLOY_CACHE:-$HOME/.cache/pushgen-deploy}
moto_version=5.2.7
wheels="$cache/wheels-moto-$moto_version"
if [[ ! -f "$wheels/complete" ]]; then
    rm -rf "$wheels"
    bounded python3 -m pip download -q --disable-pip-version-check --only-binary=:all: \
        --python-version 3.11 --implementation cp --abi cp311 --platform manylinux_2_28_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform any \
        -d "$wheels" "moto[server]==$moto_version" >&2 || fail "pip download of moto failed"
    touch "$wheels/complete"
fi
bounded deploy/base-image.sh || fail "making the base image failed"
mkdir -p "$work/testinfra"
cp deploy/multihost/Dockerfile.testinfra deploy/multihost/postgres-entrypoint.sh \
    deploy/multihost/s3-bucket.py "$work/testinfra/"
cp -r "$wheels" "$work/testinfra/wheels"
bounded docker build -q -f "$work/testinfra/Dockerfile.testinfra" --build-arg BASE=pushgen-base:bookworm \
    --build-arg "MOTO_VERSION=$moto_version" -t "pushgen-testinfra:$tag" "$work/testinfra" \
    >"$work/testinfra.log" 2>&1 &
testinfra_pid=$!
bounded deploy/build-images.sh --bin-dir "$bin_dir" --base pushgen-base:bookworm --tag "$tag" ||
    fail "building the pushgen images failed"
wait "$testinfra_pid" || { cat "$work/testinfra.log" >&2; testinfra_pid=""; fail "building pushgen-testinfra failed"; }
testinfra_pid=""
log "images built"

deploy/gen-secrets.sh --dir "$work/secrets" --names coordinator >/dev/null 2>&1 || fail "gen-secrets.sh failed"
export PUSHGEN_SECRETS="$work/secrets" PUSHGEN_TAG="$tag"
export PUSHGEN_TEST_SPEC_DIR="$root/deploy/multihost"
# compose.yaml's published ports go to free loopback ports: nothing on this host is disturbed.
export PUSHGEN_GRPC_PUBLISH=127.0.0.1: PUSHGEN_METRICS_PUBLISH=127.0.0.1:
export PUSHGEN_PROMETHEUS_PUBLISH=127.0.0.1: PUSHGEN_GRAFANA_PUBLISH=127.0.0.1:
if [[ $(id -u) -ne 0 ]]; then
    # gen-secrets.sh could not hand the files to the images' uid: run the services as us.
    PUSHGEN_UID=$(id -u)
    PUSHGEN_GID=$(id -g)
    export PUSHGEN_UID PUSHGEN_GID
fi

# --- the cluster -------------------------------------------------------------------------------
bounded "${compose_cmd[@]}" "${compose_files[@]}" up -d --no-build --scale "worker=$workers" postgres s3 s3-init coordinator \
    worker trainer client prometheus >"$work/up.log" 2>&1 || { cat "$work/up.log" >&2; fail "compose up failed"; }
cid() { compose ps -q "$1" | head -n1; }
coordinator=$(cid coordinator)
client=$(cid client)
s3=$(cid s3)
prometheus=$(cid prometheus)
mapfile -t worker_ids < <(compose ps -q worker)
((${#worker_ids[@]} == workers)) || fail "expected $workers worker containers, got ${#worker_ids[@]}"
net=$(docker inspect -f '{{range $k, $v := .NetworkSettings.Networks}}{{$k}}{{end}}' "$coordinator")
cli() { bounded docker exec "$client" pushgen "$@"; }

# Every service on its own address.
hosts_json=$(for c in $(docker ps -q --filter "label=com.docker.compose.project=$project"); do
    docker inspect -f '{{index .Config.Labels "com.docker.compose.service"}} {{.Name}} {{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}' "$c"
done | python3 -c '
import json, sys
rows = [l.split() for l in sys.stdin if l.strip()]
print(json.dumps(sorted(({"service": r[0], "container": r[1].lstrip("/"), "address": r[2] if len(r) > 2 else None} for r in rows), key=lambda h: h["container"])))')
distinct=$(python3 -c 'import json,sys; h=json.loads(sys.argv[1]); a=[x["address"] for x in h]; print(int(all(a) and len(set(a)) == len(a)))' "$hosts_json")
((distinct == 1)) || fail "services do not each have their own address: $hosts_json"

running() { [[ "$(docker inspect -f '{{.State.Running}}' "$1" 2>/dev/null)" == true ]]; }
until cli status --json >/dev/null 2>&1; do
    (($(left) > 0)) || fail "the coordinator did not answer over TLS"
    running "$coordinator" || fail "the coordinator exited: $(docker logs --tail 5 "$coordinator" 2>&1)"
    sleep 1
done
log "cluster up: $(python3 -c 'import json,sys; print(len(json.loads(sys.argv[1])))' "$hosts_json") containers on $net"

# TLS is not optional: plaintext and an untrusted certificate are both refused.
plaintext_refused=false
untrusted_refused=false
cli status --endpoint http://coordinator:7070 >/dev/null 2>&1 || plaintext_refused=true
bounded docker exec -e PUSHGEN_TLS_CA=/etc/ssl/certs/ca-certificates.crt "$client" pushgen status \
    >/dev/null 2>&1 || untrusted_refused=true
[[ $plaintext_refused == true && $untrusted_refused == true ]] ||
    fail "the coordinator answered without TLS ($plaintext_refused) or with an untrusted CA ($untrusted_refused)"

id=$(cli submit --spec /spec/campaign.toml) || fail "submit failed"
log "campaign $id submitted from the client container"

campaign_state() { cli status "$id" --json 2>/dev/null | python3 -c 'import json,sys; print(json.load(sys.stdin)["state"])' 2>/dev/null || echo unreachable; }
# The agent's log lines that start or end a job; the last one says whether it holds a lease.
last_job_event() {
    docker logs "$1" 2>&1 | grep -E 'job started|job completed|abandoning the job|completion refused|job failed' |
        tail -n1 | grep -oE 'job started|job completed|abandoning the job|completion refused|job failed' || true
}
# Waits until container $1 runs a job (holds a lease).
wait_for_lease() {
    while [[ "$(last_job_event "$1")" != "job started" ]]; do
        (($(left) > 0)) || fail "container $1 never held a lease"
        case "$(campaign_state)" in succeeded | failed | cancelled) fail "the campaign ended before fault $2 could be injected" ;; esac
        sleep 0.2
    done
}
count_since() { docker logs --since "$2" "$1" 2>&1 | grep -cE "$3" || true; }

# Fault 1: a worker cut off the network past its lease.
w1=${worker_ids[0]}
wait_for_lease "$w1" network-disconnect
since=$(date +%s)
docker network disconnect "$net" "$w1"
sleep $((ttl + 2))
docker network connect "$net" "$w1"
log "fault 1: worker $(docker inspect -f '{{.Name}}' "$w1") disconnected for $((ttl + 2)) s (lease TTL $ttl s), reconnected"
f1_since=$since

# Fault 2: the coordinator SIGKILLed and started again (PostgreSQL keeps the jobs).
until cli status "$id" --json 2>/dev/null | grep -q '"leased": *[1-9]'; do
    (($(left) > 0)) || fail "no job was leased before the coordinator fault"
    sleep 0.2
done
f2_since=$(date +%s)
docker kill "$coordinator" >/dev/null
sleep 1
docker start "$coordinator" >/dev/null
f2_t=$(date +%s.%N)
until cli status --json >/dev/null 2>&1; do
    (($(left) > 0)) || fail "the restarted coordinator did not answer"
    running "$coordinator" || fail "the restarted coordinator exited: $(docker logs --tail 5 "$coordinator" 2>&1)"
    sleep 0.2
done
f2_back=$(python3 -c "import time; print(round(time.time() - $f2_t, 1))")
log "fault 2: coordinator killed and started again; answering ${f2_back} s after the start"

# Fault 3: a worker frozen past its lease, then thawed.
w2=${worker_ids[1]}
wait_for_lease "$w2" pause
f3_since=$(date +%s)
docker pause "$w2" >/dev/null
sleep $((ttl + 3))
docker unpause "$w2" >/dev/null
log "fault 3: worker $(docker inspect -f '{{.Name}}' "$w2") paused for $((ttl + 3)) s, resumed"

# --- the end of the campaign, and what the faults did ---------------------------------------
while true; do
    state=$(campaign_state)
    case "$state" in succeeded | failed | cancelled) break ;; esac
    (($(left) > 0)) || fail "campaign $id still $state at the time limit"
    sleep 1
done
log "campaign $id: $state"
[[ "$state" == succeeded ]] || fail "campaign $id ended $state: $(cli status "$id" 2>&1 | head -n3)"

f1_abandoned=$(count_since "$w1" "$f1_since" 'abandoning the job')
f1_after=$(count_since "$w1" "$((f1_since + ttl + 2))" 'job completed')
f2_reregistered=0
for w in "${worker_ids[@]}"; do
    f2_reregistered=$((f2_reregistered + $(count_since "$w" "$f2_since" 'registered again')))
done
f3_refused=$(count_since "$w2" "$f3_since" 'abandoning the job|completion refused')
faults_json=$(python3 - "$f1_abandoned" "$f1_after" "$f2_reregistered" "$f2_back" "$f3_refused" "$ttl" <<'PY'
import json, sys
a1, after1, rereg, back, refused3, ttl = sys.argv[1:7]
print(json.dumps([
    {"fault": "network-disconnect", "worker_held_lease": True, "down_s": int(ttl) + 2,
     "lease_abandoned": int(a1) > 0, "jobs_completed_after_reconnect": int(after1)},
    {"fault": "coordinator-kill-restart", "answering_after_start_s": float(back),
     "workers_registered_again": int(rereg)},
    {"fault": "worker-pause", "worker_held_lease": True, "paused_s": int(ttl) + 3,
     "late_write_refused": int(refused3) > 0},
]))
PY
)
((f1_abandoned > 0)) || fail "the disconnected worker did not give up its expired lease"
((f1_after > 0)) || fail "the reconnected worker completed no job afterwards"
((f2_reregistered > 0)) || fail "no worker registered again with the restarted coordinator"
((f3_refused > 0)) || fail "the paused worker's late work was not refused"

# Every byte against the one-machine run.
wait "$reference_pid" || { tail -n 20 "$work/reference.log" >&2; reference_pid=""; fail "the one-machine reference run failed"; }
reference_pid=""
bounded docker exec "$s3" s3-bucket.py digests http://localhost:9000 pushgen "pushgen/campaigns/$id/" \
    >"$work/cluster-digests.json" || fail "listing the cluster's artifacts failed"
bounded docker exec "$s3" s3-bucket.py get http://localhost:9000 pushgen "pushgen/campaigns/$id/manifest.json" \
    >"$work/cluster-manifest.json" || fail "reading the cluster's manifest failed"
compare=$(python3 - "$work" <<'PY'
import hashlib, json, os, sys
work = sys.argv[1]
ref_id = json.load(open(f"{work}/reference.json"))["campaign_id"]
ref_root = f"{work}/reference/artifacts/campaigns/{ref_id}"
ref = {}
for d, _, files in os.walk(ref_root):
    for f in files:
        p = os.path.join(d, f)
        ref[os.path.relpath(p, ref_root)] = open(p, "rb").read()
got = json.load(open(f"{work}/cluster-digests.json"))
sha = lambda b: hashlib.sha256(b).hexdigest()
m_ref = json.loads(ref["manifest.json"])
m_got = json.load(open(f"{work}/cluster-manifest.json"))

# Everything is compared byte for byte (checkpoint metadata too: its dataset identity names
# shards below the campaign's prefix, so it does not depend on the campaign id);
# manifest.json, which names its campaign, by its entries.
skip = {"manifest.json"}
ref_d = {k: sha(v) for k, v in ref.items() if k not in skip}
got_d = {k: v for k, v in got.items() if k not in skip}

def entries(m):
    pre = f"campaigns/{m['campaign_id']}/"
    return sorted((e["key"][len(pre):], e["sha256"]) for e in m["artifacts"])
shards = lambda d: {k: v for k, v in d.items() if k.startswith("shards/")}
ckpt_meta = [k for k in ref_d if k.startswith("checkpoints/") and k.endswith(".json")]
diff = sorted(k for k in set(ref_d) | set(got_d) if ref_d.get(k) != got_d.get(k))
identical = not diff and entries(m_ref) == entries(m_got) and len(got_d) > 0 and len(ckpt_meta) > 0
print(json.dumps({
    "artifacts": len(got), "byte_compared": len(got_d), "shards": len(shards(got_d)),
    "shards_identical": shards(ref_d) == shards(got_d) and len(shards(got_d)) > 0,
    "table1_identical": ref_d.get("report/table1.json") == got_d.get("report/table1.json") is not None,
    "manifest_entries_identical": entries(m_ref) == entries(m_got),
    "checkpoint_meta_compared": len(ckpt_meta),
    "differing": diff[:20],
    "identical": identical,
}))
PY
) || fail "comparing the artifacts failed"
bytes_identical=$(python3 -c 'import json,sys; print(str(json.loads(sys.argv[1])["identical"]).lower())' "$compare")
checks_json=$compare
[[ "$bytes_identical" == true ]] || fail "the cluster's artifacts differ from the one-machine run: $compare"

# The dashboard against the live coordinator's metrics and Prometheus's parser.
bounded docker exec "$coordinator" bash -c 'exec 3<>/dev/tcp/127.0.0.1/7071 && printf "GET /metrics HTTP/1.0\r\n\r\n" >&3 && cat <&3' \
    >"$work/metrics.txt" || fail "scraping the coordinator failed"
# The coordinator's side of fault 3 (its counters restart with it, and fault 3 comes after the
# restart): it expired the frozen worker's lease.
expired=$(python3 -c 'import re,sys; print(int(sum(float(v) for v in re.findall(r"^pushgen_leases_expired_total\S* (\S+)$", open(sys.argv[1]).read(), re.M))))' "$work/metrics.txt")
((expired > 0)) || fail "the coordinator expired no lease after its restart (pushgen_leases_expired_total = 0)"
# The training gauges exist only while a train job runs; this scrape is taken after it.
training_gauges=pushgen_training_step,pushgen_training_total_steps,pushgen_training_images_per_second
training_gauges+=,pushgen_training_loss,pushgen_training_validation_loss
dashboard=$(python3 deploy/grafana/check-dashboard.py deploy/grafana/dashboards/pushgen.json \
    --metrics "$work/metrics.txt" --allow-absent "pushgen_jobs_failed_total,$training_gauges" 2>&1) ||
    fail "dashboard check: $dashboard"
python3 deploy/grafana/check-dashboard.py deploy/grafana/dashboards/pushgen.json --list-exprs \
    >"$work/exprs.txt"
promql=$(bounded docker exec -i "$prometheus" python3 -c "$(cat deploy/multihost/promql-check.py)" \
    <"$work/exprs.txt") || fail "querying Prometheus failed"
checks_json=$(python3 -c '
import json, sys
c = json.loads(sys.argv[1]); p = json.loads(sys.argv[2])
c.update({"leases_expired_after_restart": int(sys.argv[6]), "tls_plaintext_refused": sys.argv[3] == "true", "tls_untrusted_ca_refused": sys.argv[4] == "true",
          "dashboard": sys.argv[5], "promql_exprs": p["exprs"], "promql_rejected": p["rejected"],
          "prometheus_scraped_coordinator": p["coordinator_scraped"]})
print(json.dumps(c))' "$compare" "$promql" "$plaintext_refused" "$untrusted_refused" "$dashboard" "$expired")
python3 -c 'import json,sys; p=json.loads(sys.argv[1]); sys.exit(0 if not p["rejected"] and p["coordinator_scraped"] else 1)' "$promql" ||
    fail "Prometheus: $promql"
log "every artifact identical to the one-machine run; dashboard and Prometheus checks passed"
